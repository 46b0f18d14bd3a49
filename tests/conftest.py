import os

import pytest
from threadpoolctl import threadpool_limits

threadpool_limits(limits=1)  # as `make test` and CI: one BLAS thread (the simulation's products are small)


@pytest.fixture(scope="session", autouse=True)
def _calibration_cache(tmp_path_factory):
    """Every test uses one private calibration cache."""
    path = tmp_path_factory.mktemp("po4ao-cache")
    old = os.environ.get("PO4AO_CACHE")
    os.environ["PO4AO_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("PO4AO_CACHE", None)
    else:
        os.environ["PO4AO_CACHE"] = old


@pytest.fixture(scope="session")
def tiny_cfg():
    from po4ao.config import load_config

    return load_config("tiny")


@pytest.fixture(scope="session")
def tiny_env(tiny_cfg, _calibration_cache):
    from po4ao.sim import make_env

    return make_env(tiny_cfg)


SHORT_HANDOVER = ("--set", "po4ao.handover_dynamics_iterations=20", "--set", "po4ao.handover_policy_iterations=10")
SHORT_EVAL = ("--set", "eval.frames=100", "--set", "eval.settle_frames=30", "--set", "eval.gain_search_frames=90",
              "--set", "eval.gain_candidates=[0.4,0.7,1.0]")
QUICK = ("--frames", "400", "--set", "po4ao.warmup_episodes=1", *SHORT_HANDOVER, *SHORT_EVAL)
"""A two-episode protocol (one warm-up, one policy episode, a short hand-over fit, three gains tried, short
evaluations) for the tests of an
experiment's plumbing: its files, its report and its resumption. What the learning reaches is tested on the
full `tiny` protocol elsewhere (test_cli, test_po4ao, test_supervisor)."""
