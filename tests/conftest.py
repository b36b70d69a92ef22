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
