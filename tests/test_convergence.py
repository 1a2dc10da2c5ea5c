"""Measured convergence order of each fixed-step solver (float64), within 0.2 of theory.

The problem has every kind of force: nonlinear damped springs, gravity, drag and a pinned
particle, so a solver that mishandled velocity-dependent forces would show a lower order.
"""

import pytest

from problems import CONVERGENCE_SOLVERS, measured_order

# Kvaerno4 and the Newton-iterated implicit midpoint rule are left to the experiment (their
# Newton solves make them the slowest to compile).
_EXPERIMENT_ONLY = ("diffrax.Kvaerno4", "jp.ImplicitMidpoint(newton=True)")
SOLVERS = [(name, solver, order, dt0) for name, solver, order, dt0 in CONVERGENCE_SOLVERS if name not in _EXPERIMENT_ONLY]


@pytest.mark.parametrize("name, solver, order, dt0", SOLVERS, ids=[name for name, *_ in SOLVERS])
def test_convergence_order(x64, name, solver, order, dt0):
    slope, _, errs = measured_order(solver, dt0)
    assert errs[-1] > 1e-12, "errors reached round-off: the measurement is meaningless"
    assert abs(slope - order) < 0.2, f"{name}: measured order {slope:.3f}, theoretical {order}"
