import os
import pathlib
import sys

import jax
import pytest

# Most of the suite's time is XLA compiling many small programs once each. The tests check
# physics (values, derivatives, errors), not generated code, so they compile with XLA's cheap
# backend settings (backend optimisation level 0, LLVM without its expensive passes; the HLO
# passes still run, so the programs compute the same operations): about a
# sixth less time. The benchmarks in benchmarks/ time the default settings users get.
jax.config.update("jax_disable_most_optimizations", True)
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
