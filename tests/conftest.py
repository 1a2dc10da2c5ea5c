import os
import pathlib
import sys

import jax
import pytest

# Most of the suite's time is XLA compiling many small programs once each. The tests compile
# with XLA's default optimisation level: with `jax_disable_most_optimizations` together with the
# elemental emitters below, XLA:CPU computed a wrong result for a chunked solve with projected
# hard constraints (`tests/test_solver_matrix.py`'s rebuild rows, 0.4 m off after two chunks),
# where the default settings, and eager evaluation, agree with the unchunked solve.
# XLA:CPU's elemental emitters compile these many small programs faster than its fusion emitters
# (the same operations, differently generated loops; the suite takes about a third less time).
# XLA reads the flag when the backend starts, which is after this file is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

# The experiments' problem definitions (`experiments/problems.py`), shared with the tests.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))


@pytest.fixture
def x64():
    """Run a test in float64 (for tests that measure precision: orders, references, gradients)."""
    with jax.enable_x64(True):
        yield
