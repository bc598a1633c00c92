"""Strict numerics for the whole suite: float64 available, rank promotion raises.

float32 paths are still tested: arrays created as float32 stay float32 under x64.
"""

from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the checkout (read-only real data with known answers)."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA}; put ../shared beside the clone")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _strict_numerics():
    """The CLI sets JAX's precision for its command (float32 for tracking); tests that run it
    in-process must not change it for the tests after them."""
    yield
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")
