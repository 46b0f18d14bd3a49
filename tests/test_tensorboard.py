"""``po4ao.experiments.tensorboard``: a point per episode for each tag, equal to the training record; truth tags only where the
loop reports truth; a missing extra is one line naming it."""

import sys

import numpy as np
import pytest
import torch
from foreign_loop import ForeignLoop
from test_foreign_loop import _model as loop_model

import po4ao
from po4ao.experiments.tensorboard import TAGS, TensorBoardError, TensorBoardLog

pytest.importorskip("tensorboard")  # CI installs the extra (.[tensorboard])


def _scalars(logdir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_one_point_per_episode_equal_to_the_record(tmp_path):
    torch.set_num_threads(1)
    loop = ForeignLoop(r0_px=3.0, noise=0.005, wind=(0.8, 0.32))
    model = loop_model(loop)
    cfg = po4ao.PO4AOConfig(history_obs=2, history_act=2, ensemble_size=2, filters=8, episode_frames=40,
                            warmup_episodes=2, warmup_noise=0.02, dynamics_iterations=5, policy_iterations=5,
                            handover_dynamics_iterations=5, handover_policy_iterations=5)
    ctl = po4ao.PO4AOController(model, 0.5, cfg, seed=0)
    log = TensorBoardLog(tmp_path / "tb")
    log.attach(ctl)
    po4ao.run_loop(loop, ctl, 4 * cfg.episode_frames, seed=1)
    log.close()
    got = _scalars(tmp_path / "tb")
    record = ctl.log
    episodes = len(record.po4ao_reward)
    assert episodes >= 3
    for tag, field in TAGS.items():
        values = getattr(record, field)
        finite = [(i, v) for i, v in enumerate(values) if np.isfinite(v)]
        if tag.startswith("truth/"):
            assert tag not in got  # this loop reports no truth: nothing is written, not NaN points
            continue
        if not finite:
            assert tag not in got
            continue
        steps = [s for s, _ in got[tag]]
        assert steps == [i for i, _ in finite], tag
        np.testing.assert_allclose([v for _, v in got[tag]], [v for _, v in finite], rtol=1e-6, err_msg=tag)
    assert len(got["loop/reward"]) == episodes


def test_missing_extra_is_named(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(TensorBoardError, match=r"po4ao\[tensorboard\]"):
        TensorBoardLog(tmp_path / "tb")
    assert not (tmp_path / "tb").exists()


@pytest.mark.e2e
def test_train_tensorboard_cli(tmp_path, capsys):
    """`po4ao train --tensorboard DIR` on tiny: a point per episode; truth tags on the simulated bench, equal to the
    checkpoint's record; a file where the folder should be is one line, before any work."""
    import json

    from po4ao.cli import main

    fast = ["--preset", "tiny", "--set", "po4ao.episode_frames=40", "--set", "po4ao.warmup_episodes=1",
            "--set", "eval.gain_candidates=[0.5]", "--set", "eval.gain_search_frames=30",
            "--set", "po4ao.handover_dynamics_iterations=5", "--set", "po4ao.handover_policy_iterations=5",
            "--set", "threads.training=1", "--quiet", "--no-eval"]
    (tmp_path / "a_file").write_text("x")
    try:
        code = main(["train", *fast, "--frames", "80", "--out", str(tmp_path / "bad"),
                     "--tensorboard", str(tmp_path / "a_file" / "tb")])
    except SystemExit as exc:
        code = exc.code
    assert code == 2 and "--tensorboard" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(["train", *fast, "--frames", "120", "--out", str(tmp_path / "run"),
                 "--tensorboard", str(tmp_path / "tb")]) == 0
    got = _scalars(tmp_path / "tb")
    record = json.loads((tmp_path / "run" / "checkpoint" / "meta.json").read_text())["log"]
    assert [s for s, _ in got["loop/reward"]] == [0, 1, 2]
    np.testing.assert_allclose([v for _, v in got["truth/residual_rms_nm"]], record["po4ao_rms_nm"], rtol=1e-6)
    np.testing.assert_allclose([v for _, v in got["truth/integrator_rms_nm"]], record["integrator_rms_nm"], rtol=1e-6)
