"""The CLI end to end on `tiny`, and every kind of bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from po4ao.cli import main


def test_presets(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("tiny", "small", "lab", "vlt", "elt"):
        assert name in out


@pytest.mark.e2e
def test_run_integrator_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--preset", "tiny", "--frames", "120", "--seed", "0", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("controller", "preset", "frames", "seed", "residual_rms_nm", "strehl", "reward_mean", "gain"):
        assert key in s
    assert s["controller"] == "integrator" and s["frames"] == 120 and s["gain_search"]
    prof = s["contrast_profile"]
    assert len(prof["separation_lambda_over_d"]) == len(prof["raw_contrast"]) > 4
    for f in ("config.yaml", "telemetry.npz", "timeseries.png", "contrast.png"):
        assert (out / f).is_file()
    assert "report:" in capsys.readouterr().out


@pytest.mark.e2e
def test_run_reference(tmp_path):
    out = tmp_path / "ideal"
    assert main(["run", "--preset", "tiny", "--controller", "ideal", "--frames", "60", "--out", str(out),
                 "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["controller"] == "ideal"


@pytest.mark.parametrize("args, needle", [
    (["--preset", "nope"], "preset"),
    (["--set", "atmosphere.r0_m=-1"], "atmosphere.r0_m"),
    (["--set", "loop.delay_frames=0"], "loop.delay_frames"),
    (["--set", "dm.actuators_across=4"], "dm.actuators_across"),
    (["--set", "wfs.bogus=1"], "wfs.bogus"),
    (["--config", "/nonexistent/file.yaml"], "/nonexistent/file.yaml"),
    (["--gain", "-3"], "--gain"),
    (["--frames", "0"], "--frames"),
])
def test_bad_input_one_line_exit_2(tmp_path, capsys, args, needle):
    out = tmp_path / "never"
    argv = ["run", "--preset", "tiny", "--frames", "50", "--out", str(out), "--quiet"]
    # later options win in argparse
    code = main(argv + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("po4ao: error:")
    assert not out.exists()


@pytest.mark.e2e
def test_bad_input_no_traceback_in_a_real_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "po4ao", "run", "--set", "atmosphere.r0_m=-1",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "atmosphere.r0_m" in proc.stderr


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    code = main(["train", "--preset", "tiny", "--frames", "2400", "--seed", "1", "--out", str(out), "--quiet"])
    assert code == 0
    return out


@pytest.mark.e2e
def test_po4ao_beats_integrator_on_same_realisation(trained):
    """Learning against the baseline: same turbulence and noise seeds, final evaluation on a shared seed."""
    s = json.loads((trained / "summary.json").read_text())
    assert s["residual_rms_nm"] < s["residual_rms_nm_integrator"]
    assert s["reward_ratio"] > 1.2
    assert s["strehl_po4ao"] > s["strehl_integrator"]
    assert s["frames_to_beat_integrator"] is not None
    assert s["strehl_ideal"] >= s["strehl_po4ao"] - 0.01
    for key in ("contrast_gain", "train_seconds_per_episode", "evaluation"):
        assert key in s
    for f in ("training.png", "contrast_profile.png", "contrast_images.png", "telemetry.npz", "config.yaml"):
        assert (trained / f).is_file()
    z = np.load(trained / "telemetry.npz")
    assert len(z["train_po4ao_episode_reward"]) == len(z["train_integrator_episode_reward"]) == 12
    m = s["metrics"]  # namespaced scalars, the same numbers as the nested summary
    assert m["eval/po4ao/strehl"] == s["strehl_po4ao"] and m["eval/integrator/strehl"] == s["strehl_integrator"]
    assert m["train/trips"] == s["supervisor"]["trips"] and "train/validation_loss" in m
    members = [m[f"train/validation_loss_member/{e}"] for e in range(3)]  # tiny: 3 members, each its own loss
    assert np.mean(members) == pytest.approx(m["train/validation_loss"]) and len(set(members)) == 3
    # what of the observed gain the truth sees, from the two evaluations' own numbers
    seen, po, it = s["true_vs_observed"], s["evaluation"]["po4ao"], s["evaluation"]["integrator"]
    assert seen["observed"] == pytest.approx(s["reward_ratio"])
    assert seen["true"] == pytest.approx(it["residual_power_nm2"] / po["residual_power_nm2"])
    assert seen["true_controlled"] == pytest.approx(it["residual_controlled_power_nm2"] / po["residual_controlled_power_nm2"])
    assert seen["share_true"] == pytest.approx(np.log(seen["true"]) / np.log(seen["observed"]))
    assert z["train_validation_loss_members"].shape == (12, 3)
    # the supervised PO4AO was evaluated: its supervisor's record is there
    assert "trips" in s["evaluation"]["po4ao"]["supervisor"]


def test_the_observed_gain_is_split_by_what_the_truth_sees():
    """Observed 2x, a noiseless sensor 1.8x, the controlled modes 1.5x, the whole residual 1.2x: in logarithms, 15 %
    of the observed gain is the noise, 26 % the sensor (aliasing, optical gain), 26 % what the science camera sees."""
    from po4ao.run.metrics import true_vs_observed

    base = {"reward_mean": -2.0, "reward_mean_noiseless": -1.8, "residual_controlled_power_nm2": 1.5,
            "residual_power_nm2": 1.2}
    cand = {"reward_mean": -1.0, "reward_mean_noiseless": -1.0, "residual_controlled_power_nm2": 1.0,
            "residual_power_nm2": 1.0}
    seen = true_vs_observed(base, cand)
    assert seen["observed"] == pytest.approx(2.0) and seen["true"] == pytest.approx(1.2)
    assert seen["share_noise"] == pytest.approx(np.log(2 / 1.8) / np.log(2))
    assert seen["share_sensor"] == pytest.approx(np.log(1.8 / 1.5) / np.log(2))
    assert seen["share_true"] == pytest.approx(np.log(1.2) / np.log(2))
    assert "share_true" not in true_vs_observed(base, {**base, "reward_mean": -2.001})  # no gain to split
    assert true_vs_observed({}, cand) is None


@pytest.mark.e2e
def test_evaluate_and_resume(trained, tmp_path):
    ev = tmp_path / "ev"
    assert main(["evaluate", "--checkpoint", str(trained), "--frames", "60", "--out", str(ev), "--quiet"]) == 0
    same = json.loads((ev / "summary.json").read_text())
    assert same["eval_frames"] == 60
    level = json.loads((trained / "checkpoint" / "meta.json").read_text())["integrator_level_nm2"]
    assert same["evaluation"]["po4ao"]["supervisor"]["primed_level_nm2"] == level  # same conditions: kept
    # other winds: the supervisor's reference is the integrator's level on them (twice the speed: more power)
    fast = tmp_path / "fast"
    assert main(["evaluate", "--checkpoint", str(trained), "--frames", "60", "--out", str(fast), "--quiet",
                 "--set", "atmosphere.wind_speeds_mps=[40,60]"]) == 0
    moved = json.loads((fast / "summary.json").read_text())["evaluation"]["po4ao"]["supervisor"]["primed_level_nm2"]
    assert level is not None and moved > 1.2 * level
    res = tmp_path / "resumed"
    assert main(["train", "--resume", str(trained), "--frames", "200", "--out", str(res), "--quiet",
                 "--no-eval"]) == 0
    s = json.loads((res / "summary.json").read_text())
    assert s["episodes"] == 13
    meta = json.loads((res / "checkpoint" / "meta.json").read_text())
    assert meta["episodes_done"] == 13 and meta["segments"] == 2


@pytest.mark.e2e
def test_the_deployed_policy_is_the_one_that_drove_the_best_episode(trained):
    """Training keeps the version that drove its best whole episode (its observed power over the integrator level
    the supervisor measured: no replayed baseline, which a bench would not have); a last round that regressed,
    and never drove the loop, is not what gets evaluated."""
    from po4ao.control.po4ao.checkpoint import read_training, resume_state
    from po4ao.experiments.train import final_evaluation
    from po4ao.sim import make_env

    saved = read_training(trained / "checkpoint")
    log, ver, W = saved.meta["log"], saved.meta["verified"], saved.cfg.po4ao.warmup_episodes
    whole = [e for e in range(W, len(log["po4ao_reward"])) if log["fallback_frames"][e] == 0 and log["trips"][e] == 0]
    scores = {e: -log["po4ao_reward"][e] / log["integrator_level"][e] for e in whole}
    assert whole and ver["episode"] == min(scores, key=scores.get) and ver["score"] == pytest.approx(scores[ver["episode"]])
    s = json.loads((trained / "summary.json").read_text())
    assert s["deployed_policy"]["verified_on_episode"] == ver["episode"]
    assert s["deployed_policy"]["power_ratio_to_integrator_level"] < 1  # it beat the integrator on its own episode
    cfg = saved.cfg
    env = make_env(cfg)
    state = resume_state(saved, env.model)
    assert state.verified is not None and state.deployed().version == ver["version"]
    # a round that regressed: the newest weights turned into a controller that opens the loop
    with torch.no_grad():
        for p in state.learner.policy.parameters():
            p.mul_(-40.0)
    newest = state.learner.snapshot()
    assert any(not torch.equal(newest.weights[k], w) for k, w in state.deployed().weights.items())
    evaluation, _ = final_evaluation(state, env.loop, cfg, 100, False)
    po, it = evaluation["po4ao"], evaluation["integrator"]
    assert not po["supervisor"]["trips"] and po["residual_rms_nm"] < it["residual_rms_nm"], (po, it)


class _Payload:
    def __reduce__(self):
        return (print, ("payload ran",))


@pytest.mark.e2e  # reads the module's training
def test_crafted_checkpoint_refused_by_cli(trained, tmp_path, capsys):
    import shutil

    ck = tmp_path / "ck"
    shutil.copytree(trained / "checkpoint", ck)
    torch.save({"policy": _Payload()}, ck / "weights.pt")
    assert main(["evaluate", "--checkpoint", str(ck), "--out", str(tmp_path / "e"), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert "payload ran" not in captured.out
    assert "weights.pt" in captured.err and "refused" in captured.err


@pytest.mark.parametrize("command", ["run", "train"])
def test_dangerous_or_impossible_out_is_refused_before_work(tmp_path, monkeypatch, capsys, command):
    """`--out ""` once replaced (deleted) the current folder; a file, a path under a file and a symlink
    are refused too, in one line, before any simulation."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    (tmp_path / "afile").write_text("x")
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    for out in ("", ".", "afile", "afile/sub", "link"):
        code = main([command, "--preset", "tiny", "--frames", "400", "--out", out, "--quiet"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("po4ao: error: --out"), (out, err)
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "keep.txt", "link", "real"]


def test_usage_errors_are_one_line(capsys):
    for argv in (["run", "--frames", "ten"], ["run", "--seed", "-1"], ["train", "--seed", "x"], ["nope"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("po4ao: error:"), (argv, err)
