"""Measured convergence order of each fixed-step solver (float64), within 0.2 of theory.

The problem has every kind of force: nonlinear damped springs, gravity, drag and a pinned
particle, so a solver that mishandled velocity-dependent forces would show a lower order.
"""

import functools

import diffrax
import numpy as np
import optimistix as optx
import pytest

import jaxparticles as jp

ROOT = dict(root_finder=optx.Newton(rtol=1e-13, atol=1e-13))

# (solver, theoretical order, coarsest dt): dt halves three times from there.
SOLVERS = [
    (diffrax.Euler(), 1, 1 / 200),
    (jp.SymplecticEuler(), 1, 1 / 200),
    (diffrax.ImplicitEuler(**ROOT), 1, 1 / 200),
    (diffrax.Heun(), 2, 1 / 100),
    (diffrax.Midpoint(), 2, 1 / 100),
    (diffrax.Ralston(), 2, 1 / 100),
    (jp.VelocityVerlet(), 2, 1 / 100),
    (diffrax.Bosh3(), 3, 1 / 50),
    (diffrax.Kvaerno3(**ROOT), 3, 1 / 50),
    (diffrax.Tsit5(), 5, 1 / 20),
    (diffrax.Dopri5(), 5, 1 / 20),
]


def _problem():
    return jp.scenes.rope(n=4, length=0.6, mass=4.0, stiffness=40.0, damping=0.5, drag=0.5)


@functools.cache
def _reference(t1):
    p, system = _problem()
    return jp.simulate(system, p, t1=t1, dt=1e-3, solver=diffrax.Dopri8(),
                       stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13))


def measured_order(solver, dt0, t1=1.0, levels=4):
    p, system = _problem()
    ref = _reference(t1)
    dts = dt0 / 2.0 ** np.arange(levels)
    errs = []
    for dt in dts:
        traj = jp.simulate(system, p, t1=t1, dt=float(dt), solver=solver)
        errs.append(float(np.max(np.abs(np.concatenate([traj.x[-1] - ref.x[-1], traj.v[-1] - ref.v[-1]])))))
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    return slope, dts, np.asarray(errs)


@pytest.mark.parametrize("solver, order, dt0", SOLVERS, ids=[type(s).__name__ for s, _, _ in SOLVERS])
def test_convergence_order(x64, solver, order, dt0):
    slope, _, errs = measured_order(solver, dt0)
    assert errs[-1] > 1e-12, "errors reached round-off: the measurement is meaningless"
    assert abs(slope - order) < 0.2, f"measured order {slope:.3f}, theoretical {order}"
