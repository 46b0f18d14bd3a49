"""Bad input never crashes: random values, types, non-finite numbers and sizes at every config field and at
the CLI (property-based), corrupt checkpoints and calibration caches field by field, late failures moved early."""

import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import tempfile
import typing
import warnings

import numpy as np
import pytest
import torch
import yaml
from astropy.io import fits
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from po4ao.cli import main
from po4ao.config import Config, ConfigError, load_config
from po4ao.config.schema import check_memory
from po4ao.sim.calibration import CacheError, cache_path, get_calibration, load_calibration

SECTIONS = tuple(f.name for f in dataclasses.fields(Config)) + ("--set", "config file", "preset")


def _leaf_fields(cls=Config, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _leaf_fields(hints[f.name], name + ".")
        elif prefix:  # `preset` is chosen with --preset
            yield name


FIELDS = sorted(_leaf_fields())
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10**40, max_value=10**40),
    st.sampled_from([0, 1, -1, 2**31, 2**63, 10**9, 1e308, -1e308, 5e-324, ".nan", ".inf", "-.inf", "1e999"]),
    st.text(max_size=30),
    st.booleans(),
    st.none(),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(-10**6, 10**6)), max_size=80),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


def _yaml(value):
    if isinstance(value, str) and value in (".nan", ".inf", "-.inf", "1e999"):
        return value
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _all_finite(obj):
    if isinstance(obj, dict):
        return all(_all_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_all_finite(v) for v in obj)
    return not isinstance(obj, float) or math.isfinite(obj)


def _one_line_naming_a_field(msg):
    return "\n" not in msg and len(msg) < 400 and any(s in msg for s in SECTIONS)


@pytest.mark.e2e
@settings(max_examples=600, deadline=None, derandomize=True)
@given(field=st.sampled_from(FIELDS), value=VALUES)
def test_any_value_in_any_field_is_accepted_finite_or_refused_in_one_line(field, value):
    try:
        cfg = load_config("tiny", overrides=[f"{field}={_yaml(value)}"])
    except ConfigError as exc:
        assert _one_line_naming_a_field(str(exc)), str(exc)
        return
    assert _all_finite(cfg.to_dict()), (field, value)


def _run_cli(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    return code, err.getvalue().strip().splitlines()


@pytest.mark.e2e
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(FIELDS), value=VALUES)
def test_cli_config_values_exit_0_or_2_in_one_line(field, value):
    """The whole CLI path (config, then a deliberately bad --gain so nothing is simulated)."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "never")
        code, err = _run_cli(["run", "--preset", "tiny", "--set", f"{field}={_yaml(value)}", "--gain", "7",
                              "--out", out, "--quiet"])
        assert code == 2 and len(err) == 1 and err[0].startswith("po4ao: error:"), (field, value, err)
        assert not os.path.exists(out)


TOKENS = ["--preset", "tiny", "nope", "--set", "wfs.magnitude=.nan", "loop.gain=1e999", "a.b.c.d=1", "preset.x=1",
          "=", "--frames", "0", "-1", "1e12", "10", "--seed", "x", "-5", "99999999999", "--out", "", ".",
          "--config", "/dev/zero", "/nonexistent.yaml", "--resume", "--gain", "nan", "auto", "--workers",
          "--cache-dir", "--seeds", "--conditions", "\x00", "é", "--quiet", "--no-eval", "--controller", "eof",
          "--controllers", "integrator,eof", "reference,,x"]
SUFFIX = {"run": ["--gain", "7"], "train": ["--frames", "1"], "experiment": ["robustness", "--frames", "1"],
          "evaluate": ["--checkpoint", "/nonexistent/run"], "compare": ["--frames", "1"]}


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(command=st.sampled_from(sorted(SUFFIX)), tokens=st.lists(st.sampled_from(TOKENS), max_size=8))
def test_cli_random_arguments_never_trace_back(command, tokens):
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as d:
        os.chdir(d)
        try:
            code, err = _run_cli([command, *tokens, *SUFFIX[command]])
        finally:
            os.chdir(cwd)
        assert code in (0, 2), (tokens, code, err)  # 0: e.g. `experiment` with no name lists the experiments
        assert code == 0 or (len(err) == 1 and err[0].startswith("po4ao: error:")), (tokens, err)
        assert os.listdir(d) == [], os.listdir(d)


@pytest.mark.parametrize("text, needle", [
    ("a: &a [1,1,1,1,1,1,1,1,1]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n", "aliases"),
    ("wfs:\n  magnitude: 5\nwfs:\n  magnitude: 6\n", "duplicate key"),
    ("wfs: {magnitude: 5, magnitude: 6}\n", "duplicate key"),
    (b"wfs: {magnitude: \xe9}\n", "not UTF-8"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "UTF-8"),
    ("preset: small\n", "--preset"),
    ("[" * 5000, "nested too deeply"),
    ("wfs: {magnitude: .nan}\n", "wfs.magnitude"),
    ("po4ao: {warmup_noise: 1e30}\n", "po4ao.warmup_noise"),
])
def test_hostile_config_files(tmp_path, text, needle):
    p = tmp_path / "c.yaml"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError) as exc:
        load_config("tiny", p)
    assert needle in str(exc.value) and "\n" not in str(exc.value) and len(str(exc.value)) < 400


def test_config_that_is_not_a_file_or_too_big(tmp_path):
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config("tiny", "/dev/zero")
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (2 << 20))
    with pytest.raises(ConfigError, match="larger than"):
        load_config("tiny", big)


def test_memory_estimate_refuses_early():
    cfg = load_config("small")
    check_memory(cfg, 7500, available=24 * 2**30)  # the demo fits
    with pytest.raises(ConfigError, match="--frames"):
        check_memory(cfg, 10**8, available=24 * 2**30)
    with pytest.raises(ConfigError, match="dm.actuators_across|telescope.pupil_pixels"):
        check_memory(load_config("elt"), 0, available=2 * 2**30)


@pytest.mark.parametrize("argv, needle", [
    (["run", "--preset", "tiny", "--frames", str(10**12)], "--frames"),
    (["train", "--preset", "tiny", "--set", "eval.seed_offset=-1"], "eval.seed_offset"),
    (["run", "--preset", "tiny", "--set", "dm.misregistration.shift_x_pitch=.nan"], "shift_x_pitch"),
    (["run", "--preset", "tiny", "--set", "telescope.pupil_pixels=.inf"], "telescope.pupil_pixels"),
    (["run", "--preset", "tiny", "--set", "loop.delay_frames=1000000000"], "loop.delay_frames"),
    (["experiment", "robustness", "--preset", "tiny", "--workers", "100000"], "--workers"),
])
def test_late_failures_come_first(tmp_path, argv, needle):
    code, err = _run_cli([*argv, "--out", str(tmp_path / "never"), "--quiet"])
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "never").exists()


def test_cache_dir_that_is_a_file_fails_before_calibration(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for argv in (["run", "--frames", "10"], ["train", "--frames", "400"], ["calibrate"]):
        code, err = _run_cli([*argv, "--preset", "tiny", "--cache-dir", str(f), "--quiet",
                              *(["--out", str(tmp_path / "never")] if argv[0] != "calibrate" else [])])
        assert code == 2 and len(err) == 1 and "--cache-dir" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# --- checkpoints, field by field -------------------------------------------------------------------------------

FAST = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=1",
        "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
        "--set", "po4ao.handover_dynamics_iterations=5", "--set", "po4ao.handover_policy_iterations=5",
        "--set", "threads.training=1", "--quiet", "--no-eval"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("ck") / "run"
    assert main(["train", *FAST, "--frames", "80", "--out", str(out)]) == 0
    return out / "checkpoint"


def _edit_meta(ck, edit):
    meta = json.loads((ck / "meta.json").read_text())
    new = edit(meta)
    (ck / "meta.json").write_text(json.dumps(meta if new is None else new))


def _deep(meta):
    meta["log"]["events"] = [json.loads("[" * 100 + "]" * 100)]


META_CASES = {
    "meta is a list": (lambda m: [1, 2], "mapping"),
    "seed a string": (lambda m: m.update(seed="7"), "seed"),
    "seed negative": (lambda m: m.update(seed=-1), "seed"),
    "seed a list": (lambda m: m.update(seed=[1]), "seed"),
    "scale zero": (lambda m: m.update(scale_nm=0), "scale_nm"),
    "gain NaN": (lambda m: m.update(gain=float("nan")), "gain"),
    "episodes_done a string": (lambda m: m.update(episodes_done="2"), "episodes_done"),
    "record misaligned": (lambda m: m["log"]["po4ao_rms_nm"].append(1.0), "log.po4ao_rms_nm"),
    "log not numbers": (lambda m: m["log"].update(po4ao_reward=["x"] * len(m["log"]["po4ao_reward"])), "log.po4ao_reward"),
    "deep nesting in events": (_deep, "log.events"),
    "bad config inside": (lambda m: m["config"]["wfs"].update(magnitude="bright"), "wfs.magnitude"),
    "missing gain": (lambda m: m.__delitem__("gain"), "gain"),
    "verified a list": (lambda m: m.update(verified=[1]), "verified"),
    "verified score negative": (lambda m: m.update(verified={"version": 1, "episode": 1, "segment": 1, "score": -1.0}),
                                "verified.score"),
}


@pytest.mark.parametrize("case", sorted(META_CASES))
@pytest.mark.e2e
def test_bad_checkpoint_meta_is_refused_in_one_line(checkpoint, tmp_path, case):
    ck = tmp_path / "checkpoint"
    shutil.copytree(checkpoint, ck)
    edit, needle = META_CASES[case]
    _edit_meta(ck, edit)
    code, err = _run_cli(["evaluate", "--checkpoint", str(ck), "--frames", "10", "--out", str(tmp_path / "e"),
                          "--quiet"])
    assert code == 2 and len(err) == 1 and needle in err[0] and "meta.json" in err[0], err
    assert not (tmp_path / "e").exists()


def test_deeply_nested_or_binary_meta_is_refused(checkpoint, tmp_path):
    for payload in (b"[" * 200000 + b"]" * 200000, b"\xff\xfe\x00binary"):
        ck = tmp_path / f"ck{len(payload)}"
        shutil.copytree(checkpoint, ck)
        (ck / "meta.json").write_bytes(payload)
        code, err = _run_cli(["evaluate", "--checkpoint", str(ck), "--out", str(tmp_path / "e"), "--quiet"])
        assert code == 2 and len(err) == 1 and "meta.json" in err[0], err


def _nan_policy(t):
    name = next(k for k, v in t["policy"].items() if v.is_floating_point() and v.ndim > 1)
    t["policy"][name][0] = float("nan")


def _wrong_shape(t):
    name = next(k for k, v in t["dynamics"].items() if v.ndim > 1)
    t["dynamics"][name] = torch.zeros(3, 3)


def _complex_policy(t):
    name = next(k for k, v in t["policy"].items() if v.is_floating_point() and v.ndim > 1)
    t["policy"][name] = t["policy"][name].to(torch.complex64)


WEIGHT_CASES = {"NaN weight": (_nan_policy, "NaN"), "wrong shape": (_wrong_shape, "do not fit"),
                "missing group": (lambda t: t.pop("policy_optimizer"), "policy_optimizer"),
                "a list, not a mapping": (lambda t: [t["policy"]], "mapping"),
                "complex weight": (_complex_policy, "complex")}


@pytest.mark.parametrize("case", sorted(WEIGHT_CASES))
def test_bad_weights_are_refused_at_load(checkpoint, tmp_path, case):
    ck = tmp_path / "checkpoint"
    shutil.copytree(checkpoint, ck)
    tensors = torch.load(ck / "weights.pt", weights_only=True)
    edit, needle = WEIGHT_CASES[case]
    changed = edit(tensors)
    torch.save(changed if isinstance(changed, list) else tensors, ck / "weights.pt")
    code, err = _run_cli(["evaluate", "--checkpoint", str(ck), "--frames", "10", "--out", str(tmp_path / "e"),
                          "--quiet"])
    assert code == 2 and len(err) == 1 and needle in err[0], err


def _buffer_edit(kind):
    def edit(z):
        key = "obs"
        if kind == "nan":
            z[key] = z[key].copy()
            z[key][3, 1, 1] = np.nan
        elif kind == "shape":
            z[key] = z[key][:, :-1]
        elif kind == "missing":
            z.pop(key)
        elif kind == "index":
            b = "boot_0"
            z[b] = z[b].copy()
            z[b][0, 1] = 10**6
    return edit


@pytest.mark.parametrize("kind, needle", [("nan", "NaN"), ("shape", "shape"), ("missing", "lacks"),
                                          ("index", "boot_")])
def test_bad_data_set_is_refused_at_load(checkpoint, tmp_path, kind, needle):
    """An episode file of the data set edited (a NaN, a shape, an array gone, an index out of range): refused in one
    line naming the data set and the array."""
    ck = tmp_path / "checkpoint"
    shutil.copytree(checkpoint, ck)
    episode = min((ck / "data").glob("episode-*.npz"))
    with np.load(episode) as z:
        arrays = {k: z[k] for k in z.files}
    _buffer_edit(kind)(arrays)
    episode.unlink()  # (a hard link to the one of the training's checkpoint: written anew, not through it)
    np.savez(episode, **arrays)
    code, err = _run_cli(["evaluate", "--checkpoint", str(ck), "--frames", "10", "--out", str(tmp_path / "e"),
                          "--quiet"])
    assert code == 2 and len(err) == 1 and "data/" in err[0] and needle in err[0], err


# --- calibration caches with the right key -------------------------------------------------------------------

def _corrupt(path, kind):
    with fits.open(path) as hdul:
        hdus = fits.HDUList([h.copy() for h in hdul])
    if kind == "IM NaN":
        hdus["IM"].data[0, 0] = np.nan
    elif kind == "PISTON NaN":
        hdus["PISTON"].data[0] = np.nan
    elif kind.startswith("NCTRL"):
        hdus[0].header["NCTRL"] = int(kind.split()[1])
    elif kind == "ACTIVE shifted":
        hdus["ACTIVE"].data = np.roll(hdus["ACTIVE"].data, 1)
    hdus.writeto(path, overwrite=True)


@pytest.mark.parametrize("kind", ["IM NaN", "PISTON NaN", "NCTRL 0", "NCTRL -5", "NCTRL 1000000", "NCTRL 3",
                                  "ACTIVE shifted"])
def test_corrupt_cache_with_the_right_key_is_refused(tiny_cfg, tiny_env, tmp_path, kind):
    bench = tiny_env.bench
    path = cache_path(tiny_cfg)
    bad = tmp_path / "cal.fits"
    shutil.copy(path, bad)
    _corrupt(bad, kind)
    with pytest.raises(CacheError):
        load_calibration(bad, tiny_env.calibration.key, bench.n_actuators, bench.wfs.n_signals, bench.active,
                         tiny_cfg)


def test_corrupt_cache_is_rebuilt_and_summary_counts_are_sane(tiny_cfg, tiny_env, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    path = cache_path(tiny_cfg, cache)
    shutil.copy(cache_path(tiny_cfg), path)
    _corrupt(path, "NCTRL -5")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        cal = get_calibration(tiny_cfg, tiny_env.bench, cache)
    assert any("NCTRL" in str(r.message) for r in rec)
    assert cal.n_controlled == tiny_env.calibration.n_controlled > 0


@pytest.mark.parametrize("command", ["run", "train"])
def test_out_path_that_cannot_be_written_fails_first(tmp_path, command):
    out = tmp_path / ("x" * 300) / "run"  # a name over the file system's limit
    code, err = _run_cli([command, "--preset", "tiny", "--frames", "400", "--out", str(out), "--quiet"])
    assert code == 2 and len(err) == 1 and err[0].startswith("po4ao: error: --out") and "cannot be written" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.e2e
def test_a_checkpoint_evaluates_and_trains_on_other_winds_but_keeps_its_geometry(checkpoint, tmp_path):
    """The paper's data mismatch needs evaluation and training under another atmosphere; a change that breaks
    what was trained (the grid, the networks) is refused in one line."""
    ev = tmp_path / "ev"
    code, err = _run_cli(["evaluate", "--checkpoint", str(checkpoint), "--frames", "20", "--out", str(ev),
                          "--set", "atmosphere.wind_speeds_mps=[10,15]", "--quiet"])
    assert code == 0, err
    assert "- 10.0\n  - 15.0" in (ev / "config.yaml").read_text()
    for argv, needle in ((["evaluate", "--checkpoint", str(checkpoint), "--set", "dm.actuators_across=11"],
                          "dm.actuators_across"),
                         (["train", "--resume", str(checkpoint.parent), "--set", "po4ao.filters=8"], "po4ao.filters"),
                         (["evaluate", "--checkpoint", str(checkpoint), "--set", "wfs.subapertures=4"],
                          "wfs.subapertures")):
        code, err = _run_cli([*argv, "--out", str(tmp_path / "never"), "--quiet"])
        assert code == 2 and len(err) == 1 and needle in err[0] and "trained checkpoint" in err[0], err
    res = tmp_path / "resumed"
    code, err = _run_cli(["train", "--resume", str(checkpoint.parent), "--frames", "40", "--out", str(res),
                          "--set", "atmosphere.wind_directions_deg=[90,180]", "--set", "po4ao.policy_lr=0.0005",
                          "--quiet", "--no-eval"])
    assert code == 0, err
    saved = json.loads((res / "checkpoint" / "meta.json").read_text())["config"]
    assert saved["atmosphere"]["wind_directions_deg"] == [90.0, 180.0] and saved["po4ao"]["policy_lr"] == 0.0005
