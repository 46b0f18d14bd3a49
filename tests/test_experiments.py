"""`po4ao experiment`: the robustness grid on one `tiny` point, its files, and a re-run that skips it."""

import json
import shlex

import numpy as np
import pytest
from conftest import QUICK, SHORT_EVAL, SHORT_HANDOVER

from po4ao.cli import main


@pytest.mark.e2e
def test_robustness_grid_point_and_resume(tmp_path, capsys):
    import torch

    # as in the full suite: this process has already run torch's thread pools before the grid starts workers
    torch.nn.functional.conv2d(torch.randn(8, 4, 32, 32), torch.randn(8, 4, 3, 3)).sum().item()
    out = tmp_path / "grid"
    argv = ["experiment", "robustness", "--preset", "tiny", "--seeds", "0", *QUICK,
            "--conditions", "mag5", "--workers", "2", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["condition"] == "mag5" and run["seed"] == 0 and run["aborted"] is None
    assert run["worst_episode_rms_ratio"] is not None and run["reward_ratio"] > 0
    # at 5 mag the noise floor is shared by both controllers: without it the ratio can only grow
    assert run["reward_ratio_noiseless"] is not None
    assert (run["reward_ratio_noiseless"] - 1) * (run["reward_ratio"] - 1) >= 0
    assert abs(run["reward_ratio_noiseless"] - 1) >= 0.95 * abs(run["reward_ratio"] - 1)  # noise powers: sampled
    assert (out / "mag5__seed0" / "summary.json").is_file()
    cfg = (out / "mag5__seed0" / "config.yaml").read_text()
    assert "magnitude: 5" in cfg
    assert "| mag5 | 0 |" in (out / "report.md").read_text()
    before = (out / "mag5__seed0" / "summary.json").stat().st_mtime_ns
    # the report's command is the one that ran (the frames and every --set): run again, it finds the run done
    command = shlex.split(res["command"])
    assert command[:3] == ["po4ao", "experiment", "robustness"] and "--frames" in command
    assert "po4ao.handover_policy_iterations=10" in command and f"`{res['command']}`" in (out / "report.md").read_text()
    assert main([*command[1:], "--out", str(out), "--quiet"]) == 0  # done: skipped, not re-run
    assert (out / "mag5__seed0" / "summary.json").stat().st_mtime_ns == before
    assert json.loads((out / "results.json").read_text())["runs"][0]["reward_ratio"] == run["reward_ratio"]
    capsys.readouterr()
    # a finished run made with other settings is not passed off as this command's, nor overwritten
    for changed, named in ((["--set", "po4ao.policy_lr=0.002"], "po4ao.policy_lr"), (["--frames", "600"], "--frames")):
        assert main([*argv, *changed]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and named in err and "mag5__seed0" in err, err
    assert (out / "mag5__seed0" / "summary.json").stat().st_mtime_ns == before


def test_experiment_list_and_bad_names(capsys):
    assert main(["experiment", "--list"]) == 0
    assert "robustness" in capsys.readouterr().out
    assert main(["experiment", "nope"]) == 2
    assert main(["experiment", "robustness", "--conditions", "mars", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "experiment" in err[0] and "--conditions" in err[1]


@pytest.mark.parametrize("name", ["data-mismatch", "optical-gain", "elt-scale"])
@pytest.mark.parametrize("flag", [["--conditions", "preset"], ["--workers", "2"], ["--engine", "ray"],
                                  ["--address", "auto"]])
def test_protocol_experiments_refuse_grid_flags(tmp_path, capsys, name, flag):
    """A flag an experiment would not honour is refused, not silently dropped."""
    assert main(["experiment", name, "--out", str(tmp_path / "x"), "--quiet", *flag]) == 2
    err = capsys.readouterr().err.strip()
    assert flag[0] in err and len(err.splitlines()) == 1 and not (tmp_path / "x").exists()


@pytest.mark.e2e
def test_paper_experiment_ideal_wfs_on_tiny(tmp_path):
    """A paper experiment end to end: the ideal sensor (piston-free, every mode controlled) trains and the
    report sets the paper's value beside ours."""
    out = tmp_path / "ideal"
    argv = ["experiment", "ideal-wfs", "--preset", "tiny", "--seeds", "0", *QUICK, "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["condition"] == "ideal" and run["aborted"] is None and run["contrast_gain_2_6"] > 0
    assert res["paper"]["ideal"]["value"].startswith("20-90x")
    assert "kind: ideal" in (out / "ideal__seed0" / "config.yaml").read_text()
    # the ideal-sensor loop holds: no runaway from a piston leak (it used to reach 400 nm)
    assert run["residual_rms_nm_integrator"] < 60
    report = (out / "report.md").read_text()
    assert "20-90x" in report and "| ideal |" in report
    # the paper's "20-90x" is a range over separation: the per-annulus extremes over the corrected band, from the
    # evaluation's own profiles, agree with the training summary and are in the report
    summary = json.loads((out / "ideal__seed0" / "summary.json").read_text())
    ev, cr = summary["evaluation"], summary["control_radius_lambda_over_d"]
    sep = np.array(ev["integrator"]["contrast_profile"]["separation_lambda_over_d"])
    gain = (np.array(ev["integrator"]["contrast_profile"]["raw_contrast"])
            / np.array(ev["po4ao"]["contrast_profile"]["raw_contrast"]))[(sep >= 1) & (sep <= 0.75 * cr)]
    assert gain.size >= 3
    assert run["contrast_gain_band_min"] == pytest.approx(gain.min()) and run["contrast_gain_band_max"] == pytest.approx(gain.max())
    band = summary["contrast_gain_range"]
    assert (band["min"], band["max"], band["to_lambda_over_d"]) == (run["contrast_gain_band_min"], run["contrast_gain_band_max"], 0.75 * cr)
    assert f"| {res['conditions']['ideal']['contrast_gain_band_min']['mean']:.1f}-" in report


def test_experiment_default_presets(capsys):
    assert main(["experiment", "--list"]) == 0
    out = capsys.readouterr().out
    assert "lab-winds" in out and "default preset: lab" in out and "noise" in out


@pytest.mark.e2e
def test_data_mismatch_on_tiny(tmp_path):
    out = tmp_path / "dm"
    argv = ["experiment", "data-mismatch", "--preset", "tiny", "--seeds", "0", *QUICK, "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["contrast_gain_2_6"] > 0 and len(run["recovery_ratios"]) == 5
    trained = (out / "seed0" / "trained" / "config.yaml").read_text()
    evaluated = (out / "seed0" / "evaluated" / "config.yaml").read_text()
    assert "- 10.0\n  - 15.0" in trained and "- 20.0\n  - 30.0" in evaluated  # tiny's winds: 20, 30 m/s
    assert "capacity_episodes: 5" in evaluated
    # the supervisor compares with the integrator on the true winds (twice as fast: a larger temporal error),
    # not with the level measured on the training winds
    log = json.loads((out / "seed0" / "trained" / "checkpoint" / "meta.json").read_text())["log"]
    trained_level = -sum(log["integrator_reward"]) / len(log["integrator_reward"])  # the baseline's observed power
    ev = json.loads((out / "seed0" / "evaluated" / "summary.json").read_text())["evaluation"]["po4ao"]
    assert ev["supervisor"]["primed_level_nm2"] > 1.2 * trained_level
    assert "frames to recover" in (out / "report.md").read_text()


@pytest.mark.e2e
def test_optical_gain_on_tiny(tmp_path):
    """The measured modal optical gains follow the physics: below 1 on a closed-loop residual, and lower at
    600 nm than at 850 nm (the same optical path is a larger phase); PO4AO's shadow gains are recorded."""
    out = tmp_path / "og"
    argv = ["experiment", "optical-gain", "--preset", "tiny", "--seeds", "0", *QUICK, "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    by_wl = {r["wavelength_nm"]: r for r in res["runs"]}
    for band, og850 in by_wl[850]["optical_gain"].items():
        assert 0.5 < by_wl[600]["optical_gain"][band] < og850 < 1.02, band
    for r in res["runs"]:
        assert all(0 < v < 5 for v in r["effective_gain"].values())
    assert (out / "optical_gain.png").is_file() and "measured optical gain" in (out / "report.md").read_text()


@pytest.mark.e2e
def test_cnn_table_on_tiny(tmp_path):
    """Table 3 end to end on one design: the design's networks are the ones trained, its inference time is
    measured at VLT and ELT size, and the report sets the paper's numbers beside ours."""
    out = tmp_path / "cnn"
    argv = ["experiment", "cnn-table", "--preset", "tiny", "--seeds", "0", *QUICK, "--conditions", "cnn1",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["condition"] == "cnn1" and run["aborted"] is None and run["train_seconds_per_episode"] > 0
    cfg = (out / "cnn1__seed0" / "config.yaml").read_text()  # tiny's own networks have 16 filters and k = m = 4
    assert "filters: 32" in cfg and "history_obs: 10" in cfg and "history_act: 10" in cfg
    t = res["timing"]["designs"]["cnn1"]
    assert res["timing"]["grids"] == {"vlt": 41, "elt": 121}
    # the cost grows with the image: 121x121 is 8.7x the pixels of 41x41
    assert 0 < t["inference_ms_vlt"] < t["inference_ms_elt"]
    report = (out / "report.md").read_text()
    assert "| cnn1 | 32 | 10 | 0.29 / 0.35 |" in report and "95.61 / -4101" in report


def test_cnn_table_inference_grows_with_filters():
    from po4ao.experiments.cnn_table import inference_ms

    assert inference_ms(128, 10, 41, repeats=5) > inference_ms(32, 10, 41, repeats=5)


@pytest.mark.e2e
def test_elt_scale_on_tiny(tmp_path, capsys):
    """The ELT-scale protocol end to end at tiny size: the calibration is built when missing (with its cost
    estimated first) and loaded when cached, the control steps are timed, the short loop runs with the
    protocol's shortened warm-up and the user's --set winning over it, and a re-run does not train again."""
    out, cache = tmp_path / "elt", tmp_path / "cache"
    argv = ["experiment", "elt-scale", "--preset", "tiny", "--seeds", "0", "--cache-dir", str(cache),
            *SHORT_EVAL, *SHORT_HANDOVER, "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "no cached calibration" in printed and "push-pull sensor passes" in printed
    res = json.loads((out / "results.json").read_text())
    cal, t = res["calibration"], res["timing"]
    assert not cal["cached"] and cal["estimate_seconds"] > 0 and cal["calibration_seconds"] > 0
    for key in ("frame", "integrator_step", "po4ao_step"):
        assert 0 < t[key]["median_ms"] <= t[key]["p99_ms"]
    (run,) = res["runs"]
    assert run["aborted"] is None and run["warmup_episodes"] == 2 and run["episodes"] == 4  # 2 + POLICY_EPISODES
    assert run["train_seconds_per_episode"] > 0 and run["reward_ratio"] > 0
    evaluated = (out / "seed0" / "config.yaml").read_text()
    assert "frames: 100" in evaluated and "warmup_episodes: 2" in evaluated  # the user's --set won
    report = (out / "report.md").read_text()
    assert "0.37 ms" in report and "| 0 | 4 (2) |" in report
    before = (out / "seed0" / "summary.json").stat().st_mtime_ns
    assert main(argv) == 0  # the calibration now comes from the cache and the seed is not trained again
    assert json.loads((out / "results.json").read_text())["calibration"]["cached"]
    assert (out / "seed0" / "summary.json").stat().st_mtime_ns == before


def test_cost_estimate_counts_the_protocol(tiny_cfg):
    """The estimate is the protocol's own arithmetic: every loop frame (gain search, baseline and PO4AO
    training, three evaluations with their settling) at the measured frame cost, and every Adam step."""
    from po4ao.experiments.cost import Costs, duration, measure_costs, run_seconds

    e, p = tiny_cfg.eval, tiny_cfg.po4ao
    frames = len(e.gain_candidates) * e.gain_search_frames + 2 * 7 * p.episode_frames + 3 * (e.settle_frames + e.frames)
    assert run_seconds(Costs(1.0, 0.0, 0.0, 0.0), tiny_cfg, 7) == frames
    steps = 7 * p.dynamics_iterations + p.handover_dynamics_iterations
    assert run_seconds(Costs(0.0, 0.0, 1.0, 0.0), tiny_cfg, 7) == steps
    measured = measure_costs(tiny_cfg, repeats=1)
    assert all(v > 0 for v in (measured.frame, measured.science, measured.dynamics_step, measured.policy_step))
    assert (duration(42), duration(1020), duration(3.5 * 3600)) == ("42 s", "17 min", "3.5 h")


@pytest.mark.e2e
def test_disturbance_point_on_tiny(tmp_path):
    """One point of the disturbance grid (the change of conditions with the walks and the lines: ``combined``): the
    four controllers on the same disturbance, PO4AO's true power against the EOF's from their residuals, what of the
    observed gain the truth sees, the frames to settle read from the evaluation's time course, the target."""
    from po4ao.experiments.disturbances import settle_frames

    out = tmp_path / "dist"
    # the change after every tuning trial (the gain search's 90 frames, the EOF's 50 + 90), as on `small` (frame 600)
    argv = ["experiment", "disturbances", "--preset", "tiny", "--seeds", "0", *QUICK, "--set", "eval.settle_frames=150",
            "--conditions", "combined", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["aborted"] is None and run["hard"] is True
    p = {n: run[f"residual_power_nm2_{n}"] for n in ("integrator", "eof", "po4ao", "ideal")}
    assert all(v is not None and v > 0 for v in p.values()) and p["ideal"] < p["integrator"]
    assert run["power_ratio_eof_over_po4ao"] == pytest.approx(p["eof"] / p["po4ao"])
    assert run["target_met"] == (run["power_ratio_eof_over_po4ao"] >= 1.3)
    seen = run["true_vs_observed_po4ao"]
    assert seen["true"] == pytest.approx(p["integrator"] / p["po4ao"])
    assert run["change_at_eval_frame"] == 40 and set(run["settle_frames"]) == {"integrator", "eof", "po4ao", "ideal"}
    assert "| combined | 0 |" in (out / "report.md").read_text()
    # the settling, on a made-up time course: a jump at block 5, within 10 % of the level from block 8 on (the three
    # blocks from block 7 average 1.22)
    blocks = [1.0] * 5 + [4.0, 3.0, 1.6, 1.05, 1.0, 1.0] + [1.0] * 10
    assert settle_frames(blocks, 5 * 20) == 3 * 20
    assert settle_frames(blocks[:12], 5 * 20) is None  # too short to say


@pytest.mark.e2e
def test_geometry_point_on_tiny(tmp_path):
    """One point of the geometry grid: the integrator, the tuned EOF, PO4AO and the reference on the same turbulence,
    the excess each removes computed from their residuals, the wind's shift per frame in pitches, and a re-run that
    finds the point done."""
    from po4ao.experiments.grid import excess_removed

    out = tmp_path / "geo"
    argv = ["experiment", "geometry", "--preset", "tiny", "--seeds", "0", *QUICK, "--conditions", "small",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["aborted"] is None
    r = {n: run[f"residual_rms_nm_{n}"] for n in ("integrator", "eof", "po4ao", "ideal")}
    assert all(v is not None and v > 0 for v in r.values()) and r["ideal"] < r["integrator"]
    assert run["excess_removed_po4ao"] == pytest.approx(excess_removed(r["integrator"], r["po4ao"], r["ideal"]))
    assert run["shift_per_frame_pitch"]["min"] == pytest.approx(20 / 1000 / 0.125)  # tiny: 20 and 30 m/s, 0.125 m
    assert run["residual_controlled_rms_nm_ideal"] < run["residual_controlled_rms_nm_integrator"]
    assert "| small | 0 |" in (out / "report.md").read_text()
    assert isinstance(run["eof_kept_integrator"], bool)
    stamp = (out / "small__seed0" / "results.json").stat().st_mtime_ns
    assert main(argv) == 0  # done: kept
    assert (out / "small__seed0" / "results.json").stat().st_mtime_ns == stamp
