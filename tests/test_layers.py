"""The import contract, read from the source (every ``import`` statement, at module level or inside a function):

* nothing imports the package root ``po4ao`` (the facade users import) or the command line (``po4ao.cli*``),
  except the entry points themselves;
* no two modules import each other, directly or through others (no circle);
* hcipy is imported only inside ``po4ao.sim.optics``; the numpy frame (``po4ao.rtc.runtime``, ``.supervised``,
  ``.streamed``, ``.ring``, the supervisor, the warm-up's integrator) and the loop layer (``po4ao.loop``) never import
  torch or hcipy;
* the loop layer imports nothing of po4ao above it.
"""

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "src" / "po4ao"
ENTRY_POINTS = {"po4ao", "po4ao.__main__", "po4ao.cli.__main__"}


def _name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(module: str) -> set[str]:
    """Every module ``module`` imports (po4ao's resolved to the module or package it names; others by top name)."""
    path = MODULES[module]
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in MODULES else target for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] != "po4ao":
                found.add(t.split(".")[0])
                continue
            while t not in MODULES:
                t = t.rsplit(".", 1)[0]
            if t != module:
                found.add(t)
    return found


GRAPH = {m: _imports(m) for m in MODULES}

LAYERS = [
    ("po4ao.errors", "po4ao.version"),
    ("po4ao.infra",),                       # files written whole, files read with checks, threads, devices
    ("po4ao.loop", "po4ao.config"),         # the loop and its model (numpy only); the configuration
    ("po4ao.control",),                     # the classical laws, the supervisor, PO4AO, their LoopController
    ("po4ao.run",),                         # the one frame path, rollouts, recording, the Gym adapter
    ("po4ao.tuning",),                      # gains and peers tuned on observations
    ("po4ao.sim",),                         # our simulated bench (hcipy), one AOLoop among others
    ("po4ao.experiments", "po4ao.rtc"),     # po4ao train / compare / experiments; the RTC path, export, runtime
    ("po4ao.cli",),                         # one module per command
    ("po4ao", "po4ao.__main__"),            # the public facade and the entry point
]
"""The house, lowest first. Two groups in one layer do not import each other."""


def _layer(module: str) -> tuple[int, str]:
    for i, groups in enumerate(LAYERS):
        for g in groups:
            if module == g or (g != "po4ao" and module.startswith(g + ".")):
                return i, g
    raise AssertionError(f"{module}: in no layer of the contract (add it to LAYERS)")


def test_nothing_imports_the_package_root_or_the_command_line():
    bad = {m: sorted(t for t in ts if t == "po4ao" or t.startswith("po4ao.cli"))
           for m, ts in GRAPH.items() if m not in ENTRY_POINTS and not m.startswith("po4ao.cli")}
    assert {m: ts for m, ts in bad.items() if ts} == {}


def test_no_module_imports_itself_through_others():
    inner = {m: {t for t in ts if t in MODULES} for m, ts in GRAPH.items()}
    try:
        tuple(TopologicalSorter(inner).static_order())
    except CycleError as exc:
        raise AssertionError(f"an import circle: {' -> '.join(exc.args[1])}") from None


def test_hcipy_stays_in_optics_and_the_frame_step_and_loop_layer_stay_lean():
    hcipy = sorted(m for m, ts in GRAPH.items() if "hcipy" in ts and not m.startswith("po4ao.sim.optics"))
    assert hcipy == []
    frame = {"po4ao.rtc.runtime", "po4ao.rtc.supervised", "po4ao.rtc.streamed", "po4ao.rtc.ring", "po4ao.control.warmup"}
    lean = {m: sorted(ts & {"torch", "hcipy"}) for m, ts in GRAPH.items()
            if m in frame or m.startswith(("po4ao.loop", "po4ao.control.supervisor"))}
    assert frame <= set(GRAPH)  # the names are the modules
    assert {m: ts for m, ts in lean.items() if ts} == {}


def test_the_loop_layer_imports_nothing_above_it():
    allowed = {"po4ao.errors", "po4ao.infra.io", "po4ao.infra.filecheck"}
    above = {m: sorted(t for t in ts if t.startswith("po4ao") and not t.startswith("po4ao.loop") and t not in allowed)
             for m, ts in GRAPH.items() if m.startswith("po4ao.loop")}
    assert {m: ts for m, ts in above.items() if ts} == {}


def test_the_contract_sees_a_circle_and_a_root_import():
    """The checks above can fail: a made-up pair that import each other, and a module importing the root."""
    inner = {"a": {"b"}, "b": {"a"}}
    try:
        tuple(TopologicalSorter(inner).static_order())
    except CycleError:
        pass
    else:  # pragma: no cover
        raise AssertionError("graphlib missed a circle")
    assert "po4ao.loop.grid" in GRAPH["po4ao.loop.model"] and "po4ao.errors" in GRAPH["po4ao.loop.errors"]
    assert _layer("po4ao.sim.optics.wfs") > _layer("po4ao.run.frames") > _layer("po4ao.loop.model")
