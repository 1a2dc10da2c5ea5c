import os
import pathlib
import sys

import jax
import pytest

# Most of the suite's time is XLA compiling many small programs once each. The tests compile at
# XLA's default optimisation level, as users' programs do: with `jax_disable_most_optimizations`
# (backend optimisation level 0) XLA:CPU computed wrong motion for two programs the suite checks
# against runs that must agree, `tests/test_solver_matrix.py`'s chunked solve with projected hard
# constraints (0.4 m off after two chunks; with the elemental emitters below) and its hard-contact
# lattice (particles 1 m off, lost pairs reported; with the fusion emitters), where the default
# level and eager evaluation agree to 1e-7.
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
