import jax
import pytest


@pytest.fixture
def x64():
    """Run a test in float64 (for tests that measure precision: orders, references, gradients)."""
    with jax.enable_x64(True):
        yield
