"""Shared fixtures: devices, seeds, a synthetic scene built independently with numpy."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from hypothesis import settings

# Property tests draw the same examples on every run (CI must not fail on a fresh random draw);
# HYPOTHESIS_PROFILE=explore draws new random examples each run, to hunt for counterexamples.
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

os.environ.setdefault("NACNET_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "nacnet-tests"))
SHARED_DATA = os.environ.get(
    "NACNET_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    """Runs a test on CPU, and on CUDA when present."""
    return torch.device(request.param)


@pytest.fixture
def cuda_device() -> torch.device:
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    return torch.device("cuda")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


#: ``NACNET_REQUIRE_SHARED=1`` (set by ``.ci/run``): a missing ``../shared`` reference fails the
#: tests that need it instead of skipping them, so CI cannot stay green without its references.
REQUIRE_SHARED = os.environ.get("NACNET_REQUIRE_SHARED", "0") not in ("", "0")


def require_shared(path: str | os.PathLike, what: str = "shared data") -> str:
    """Skip the calling test (fail it under ``NACNET_REQUIRE_SHARED=1``) when ``path`` is missing."""
    path = os.path.abspath(path)
    if not os.path.exists(path):
        msg = f"{what} not found at {path}"
        if REQUIRE_SHARED:
            pytest.fail(f"{msg} (NACNET_REQUIRE_SHARED=1: the references must be present)", pytrace=False)
        pytest.skip(msg)
    return path


@pytest.fixture
def shared_data() -> str:
    return require_shared(SHARED_DATA)


@pytest.fixture
def needs_lund_door() -> str:
    """The lund_door development set (``usefixtures``), skipped or failed as :func:`require_shared`."""
    return require_shared(os.path.join(SHARED_DATA, "lund_door", "pairs.txt"), "the lund_door development set")


@pytest.fixture(scope="module")
def model():
    """A seeded random dim-16 NACNet (``helpers.tiny_model()``)."""
    from helpers import tiny_model

    return tiny_model()


@pytest.fixture(scope="module")
def oracle():
    """A dim-16 NACNet that classifies every match an inlier (``helpers.tiny_model(all_inlier=True)``)."""
    from helpers import tiny_model

    return tiny_model(all_inlier=True)
