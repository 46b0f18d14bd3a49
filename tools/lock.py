"""The committed lock, ``requirements.lock``: written from a freshly resolved environment, and checked against
``pyproject.toml``.

``python tools/lock.py write VENV`` freezes the environment at ``VENV`` (every installed distribution, pip and
setuptools included, po4ao itself left out) into ``requirements.lock``; ``make lock`` builds that environment from
the ranges of ``pyproject.toml`` first. ``python tools/lock.py check`` says whether the lock still covers every
requirement of ``pyproject.toml`` (the core and every extra) with a version inside its range; ``make lock`` and the
tests run it. Standard library and ``packaging`` only.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements.lock"
PYPROJECT = ROOT / "pyproject.toml"
HEADER = """\
# The whole environment that `make demo`, `make test` and `.ci/run` install, every package at one version.
# Resolved by pip from the ranges in pyproject.toml (core + every extra), CPU torch from the local wheel.
# Do not edit by hand to move everything: `make lock` re-resolves and rewrites this file (docs: concepts/lock.md).
# Made for CPython {py} on {plat}.
"""
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)$")


def canonical(name: str) -> str:
    """PEP 503's normal form of a distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_lock(path: Path = LOCK) -> dict[str, str]:
    """``{canonical name: version}`` from a lock file; every non-comment line must be one exact pin."""
    pins: dict[str, str] = {}
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        match = _PIN.match(line)
        if match is None:
            raise ValueError(f"{path.name}:{number}: not an exact pin 'name==version': {line!r}")
        name = canonical(match.group(1))
        if name in pins:
            raise ValueError(f"{path.name}:{number}: {match.group(1)} is pinned twice")
        pins[name] = match.group(2)
    return pins


def project_requirements(path: Path = PYPROJECT) -> dict[str, list[str]]:
    """``{"core" | extra | "build": [requirement strings]}`` as pyproject.toml declares them (``build``: what the
    editable install of po4ao itself needs, installed from the lock too)."""
    toml = tomllib.loads(path.read_text())
    project = toml["project"]
    out = {"core": list(project["dependencies"])}
    out.update({extra: list(reqs) for extra, reqs in project.get("optional-dependencies", {}).items()})
    out["build"] = list(toml.get("build-system", {}).get("requires", []))
    return out


def problems(lock: Path = LOCK, pyproject: Path = PYPROJECT) -> list[str]:
    """What keeps the lock from serving pyproject.toml: a requirement missing or pinned outside its range."""
    from packaging.requirements import Requirement
    from packaging.version import Version

    pins = read_lock(lock)
    found = []
    for group, reqs in project_requirements(pyproject).items():
        for text in reqs:
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate():
                continue
            version = pins.get(canonical(req.name))
            if version is None:
                found.append(f"{group}: {text!r} is not in {lock.name}")
            elif not req.specifier.contains(Version(version), prereleases=True):
                found.append(f"{group}: {text!r} is pinned at {version} in {lock.name}, outside its range")
    for tool in ("pip", "setuptools"):
        if tool not in pins:
            found.append(f"{lock.name} does not pin {tool} (the installer and the editable build are locked too)")
    return found


def write(venv: Path, lock: Path = LOCK) -> None:
    """Freeze the environment at ``venv`` into ``lock`` (atomically), po4ao itself left out."""
    python = venv / "bin" / "python"
    frozen = subprocess.run([str(python), "-m", "pip", "freeze", "--all", "--exclude-editable"],
                            check=True, capture_output=True, text=True).stdout
    lines = sorted((line.strip() for line in frozen.splitlines()
                    if line.strip() and not line.startswith("#") and canonical(line.split("==")[0]) != "po4ao"),
                   key=lambda line: canonical(line.split("==")[0]))
    bad = [line for line in lines if not _PIN.match(line)]
    if bad:
        raise SystemExit(f"lock: not an exact pin (installed from a path or URL?): {bad}")
    py = subprocess.run([str(python), "-c", "import platform; print(platform.python_version())"],
                        check=True, capture_output=True, text=True).stdout.strip()
    text = HEADER.format(py=py, plat=f"{platform.system()} {platform.machine()}") + "\n".join(lines) + "\n"
    tmp = lock.with_suffix(".tmp")
    tmp.write_text(text)
    found = problems(tmp)
    if found:  # the committed lock stays as it was
        tmp.unlink()
        raise SystemExit("lock: the new lock does not cover pyproject.toml: " + "; ".join(found))
    os.replace(tmp, lock)
    print(f"lock: {len(lines)} packages written to {lock.name}")


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "write":
        write(Path(argv[1]))
        argv = ["check"]
    if argv == ["check"]:
        found = problems()
        for line in found:
            print(f"lock: {line}", file=sys.stderr)
        if not found:
            print(f"lock: {LOCK.name} covers pyproject.toml ({len(read_lock())} pins)")
        return 1 if found else 0
    print("usage: python tools/lock.py write VENV | check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
