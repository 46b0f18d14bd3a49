"""Issue 25, bounds and refusals: every size bounded and every list checked on the command line (before any folder is
made), a Ray address that does not answer refused in one line, a configuration known not to hold refused, and every
numeric config field refusing the values at the edge of its range with one ConfigError naming it."""

import dataclasses
import math
import socket
import time
import typing

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from po4ao.cli import main
from po4ao.config import Config, ConfigError, config_from_dict, list_presets, load_config
from po4ao.experiments.grid import parse_names, select

# --------------------------------------------------------------------------------------------------------------------
# 3. numbers at the edge of their range


def _numeric_fields(cls=Config, prefix=""):
    """(dotted name, type, is a tuple) of every int/float field of the config tree, nested sections included."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            out += _numeric_fields(tp, f"{name}.")
        elif tp in (int, float):
            out.append((name, tp, False))
        elif typing.get_origin(tp) is tuple and typing.get_args(tp)[0] in (int, float):
            out.append((name, typing.get_args(tp)[0], True))
    return out


FIELDS = _numeric_fields()
BASE = load_config("small")

EDGE_YAML = {"10**400": "1" + "0" * 400, "-10**400": "-1" + "0" * 400, "1e308*10": "1.0e+309", "nan": ".nan",
             "inf": ".inf", "-inf": "-.inf", "True": "true", "'x'": "x", "1e-300": "1e-300"}
"""The edge values as YAML reads them (in a file and after ``--set``)."""
EDGE_PYTHON = {"10**400": 10**400, "-10**400": -(10**400), "10**5000": 10**5000, "1e308*10": 1e308 * 10,
               "nan": math.nan, "inf": math.inf, "True": True, "'x'": "x", "1e-300": 1e-300, "None": None}
"""The same as Python values (a config rebuilt from a dict: a checkpoint's ``config.yaml``)."""


def _get(cfg, name):
    for part in name.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _nested(name, value):
    node = value
    for part in reversed(name.split(".")):
        node = {part: node}
    return node


def _placed(name, is_tuple, value):
    """``value`` where field ``name`` goes: a tuple field gets the preset's list with its first item replaced."""
    if not is_tuple:
        return value
    items = list(_get(BASE, name))
    return [value, *items[1:]]


def _yaml_text(name, is_tuple, text):
    if is_tuple:
        rest = ", ".join(repr(float(v)) if isinstance(v, float) else str(v) for v in _get(BASE, name)[1:])
        return f"[{text}{', ' + rest if rest else ''}]"
    return text


def _refused(call, name):
    """Run ``call``: True when it loads, False when refused by one ConfigError naming ``name``; fails otherwise."""
    try:
        call()
    except ConfigError as exc:
        msg = str(exc)
        assert msg.startswith((f"{name}:", f"{name} ")), msg
        assert "\n" not in msg and len(msg) < 400, msg
        return False
    return True


def _zero_allowed(name, is_tuple):
    """Whether the field's own range takes 0 (a cross-check of another field may still refuse the whole config)."""
    try:
        config_from_dict(_merged(name, _placed(name, is_tuple, 0)))
    except ConfigError as exc:
        return not str(exc).startswith(f"{name}:")
    return True


def _merged(name, value):
    data = BASE.to_dict()
    node = data
    parts = name.split(".")
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value
    return data


def test_the_field_list_is_complete():
    names = {n for n, _, _ in FIELDS}
    assert len(FIELDS) > 100 and {"telescope.pupil_pixels", "loop.poke_amplitude_m", "eval.gain_candidates",
                                  "dm.misregistration.magnification", "dm.calibration_misregistration.shift_x_pitch",
                                  "atmosphere.wind_speeds_mps"} <= names


@pytest.mark.parametrize("name, tp, is_tuple", FIELDS, ids=[n for n, _, _ in FIELDS])
def test_every_numeric_field_refuses_edge_values_naming_itself(name, tp, is_tuple, tmp_path):
    """From a YAML file, from ``--set`` and from a dict: 10**400, -10**400, 1e308*10, nan, inf, True and "x" are one
    ConfigError naming the field, never another exception; 1e-300 too, unless the field takes 0 (then 1e-300 is
    that zero, in effect: a lower bound above zero is physical, never just > 0)."""
    zero_ok = _zero_allowed(name, is_tuple)
    for label, text in EDGE_YAML.items():
        file = tmp_path / "c.yaml"
        file.write_text(f"{name.split('.')[0]}: " + _yaml_value(name, is_tuple, text) + "\n")
        routes = {"file": lambda file=file: load_config("small", file),
                  "--set": lambda text=text: load_config("small", None, [f"{name}={_yaml_text(name, is_tuple, text)}"])}
        for route, call in routes.items():
            loaded = _refused(call, name)
            assert not loaded or (label == "1e-300" and zero_ok), f"{route} {name}={label} was accepted"
    for label, value in EDGE_PYTHON.items():
        loaded = _refused(lambda value=value: config_from_dict(_merged(name, _placed(name, is_tuple, value))), name)
        assert not loaded or (label == "1e-300" and zero_ok), f"dict {name}={label} was accepted"


def _declared(cls=Config, prefix=""):
    """(dotted name, Bounds) of every field whose bounds are declared beside it (``schema.bounded``)."""
    out = []
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            out += _declared(tp, f"{prefix}{f.name}.")
        elif "bounds" in f.metadata:
            out.append((f"{prefix}{f.name}", f.metadata["bounds"]))
    return out


DECLARED = _declared()


def _outside(bounds, integer):
    """Values the declared bounds refuse: just past each end (the end itself where it is open), a wrong choice."""
    if bounds.choices is not None:
        return ["not-a-choice", bounds.choices[0].upper() + "x"]
    values = []
    for end, is_open, step in ((bounds.low, bounds.low_open, -1), (bounds.high, bounds.high_open, 1)):
        if end is None:
            continue
        past = end if is_open else end + step * (1 if integer else max(abs(end) * 1e-6, 1e-9))
        if not (bounds.or_zero and past == 0):
            values.append(past)
    return values


def test_the_declared_bounds_cover_the_single_field_ranges():
    names = {n for n, _ in DECLARED}
    assert len(DECLARED) >= 90 and {"po4ao.layers", "po4ao.warmup_noise", "loop.bootstrap", "wfs.kind",
                                    "supervisor.trip_ratio", "threads.training"} <= names


@pytest.mark.parametrize("name, bounds", DECLARED, ids=[n for n, _ in DECLARED])
def test_every_declared_bound_is_what_the_validator_refuses(name, bounds):
    """The one validator reads the bounds declared beside each field: a value past either end (or the open end
    itself, or a string outside the choices) is one ConfigError naming the field and the range it states."""
    integer = typing.get_type_hints(_section(name))[name.rsplit(".", 1)[1]] is int
    for value in _outside(bounds, integer):
        with pytest.raises(ConfigError) as info:
            config_from_dict(_merged(name, value))
        msg = str(info.value)
        assert msg.startswith(f"{name}:") and bounds.describe() in msg, msg


def _section(name):
    cls = Config
    for part in name.split(".")[:-1]:
        cls = typing.get_type_hints(cls)[part]
    return cls


def _yaml_value(name, is_tuple, text):
    """``{field: text}`` nested below the section, as YAML flow text."""
    parts = name.split(".")[1:]
    inner = f"{{{parts[-1]}: {_yaml_text(name, is_tuple, text)}}}"
    for part in reversed(parts[:-1]):
        inner = f"{{{part}: {inner}}}"
    return inner


NUMBERS = st.one_of(st.integers(min_value=-(10**500), max_value=10**500), st.floats(allow_nan=True, allow_infinity=True),
                    st.booleans(), st.text(max_size=8), st.none(), st.lists(st.floats(), max_size=3))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(FIELDS), value=NUMBERS)
def test_any_value_of_any_numeric_field_loads_or_is_one_config_error(field, value):
    """Any value: the config loads with a finite number there, or one ConfigError. It names the field, or, where the
    value is a finite number in the field's range that another field's cross-check refuses (a 50 m pupil for the DM
    grid), that other field."""
    name, _, is_tuple = field
    data = _merged(name, _placed(name, is_tuple, value))
    try:
        got = _get(config_from_dict(data), name)
    except ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg and len(msg) < 400, msg
        named = msg.split(":")[0]
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) < 1e300 \
            and math.isfinite(value)
        assert named == name or (numeric and named in {n for n, _, _ in FIELDS}), msg
        return
    assert all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
               for v in (got if is_tuple else (got,)))


@pytest.mark.parametrize("override, field", [
    ("loop.poke_amplitude_m=1e-300", "loop.poke_amplitude_m"),  # the issue's: ended in 'SVD did not converge'
    ("loop.poke_amplitude_m=1e-13", "loop.poke_amplitude_m"),
    ("telescope.pupil_pixels=" + "1" * 400, "telescope.pupil_pixels"),  # the issue's: OverflowError
    ("telescope.pupil_pixels=" + "1" * 5000, "--set telescope.pupil_pixels"),  # beyond Python's int() of text
    ("dm.stroke_m=1e-9", "dm.stroke_m"),
    ("atmosphere.r0_m=1e-300", "atmosphere.r0_m"),
    ("wfs.field_stop_lambda_over_d=1e-300", "wfs.field_stop_lambda_over_d"),
    ("wfs.modulation_lambda_over_d=0.1", "wfs.modulation_lambda_over_d"),
    ("loop.bootstrap_modulation_lambda_over_d=0.5", "loop.bootstrap_modulation_lambda_over_d"),
    ("science.field_radius_lambda_over_d=0.5", "science.field_radius_lambda_over_d"),
    ("dm.misregistration.magnification=3", "dm.misregistration.magnification"),
    ("dm.calibration_misregistration.rotation_deg=400", "dm.calibration_misregistration.rotation_deg"),
    ("supervisor.spike_ratio=1e300", "supervisor.spike_ratio"),
])
def test_physical_bounds_name_the_field(override, field):
    with pytest.raises(ConfigError) as exc:
        load_config("small", None, [override])
    assert str(exc.value).startswith(field) and len(str(exc.value)) < 300


def test_the_lower_bounds_keep_the_values_in_use():
    """The floors refuse nonsense, not the values the presets, tests and experiments run with."""
    for override in ("loop.poke_amplitude_m=1e-12", "dm.stroke_m=100e-9", "loop.leak=0.5", "dm.active_threshold=0.02",
                     "wfs.modulation_lambda_over_d=0.5", "wfs.field_stop_lambda_over_d=8", "po4ao.policy_lr=0.0005",
                     "telescope.diameter_m=1"):
        load_config("small", None, [override])


def test_a_huge_number_in_a_config_file_is_one_line(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("telescope: {pupil_pixels: " + "9" * 5000 + "}\n")
    with pytest.raises(ConfigError, match="too long"):
        load_config("small", f)


def test_too_many_overrides_are_refused():
    with pytest.raises(ConfigError, match="^--set: at most 256"):
        load_config("small", None, ["loop.gain=0.3"] * 257)
    load_config("small", None, ["loop.gain=0.3"] * 256)


# --------------------------------------------------------------------------------------------------------------------
# 2. a configuration that cannot work says so

NON_MODULATED = ["wfs.modulation_lambda_over_d=0", "wfs.modulation_steps=1"]


@pytest.mark.parametrize("preset", ["tiny", "small", "lab", "elt"])
def test_a_non_modulated_pyramid_with_touching_images_is_refused(preset):
    """What a user tries first for the paper's non-modulated sensor (measured on `small`: 1.8-2.8 um, Strehl under
    0.15, exit 0 before): one line naming the fields to set."""
    with pytest.raises(ConfigError) as exc:
        load_config(preset, None, ["wfs.modulation_lambda_over_d=0"])
    msg = str(exc.value)
    assert msg.startswith("wfs.pupil_separation:") and "wfs.pupil_separation=1.5" in msg
    assert "wfs.field_stop_lambda_over_d=" in msg and "loop.bootstrap=modulated" in msg and "\n" not in msg
    for separation in ("1.25", "1.4"):
        with pytest.raises(ConfigError, match="^wfs.pupil_separation"):
            load_config(preset, None, [*NON_MODULATED, f"wfs.pupil_separation={separation}"])


def test_the_documented_non_modulated_settings_load():
    load_config("small", None, [*NON_MODULATED, "wfs.pupil_separation=1.5"])  # held 55 nm from open loop, measured
    load_config("small", None, [*NON_MODULATED, "wfs.pupil_separation=1.5", "wfs.field_stop_lambda_over_d=16",
                                "loop.bootstrap=modulated"])
    load_config("small", None, ["wfs.modulation_lambda_over_d=0.5"])  # modulated: images may touch
    load_config("small", None, ["wfs.kind=ideal", *NON_MODULATED])  # no pyramid: nothing to refuse
    vlt = load_config("vlt")
    assert vlt.wfs.modulation_lambda_over_d == 0 and vlt.wfs.pupil_separation == 1.5


def test_run_refuses_it_in_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--preset", "small", "--set", "wfs.modulation_lambda_over_d=0", "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "wfs.pupil_separation=1.5" in err[0] and not out.exists()


def _experiment_configs():
    """(label, preset, overrides) of every config the experiments run: each grid's conditions on its default preset
    and, for those around `small`, on `tiny` (the tests'; the geometry grid is around `small` alone), and the
    protocols' own overrides."""
    from po4ao.experiments.catalog import DEFAULT_PRESETS, GRIDS, PROTOCOL_OVERRIDES, grid_conditions
    from po4ao.experiments.mismatch import mismatched

    out = []
    for name in GRIDS:
        tiny = DEFAULT_PRESETS[name] == "small" and name != "geometry"  # lab-winds has the lab's one layer
        for preset in {DEFAULT_PRESETS[name], "tiny" if tiny else DEFAULT_PRESETS[name]}:
            out += [(f"{name}/{c.name}", preset, c.overrides) for c in grid_conditions(name, preset)]
    for name, protocol in PROTOCOL_OVERRIDES.items():
        out.append((name, DEFAULT_PRESETS[name], protocol))
    for wl in (850, 600):  # optical-gain
        out.append((f"optical-gain/{wl}", "small", (f"wfs.wavelength_m={wl * 1e-9:g}",)))
    small = load_config("small").atmosphere
    out.append(("data-mismatch", "small", mismatched(small.wind_speeds_mps, small.wind_directions_deg)))
    return out


@pytest.mark.e2e
def test_every_preset_and_every_experiment_config_validates():
    for preset in list_presets():
        load_config(preset)
    configs = _experiment_configs()
    assert len(configs) > 20
    for label, preset, overrides in configs:
        try:
            load_config(preset, None, overrides)
        except ConfigError as exc:  # pragma: no cover - the failure message says which
            pytest.fail(f"{label} on {preset}: {exc}")


# --------------------------------------------------------------------------------------------------------------------
# 1. every size bounded, every list checked, before any folder is made


NAME = st.text(alphabet="abcdefgh_+.0123456789", min_size=1, max_size=6)


@given(st.lists(NAME, min_size=1, max_size=8, unique=True))
def test_distinct_names_parse_back(names):
    assert parse_names(",".join(names)) == names
    assert parse_names(" , ".join(names)) == names


@given(st.lists(NAME, min_size=0, max_size=6), st.data())
def test_an_empty_or_repeated_name_is_refused(names, data):
    kind = data.draw(st.sampled_from(["empty", "twice"] if names else ["empty"]))
    items = list(names)
    if kind == "empty":
        items.insert(data.draw(st.integers(0, len(items))), data.draw(st.sampled_from(["", " ", "  "])))
    else:
        items.insert(data.draw(st.integers(0, len(items))), data.draw(st.sampled_from(names)))
    with pytest.raises(ConfigError, match="^--conditions: "):
        parse_names(",".join(items))
    with pytest.raises(ConfigError, match="^--conditions: "):
        select([], [n.strip() for n in items])


def test_select_keeps_the_grid_order_and_refuses_unknown_names():
    from po4ao.experiments.grid import Condition

    grid = [Condition("a", ()), Condition("b", ()), Condition("c", ())]
    assert [c.name for c in select(grid, ["c", "a"])] == ["a", "c"]
    assert select(grid, None) == grid
    for bad in ([], ["d"], ["a", "a"]):
        with pytest.raises(ConfigError, match="^--conditions"):
            select(grid, bad)


def _refused_before_any_folder(argv, flag, tmp_path, capsys):
    out = tmp_path / "out"
    try:
        code = main([*argv, "--out", str(out), "--quiet"])
    except SystemExit as exc:  # argparse's own refusals (a seed out of range)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err
    assert not out.exists() and not any(tmp_path.iterdir()), list(tmp_path.iterdir())


@pytest.mark.parametrize("extra, flag", [
    (["--conditions", ","], "--conditions"),  # the issue's: ran the whole grid
    (["--conditions", ""], "--conditions"),
    (["--conditions", "mag5,,mag9"], "--conditions"),
    (["--conditions", "mag5,mag5"], "--conditions"),
    (["--conditions", "mars"], "--conditions"),  # the issue's: left an empty --out folder
    (["--conditions", "mag5,mars"], "--conditions"),
    (["--seeds", *map(str, range(65))], "--seeds"),  # the issue's: a million trainings
    (["--seeds", "0", "1", "0"], "--seeds"),
    (["--seeds", "1" + "0" * 400], "--seeds"),
    (["--workers", "65"], "--workers"),
    (["--workers", "0"], "--workers"),
    (["--frames", "1" + "0" * 400], "--frames"),
    (["--set", "wfs.modulation_lambda_over_d=0"], "wfs.pupil_separation"),
    (["--set", "loop.poke_amplitude_m=1e-300"], "loop.poke_amplitude_m"),
    (["--set", "wfs.detector_binning=1", "--set", "wfs.pupil_separation=1.125"], "in condition coarse8m"),
])
def test_experiment_refuses_bad_lists_and_sizes_before_any_folder(extra, flag, tmp_path, capsys):
    _refused_before_any_folder(["experiment", "robustness", "--preset", "tiny", *extra], flag, tmp_path, capsys)


@pytest.mark.parametrize("extra, flag", [
    (["--gain", "1e-300"], "--gain"),
    (["--gain", "nan"], "--gain"),
    (["--gain", "1" + "0" * 400], "--gain"),
    (["--frames", "0"], "--frames"),
    (["--set", "loop.poke_amplitude_m=1e-300"], "loop.poke_amplitude_m"),
])
def test_run_refuses_bad_numbers_before_any_folder(extra, flag, tmp_path, capsys):
    _refused_before_any_folder(["run", "--preset", "tiny", *extra], flag, tmp_path, capsys)


@pytest.mark.parametrize("extra, flag", [
    (["--controllers", "integrator,,eof"], "--controllers"),
    (["--controllers", ","], "--controllers"),
    (["--seeds", *map(str, range(65))], "--seeds"),
    (["--seeds", "2", "2"], "--seeds"),
])
def test_compare_refuses_bad_lists_before_any_folder(extra, flag, tmp_path, capsys):
    _refused_before_any_folder(["compare", "--preset", "tiny", *extra], flag, tmp_path, capsys)


def test_the_bounds_are_in_the_help(capsys):
    from po4ao.cli.common import MAX_SEEDS, MAX_WORKERS

    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    flat = " ".join(capsys.readouterr().out.split())
    assert f"1 to {MAX_SEEDS} distinct seeds" in flat and f"1 to {MAX_WORKERS}" in flat and "at most 1e8" in flat
    assert "none empty" in flat and "within 10 s" in flat and "at most 256" in flat


def _unused_port():
    s = socket.socket()
    s.bind(("0.0.0.0", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_a_ray_address_nobody_answers_is_one_line_naming_address(tmp_path, capfd):
    pytest.importorskip("ray")
    from po4ao.experiments.sweep import Engine, EngineError

    address = f"127.0.0.1:{_unused_port()}"
    t0 = time.monotonic()
    with pytest.raises(EngineError, match=f"^--address {address}: no Ray cluster answers"):
        Engine("ray", address=address)
    out = tmp_path / "out"
    assert main(["experiment", "robustness", "--preset", "tiny", "--address", address, "--out", str(out),
                 "--quiet"]) == 2
    assert time.monotonic() - t0 < 60  # Ray's own retries ran for minutes
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"po4ao: error: --address {address}") and not out.exists(), err


def test_a_ray_address_that_answers_passes_the_probe():
    """The probe is not a refusal of every address: a port that accepts connections passes it (what is behind it is
    Ray's to judge)."""
    pytest.importorskip("ray")
    from po4ao.experiments.sweep import probe_address

    server = socket.socket()
    server.bind(("0.0.0.0", 0))
    server.listen(1)
    try:
        probe_address(f"127.0.0.1:{server.getsockname()[1]}", timeout=5)
    finally:
        server.close()


@pytest.mark.parametrize("address", ["nonsense", ":80", "host:0", "host:99999", "", "h" * 400])
def test_a_malformed_ray_address_is_refused(address):
    from po4ao.experiments.sweep import EngineError, probe_address

    with pytest.raises(EngineError, match="^--address"):
        probe_address(address)
