"""Files are not trusted, outputs are not shared, the machine's faults are one line (issue 25, second round):
names read from a checkpoint never become paths nor reach the terminal raw; a checkpoint's weights are bound to
what they were trained on; nothing is lost silently (a missing data set, two commands on one output folder); a full
disk leaves one line, no temporaries and the previous checkpoint whole."""

import contextlib
import copy
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from test_hostile_input import _run_cli as _cli  # (exit code, stderr lines) of one CLI call

from po4ao.cli import main
from po4ao.config import load_config
from po4ao.control.po4ao import CheckpointError
from po4ao.control.po4ao.checkpoint import read_training
from po4ao.infra.io import plain_name, printable
from po4ao.run.rollout import run_dir
from po4ao.sim.calibration import CacheError, cache_path

FAST = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=1",
        "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
        "--set", "po4ao.handover_dynamics_iterations=5", "--set", "po4ao.handover_policy_iterations=5",
        "--set", "threads.training=1", "--quiet", "--no-eval"]
RESUME = ["--frames", "40", "--quiet", "--no-eval"]
RUN = ["run", "--preset", "tiny", "--frames", "50", "--gain", "0.5", "--quiet"]


def _tree(root):
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*"))


def _temporaries(root):
    return [p for p in Path(root).rglob(".*") if ".tmp-" in p.name or p.name.endswith(".lock")]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A two-episode tiny training (its run folder)."""
    out = tmp_path_factory.mktemp("trained") / "run"
    assert main(["train", *FAST, "--frames", "80", "--out", str(out)]) == 0
    return out


def _copy(run, tmp_path, name="run"):
    dst = tmp_path / name
    shutil.copytree(run, dst)
    return dst


def _edit_meta(run, edit):
    path = run / "checkpoint" / "meta.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


# --- 1. names read from files: never a path, never raw on the terminal ------------------------------------------

PRESETS = {"traversal": "../../../x", "absolute": "/tmp/po4ao-absolute", "nul": "ti\x00ny",
           "ansi": "\x1b[31mred\x1b[0m", "newline": "tiny\nforged line", "long": "a" * 10_000, "dotdot": "a..b",
           "a list": ["tiny"], "a number": 7, "null": None, "empty": ""}


@pytest.mark.parametrize("case", sorted(PRESETS))
@pytest.mark.e2e
def test_crafted_preset_in_meta_is_refused_in_one_line_and_writes_nothing(checkpoint, tmp_path, case):
    run = _copy(checkpoint, tmp_path / "deep" / "er")
    _edit_meta(run, lambda m: m["config"].update(preset=PRESETS[case]))
    cache = tmp_path / "deep" / "er" / "cache"
    cache.mkdir()
    before = _tree(tmp_path)
    for argv in (["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet"],
                 ["train", "--resume", str(run), *RESUME],
                 ["export", "--checkpoint", str(run), "--format", "npz", "--out", str(tmp_path / "step.npz")]):
        code, err = _cli([*argv, "--cache-dir", str(cache)])
        assert code == 2 and len(err) == 1 and "config.preset" in err[0], (case, argv[0], err)
        assert err[0].isprintable() and "\x1b" not in err[0] and "\x00" not in err[0], err
        assert len(err[0]) < 400, err
    assert _tree(tmp_path) == before
    assert not Path("/tmp/po4ao-absolute").exists()


def test_text_from_a_file_is_escaped_on_the_terminal(checkpoint, tmp_path):
    run = _copy(checkpoint, tmp_path)
    _edit_meta(run, lambda m: m["log"].update({"\x1b[2J\x1b[31mowned\n": []}))
    code, err = _cli(["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet"])
    assert code == 2 and len(err) == 1 and "\x1b" not in err[0] and "\\x1b[2J" in err[0], err
    assert printable("a\x1bb\x00c\u202ed\n") == "a\\x1bb\\x00c\\u202ed\\n"
    assert printable("é ok") == "é ok" and len(printable("x" * 10**6)) < 3000


def test_a_bad_preset_never_names_a_cache_file_or_run_folder(tiny_cfg, tmp_path):
    import dataclasses

    from po4ao.config import ConfigError

    for bad in ("../x", "/abs", "a/b", "..", "x\x1b", ""):
        with pytest.raises(ConfigError, match="preset: must be a plain name"):  # refused where a config is made
            dataclasses.replace(tiny_cfg, preset=bad)
        cfg = copy.copy(tiny_cfg)
        object.__setattr__(cfg, "preset", bad)  # past that check: the cache's own refuses it too
        with pytest.raises(CacheError, match="not a plain name"):
            cache_path(cfg, tmp_path)
        with pytest.raises(ValueError, match="not a plain name"):
            run_dir(None, bad, "integrator", 0)
    assert all(plain_name(n) for n in ("tiny", "small", "vlt", "my-bench_2.1"))
    assert not any(plain_name(n) for n in ("../x", "a..b", ".hidden", "a" * 65, 3, None))
    assert list(tmp_path.iterdir()) == []


# --- 2. a checkpoint is bound to what it was trained on -----------------------------------------------------------

LIES = {
    "the sensor's modulation": (lambda m: m["config"]["wfs"].update(modulation_lambda_over_d=3.0),
                                "config.wfs.modulation_lambda_over_d"),
    "the turbulence (a changeable field)": (lambda m: m["config"]["atmosphere"].update(r0_m=0.3),
                                            "config.atmosphere.r0_m"),
    "a removed field": (lambda m: m["config"]["dm"].pop("pitch_m"), "config.dm.pitch_m"),
    "the loop's leak": (lambda m: m["loop_model"].update(leak=0.9), "loop_model.leak"),
    "the scale": (lambda m: m.update(scale_nm=m["scale_nm"] * 2), "scale_nm"),
}


@pytest.mark.parametrize("case", sorted(LIES))
def test_meta_json_that_lies_about_the_training_is_refused_naming_the_field(checkpoint, tmp_path, case):
    run = _copy(checkpoint, tmp_path)
    edit, field = LIES[case]
    _edit_meta(run, edit)
    for argv in (["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet", "--out", str(tmp_path / "e")],
                 ["train", "--resume", str(run), *RESUME]):
        code, err = _cli(argv)
        assert code == 2 and len(err) == 1 and field in err[0] and "weights" in err[0], (case, err)
    assert not (tmp_path / "e").exists()
    with pytest.raises(CheckpointError, match=field.replace(".", r"\.")):
        read_training(run)


@pytest.mark.e2e
def test_meta_json_of_another_training_is_refused(checkpoint, tmp_path):
    """Both halves valid on their own (another seed's meta.json, same config): the weights' scale differs."""
    run = _copy(checkpoint, tmp_path)
    other = tmp_path / "other"
    assert main(["train", *FAST, "--frames", "80", "--seed", "1", "--out", str(other)]) == 0
    shutil.copy(other / "checkpoint" / "meta.json", run / "checkpoint" / "meta.json")
    code, err = _cli(["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet"])
    assert code == 2 and len(err) == 1 and "not the one saved with weights.pt" in err[0], err


@pytest.mark.e2e
def test_old_checkpoint_without_the_binding_is_accepted_with_a_warning(checkpoint, tmp_path):
    run = _copy(checkpoint, tmp_path)
    path = run / "checkpoint" / "weights.pt"
    tensors = torch.load(path, weights_only=True)
    assert set(tensors["trained_on"]) == {"config", "loop_model", "scale_nm", "gain", "seed", "episodes_done"}
    del tensors["trained_on"]
    torch.save(tensors, path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_training(run)
    assert any("does not record what it was trained on" in str(w.message) for w in caught)
    proc = subprocess.run([sys.executable, "-m", "po4ao", "train", "--resume", str(run), *RESUME],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    expected = (f"po4ao: warning: {run / 'checkpoint' / 'meta.json'}: weights.pt does not record what it was trained "
                "on (saved by an older po4ao); meta.json's config is trusted as it is")
    assert [line for line in proc.stderr.splitlines() if "does not record" in line] == [expected], proc.stderr
    assert "Warning" not in proc.stderr, proc.stderr  # one line of ours, not Python's two
    assert "trained_on" in torch.load(path, weights_only=True)  # the next checkpoint carries it


# --- 3. no silent data loss --------------------------------------------------------------------------------------

def test_resume_without_the_data_set_is_refused_unless_asked(checkpoint, tmp_path):
    run = _copy(checkpoint, tmp_path)
    shutil.rmtree(run / "checkpoint" / "data")
    before = (run / "checkpoint" / "meta.json").read_bytes()
    code, err = _cli(["train", "--resume", str(run), *RESUME])
    assert code == 2 and len(err) == 1 and "data/" in err[0] and "--empty-data-set" in err[0], err
    assert "2 episodes" in err[0], err
    assert (run / "checkpoint" / "meta.json").read_bytes() == before
    code, err = _cli(["train", *FAST, "--frames", "80", "--empty-data-set", "--out", str(tmp_path / "new")])
    assert code == 2 and len(err) == 1 and "--empty-data-set" in err[0] and "--resume" in err[0], err
    assert _cli(["train", "--resume", str(run), *RESUME, "--empty-data-set"])[0] == 0
    meta = json.loads((run / "checkpoint" / "meta.json").read_text())
    assert meta["episodes_done"] == 3 and meta["dataset"]["episodes"] == 1


def test_a_data_set_that_is_not_the_recorded_one_is_refused(checkpoint, tmp_path):
    run = _copy(checkpoint, tmp_path)
    path = run / "checkpoint" / "meta.json"  # meta.json names one episode fewer than the data set it came with
    meta = json.loads(path.read_text())
    ids = meta["dataset"]["episode_ids"]
    meta["dataset"]["episode_ids"] = ids[1:]
    path.write_text(json.dumps(meta))
    for argv in (["train", "--resume", str(run), *RESUME],
                 ["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet"]):
        code, err = _cli(argv)
        assert code == 2 and len(err) == 1 and "episode_ids" in err[0] and "records" in err[0], err
    meta["dataset"]["episode_ids"] = ids  # as it was, but an episode file lost
    path.write_text(json.dumps(meta))
    lost = min((run / "checkpoint" / "data").glob("episode-*.npz"))
    lost.unlink()
    code, err = _cli(["evaluate", "--checkpoint", str(run), "--frames", "10", "--quiet"])
    assert code == 2 and len(err) == 1 and lost.name in err[0] and "missing" in err[0], err


_HOLDER = ("import sys, time\nfrom pathlib import Path\nfrom po4ao.infra.io import claim\n"
           "with claim(Path(sys.argv[1])):\n    print('held', flush=True)\n    time.sleep(600)\n")


def _hold(target):
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(target)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_an_output_folder_is_claimed_by_one_command_and_a_killed_claim_does_not_block(checkpoint, tmp_path):
    """Another process holds each output (as a running command would): every writing command is refused in one
    line before any work; killed with SIGKILL (no clean-up runs), its claim is gone and the command runs."""
    out = tmp_path / "out"
    commands = {
        "run": RUN + ["--out", str(out)],
        "train": ["train", *FAST, "--frames", "80", "--out", str(out)],
        "resume": ["train", "--resume", str(checkpoint), *RESUME, "--out", str(out)],
        "evaluate": ["evaluate", "--checkpoint", str(checkpoint), "--frames", "10", "--quiet", "--out", str(out)],
        "compare": ["compare", "--preset", "tiny", "--controllers", "integrator", "--seeds", "0", "--quiet",
                    "--out", str(out)],
        "experiment": ["experiment", "robustness", "--preset", "tiny", "--seeds", "0", "--quiet", "--out", str(out)],
        "export": ["export", "--checkpoint", str(checkpoint), "--format", "npz", "--out", str(out)],
    }
    holder = _hold(out)
    try:
        for name, argv in commands.items():
            t0 = time.perf_counter()
            code, err = _cli(argv)
            assert code == 2 and len(err) == 1 and "in use by another po4ao command" in err[0], (name, err)
            assert time.perf_counter() - t0 < 30, name  # refused before the work
        assert not out.exists() and (tmp_path / ".out.lock").exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / ".out.lock").exists()  # the dead holder's file stays; its lock went with it
    code, err = _cli(RUN + ["--out", str(out)])
    assert code == 0, err
    assert (out / "summary.json").is_file() and _temporaries(tmp_path) == []


@pytest.mark.e2e
def test_two_real_trainings_into_one_folder(tmp_path):
    """Two `po4ao train` processes on one --out: one finishes, the other is refused in one line."""
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    argv = [sys.executable, "-m", "po4ao", "train", *FAST, "--frames", "80", "--out", str(out)]
    procs = [subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = sorted((p.wait(timeout=300), p.communicate()[1].strip().splitlines()) for p in procs)
    (ok, _), (refused, err) = results
    assert ok == 0 and refused == 2, results
    assert len(err) == 1 and ("in use by another po4ao command" in err[0] or "not empty" in err[0]), err
    assert json.loads((out / "checkpoint" / "meta.json").read_text())["episodes_done"] == 2
    assert _temporaries(tmp_path) == []


# --- 4. the machine's faults: one line, nothing half-written ---------------------------------------------------

def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("where", ["weights", "meta"])
def test_full_disk_during_a_checkpoint_keeps_the_previous_one(checkpoint, tmp_path, monkeypatch, where):
    run = _copy(checkpoint, tmp_path)
    files = lambda: {str(p.relative_to(run)): p.read_bytes() for p in (run / "checkpoint").rglob("*") if p.is_file()}
    before = files()
    if where == "weights":
        monkeypatch.setattr("po4ao.control.po4ao.files.torch.save", _enospc)
    else:
        monkeypatch.setattr("po4ao.control.po4ao.files.atomic_write_text", _enospc)
    code, err = _cli(["train", "--resume", str(run), *RESUME])
    name = "weights.pt" if where == "weights" else "meta.json"
    assert code == 2 and len(err) == 1, err
    assert err[0] == f"po4ao: error: {run / 'checkpoint' / name}: cannot be written (No space left on device)", err
    assert files() == before
    assert _temporaries(tmp_path) == []
    monkeypatch.undo()
    assert read_training(run).meta["episodes_done"] == 2


@pytest.mark.e2e
def test_full_disk_during_figures_is_one_line_and_leaves_nothing(checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr("matplotlib.figure.Figure.savefig", _enospc)
    out = tmp_path / "r"
    code, err = _cli(RUN + ["--out", str(out)])  # a staged folder: nothing of it stays
    assert code == 2 and len(err) == 1 and err[0] == (f"po4ao: error: {out / 'timeseries.png'}: cannot be written "
                                                      "(No space left on device)"), err
    assert list(tmp_path.iterdir()) == []
    run = _copy(checkpoint, tmp_path)  # written in place: the previous figure stays whole
    figure = (run / "training.png").read_bytes()
    code, err = _cli(["train", "--resume", str(run), *RESUME])
    assert code == 2 and len(err) == 1 and err[0] == (f"po4ao: error: {run / 'training.png'}: cannot be written "
                                                      "(No space left on device)"), err
    assert (run / "training.png").read_bytes() == figure
    assert read_training(run).meta["episodes_done"] == 3  # the checkpoint of the episode was written before
    assert _temporaries(tmp_path) == []


def test_full_disk_in_the_calibration_cache_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr("astropy.io.fits.HDUList.writeto", _enospc)
    cache = tmp_path / "cache"
    code, err = _cli(["calibrate", "--preset", "tiny", "--cache-dir", str(cache), "--quiet"])
    path = cache_path(load_config("tiny"), cache)
    assert code == 2 and len(err) == 1 and err[0] == (f"po4ao: error: {path}: cannot be written "
                                                      "(No space left on device)"), err
    assert list(cache.iterdir()) == []


def test_a_cache_path_that_cannot_be_written_fails_before_the_calibration(tmp_path, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("the calibration was measured")

    monkeypatch.setattr("po4ao.sim.calibration.calibration.build_calibration", never)
    cache = tmp_path / "cache"
    path = cache_path(load_config("tiny"), cache)
    path.mkdir(parents=True)
    for argv in (["calibrate", "--preset", "tiny", "--quiet"], RUN + ["--out", str(tmp_path / "r")]):
        code, err = _cli([*argv, "--cache-dir", str(cache)])
        assert code == 2 and len(err) == 1 and str(path) in err[0] and "is a folder" in err[0], err
    path.rmdir()
    monkeypatch.setattr("tempfile.TemporaryFile", lambda *a, **k: _enospc())
    code, err = _cli(["calibrate", "--preset", "tiny", "--cache-dir", str(cache), "--quiet"])
    assert code == 2 and len(err) == 1 and str(path) in err[0] and "cannot be written" in err[0], err
    assert not (tmp_path / "r").exists()


@contextlib.contextmanager
def _tmpfs(path, size):
    path.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                          check=False)
    if proc.returncode != 0:
        pytest.skip("mounting a tmpfs is not permitted here")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=False)


@pytest.mark.e2e
def test_a_really_full_disk_during_run(tmp_path):
    """A 64 KiB tmpfs: `run`'s telemetry fits, its figures do not."""
    with _tmpfs(tmp_path / "small", "64k") as disk:
        proc = subprocess.run([sys.executable, "-m", "po4ao", *RUN, "--out", str(disk / "run")], capture_output=True,
                              text=True, timeout=300, check=False)
        err = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(err) == 1, err
        assert err[0].startswith(f"po4ao: error: {disk / 'run'}/") and "No space left on device" in err[0], err
        assert list(disk.iterdir()) == []
