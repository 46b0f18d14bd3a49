"""The committed lock serves pyproject.toml: every requirement (the core and every extra) pinned exactly, inside its
range, and what `make` installs is every extra. The environment the tests run in is the lock itself."""

import importlib.metadata
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import lock  # tools/ is not a package


def test_the_committed_lock_covers_every_requirement_of_pyproject():
    assert lock.problems() == []
    pins = lock.read_lock()
    assert pins["torch"].split("+")[0] == "2.13.0"  # the CPU build on local disk; a range must admit it


def test_make_installs_every_extra_the_lock_covers():
    makefile = (ROOT / "Makefile").read_text()
    extras = re.search(r"^EXTRAS\s*:=\s*(\S+)$", makefile, flags=re.MULTILINE)
    assert extras is not None
    assert set(extras.group(1).split(",")) == set(lock.project_requirements()) - {"core", "build"}


def test_a_requirement_missing_or_outside_its_range_is_named(tmp_path):
    pyproject = tmp_path / "pyproject.toml"
    pyproject.write_text('[project]\ndependencies = ["numpy>=1.24", "scipy>=1.10"]\n'
                         '[project.optional-dependencies]\ndev = ["mypy>=3"]\n')
    file = tmp_path / "requirements.lock"
    file.write_text("# header\npip==26.0\nsetuptools==80.0\nNumPy==2.4.6\nmypy==2.5.0\n")
    found = lock.problems(file, pyproject)
    assert found == ["core: 'scipy>=1.10' is not in requirements.lock",
                     "dev: 'mypy>=3' is pinned at 2.5.0 in requirements.lock, outside its range"]


@pytest.mark.parametrize("line, needle", [("numpy>=1.24", "not an exact pin"), ("numpy @ file:///x.whl", "exact pin"),
                                          ("numpy==1\nnumpy==2", "pinned twice")])
def test_a_lock_line_that_is_not_one_exact_pin_is_refused(tmp_path, line, needle):
    file = tmp_path / "requirements.lock"
    file.write_text(f"pip==26.0\n{line}\n")
    with pytest.raises(ValueError, match=needle):
        lock.read_lock(file)


def test_the_running_environment_is_the_lock():
    """`make` installs the lock exactly: a package here at another version means the lock was not what ran."""
    pins = lock.read_lock()
    installed = {lock.canonical(d.metadata["Name"]): d.version for d in importlib.metadata.distributions()}
    if installed.get("pip") != pins["pip"]:
        pytest.skip("not the environment `make` built from the lock (pip differs)")
    drift = {name: (version, installed.get(name)) for name, version in pins.items() if installed.get(name) != version}
    assert drift == {}
