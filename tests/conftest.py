import pathlib
import sys

import jax
import pytest

# The experiments' problem definitions (`experiments/problems.py`), shared with the tests.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))


@pytest.fixture
def x64():
    """Run a test in float64 (for tests that measure precision: orders, references, gradients)."""
    with jax.enable_x64(True):
        yield
