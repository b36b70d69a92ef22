import os

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("AMPC_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "ampc-reference"))


@pytest.fixture(scope="session")
def bicycle():
    from ampc.plants import load_plant

    return load_plant("bicycle")


@pytest.fixture(scope="session")
def double_integrator():
    from ampc.plants import load_plant

    return load_plant("double_integrator")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def pytest_collection_modifyitems(config, items):
    """The long tests (marked ``slow``) first, the rest in their order: under ``-n 2`` a long test
    collected last would run alone at the end while the other worker idles."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
