"""Shared fixtures.  Importing lpvjax enables float64 in JAX for the whole run."""

import os
from pathlib import Path

# compile counters in the tests need real compilations: no persistent cache in the test run
os.environ["LPVJAX_CACHE_DIR"] = "off"

import numpy as np
import pytest

import lpvjax  # noqa: F401

#: Real measured data (Plett, CC BY-NC-SA 4.0); tests that need it skip when it is absent.
PLETT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plett_a123"


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def plett_path():
    if not (PLETT / "campaign.json").is_file():
        pytest.skip(f"real A123 data not present at {PLETT}")
    return PLETT
