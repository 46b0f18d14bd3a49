"""The documentation's code runs: the example of docs/your-loop.md, on the numpy-only loop of foreign_loop.py."""

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from foreign_loop import ForeignLoop

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _python_blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(), flags=re.DOTALL)


def _block(page: str, holding: str) -> str:
    """The one Python block of ``page`` that holds ``holding`` (found by what it does, not by its place)."""
    found = [b for b in _python_blocks(page) if holding in b]
    assert len(found) == 1, f"{page}: {len(found)} Python blocks hold {holding!r}"
    return found[0]


class _Bench:
    """A user's hardware interface, as the example assumes one: read a frame's signals, send a command."""

    def __init__(self, loop: ForeignLoop) -> None:
        self.loop = loop
        self.signals = loop.reset(7)

    def read_signals(self) -> np.ndarray:
        return self.signals

    def send_command(self, command: np.ndarray) -> None:
        self.signals = self.loop.step(command)

    def current_command(self) -> np.ndarray:
        return self.loop.command


@pytest.mark.e2e
def test_the_your_loop_example_runs_and_learns(tmp_path, capsys):
    torch.set_num_threads(1)
    loop = ForeignLoop(r0_px=3.0, noise=0.005, wind=(0.8, 0.32))
    cal = loop.calibrate()
    namespace = {"actuator_xy": loop.positions, "reconstructor": cal["reconstructor"], "m2c": cal["modal_basis"],
                 "n_controlled": cal["n_controlled"], "gram": cal["inner_product"], "stroke": 5.0,
                 "bench": _Bench(loop), "workdir": tmp_path}
    block = _python_blocks("your-loop.md")[0]
    exec(compile(block, "docs/your-loop.md", "exec"), namespace)  # noqa: S102 - the project's own documentation
    ctl = namespace["ctl"]
    assert ctl.handed_over and ctl.state.episodes_done == 15
    assert (tmp_path / "my_loop.fits").is_file() and (tmp_path / "po4ao" / "meta.json").is_file()
    handed, ratio = capsys.readouterr().out.split()
    assert handed == "True" and float(ratio) < 0.8  # the last episode well below the integrator's level
    # the export block: the numpy step file drives the same bench, and its first increment is the policy's
    bench = namespace["bench"]
    first = bench.read_signals().copy()
    snap = ctl.state.deployed()
    from po4ao.control.po4ao import PO4AOAgent

    agent = PO4AOAgent(ctl.state.learner.policy, snap.scale, ctl.model.grid.shape)
    agent.load(snap)
    grid = ctl.model.grid
    want = grid.to_vector(agent.act(grid.to_image(ctl.model.observe(first))))
    exec(compile(_block("your-loop.md", "ctl.export("), "docs/your-loop.md", "exec"), namespace)  # noqa: S102
    assert (tmp_path / "step.npz").is_file() and (tmp_path / "step.npz.json").is_file()
    from po4ao.rtc.runtime import NumpyStep

    again = NumpyStep.load(tmp_path / "step.npz").step(first)
    assert np.abs(again - want).max() <= 1e-5 * np.abs(want).max() + 1e-9
    assert np.isfinite(namespace["command"]).all() and np.abs(namespace["command"]).max() > 0
    from po4ao.rtc.supervised import supervisor_of

    assert supervisor_of(namespace["rtc"]).frame == 100  # the step ran under its supervisor


@pytest.mark.e2e
def test_the_concurrent_example_starts_and_stops_its_learner():
    """The second block (training beside the loop): the learner process starts with the controller and stops when the
    block is left; a few frames are stepped in between."""
    import po4ao

    torch.set_num_threads(1)
    loop = ForeignLoop(r0_px=3.0, noise=0.005, wind=(0.8, 0.32))
    cal = loop.calibrate()
    model = po4ao.LoopModel(grid=po4ao.ActuatorGrid.from_positions(loop.positions), reconstructor=cal["reconstructor"],
                            modal_basis=cal["modal_basis"], n_controlled=cal["n_controlled"], delay_frames=2, unit="um",
                            inner_product=cal["inner_product"])
    frames = iter(range(5))
    signals = loop.reset(1)
    namespace = {"po4ao": po4ao, "model": model, "current_command": loop.command, "signals": signals}

    class Running:  # `while running:` steps five frames
        def __bool__(self) -> bool:
            return next(frames, None) is not None

    namespace["running"] = Running()
    block = _block("your-loop.md", "RuntimeConfig(concurrent=True")
    exec(compile(block, "docs/your-loop.md", "exec"), namespace)  # noqa: S102 - the project's own documentation
    ctl = namespace["ctl"]
    assert ctl.concurrent and len(ctl.frame_versions) == 5 and ctl.training.learning.process is None  # stopped


@pytest.mark.e2e
def test_the_eof_example_tunes_on_a_foreign_loop():
    """The EOF block: ``po4ao.tune_eof`` on the loop alone, its delay measured, the filter under the supervisor."""
    import po4ao

    loop = ForeignLoop(r0_px=3.0, noise=0.005, wind=(0.8, 0.32))
    cal = loop.calibrate()
    model = po4ao.LoopModel(grid=po4ao.ActuatorGrid.from_positions(loop.positions), reconstructor=cal["reconstructor"],
                            modal_basis=cal["modal_basis"], n_controlled=cal["n_controlled"], delay_frames=2, unit="um",
                            inner_product=cal["inner_product"])
    loop.model = model
    namespace = {"po4ao": po4ao, "model": model, "loop": loop, "gain": 0.6}
    exec(compile(_block("your-loop.md", "po4ao.tune_eof("), "docs/your-loop.md", "exec"), namespace)  # noqa: S102
    info = namespace["info"]
    assert info["chosen"] != "integrator" and info["delay_check"]["agrees"]
    assert isinstance(namespace["eof"], po4ao.LoopController)


ROOT = DOCS.parent


@pytest.mark.e2e
def test_the_quickstart_tutorial_runs_and_learns(capsys):
    """docs/tutorials/quickstart.md's Python block, as written, on `tiny`: PO4AO takes the loop and leaves less
    observed power than the integrator on the same turbulence and noise."""
    torch.set_num_threads(1)
    namespace: dict = {}
    block = _python_blocks("tutorials/quickstart.md")[0]
    exec(compile(block, "docs/tutorials/quickstart.md", "exec"), namespace)  # noqa: S102 - the project's own docs
    assert namespace["ctl"].handed_over
    printed = capsys.readouterr().out
    ratio = float(re.search(r"PO4AO / integrator power: ([0-9.]+)", printed).group(1))
    assert ratio < 1.0, printed


def test_the_references_cover_every_config_field_and_every_flag():
    """The generated configuration and CLI references name every field of every section and every flag of every
    command: nothing to keep in step by hand."""
    import argparse
    import dataclasses
    import importlib.util
    import typing

    from po4ao.cli import build_parser
    from po4ao.config.schema import Config

    spec = importlib.util.spec_from_file_location("docs_reference", ROOT / "tools" / "docs_reference.py")
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    config = ref.config_reference()

    def walk(cls, prefix):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                assert f"## `{prefix}{f.name}`" in config, f.name
                yield from walk(hints[f.name], f"{prefix}{f.name}.")
            elif prefix:
                yield f.name

    names = list(walk(Config, ""))
    assert len(names) > 100
    for name in names:
        assert f"| `{name}` |" in config, name
    assert "| `r0_m` | `float` | `0.16` | Fried parameter" in config  # the field's own default and docstring
    cli = ref.cli_reference()
    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        assert f"## `po4ao {name}`" in cli
        for action in sub._actions:
            for flag in action.option_strings:
                assert flag in cli, (name, flag)


def test_readme_and_docs_links_resolve():
    """Every relative link of the README points at a file of the repository (the site's own links are checked by
    `mkdocs build --strict` in `make test`), and the README stays a front page."""
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    assert len(links) > 10
    for target in links:
        if not target.startswith(("http://", "https://")):
            assert (ROOT / target).exists(), target
    assert len(text.splitlines()) <= 150
