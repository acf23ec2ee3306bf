"""Shared test setup: one Warp init per session, quiet output, kernel cache kept between runs."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import warp as wp

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING
wp.init()

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout (read-only); tests that need it skip if absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not present")
    return SHARED


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def device() -> str:
    """Tests run on the CPU (CI has no GPU); set LSW_TEST_DEVICE=cuda:0 to run them on a GPU."""
    return os.environ.get("LSW_TEST_DEVICE", "cpu")
