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
    from po4ao.env import make_env

    return make_env(tiny_cfg)
