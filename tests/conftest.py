import os

import numpy as np
import pytest

from paamp_bench.library import default_library_path, load_library
from paamp_bench.systems import SYSTEMS

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def libraries():
    """The committed libraries, loaded (and hash-checked) once per session."""
    return {sid: load_library(default_library_path(sid), sid) for sid in SYSTEMS}


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
