"""Problem definitions shared by the experiments and the tests, so a table an experiment prints
and the assertion a test makes are about the same system."""

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import jaxparticles as jp
from jaxparticles._forces.self_collision import point_triangle_distance

_NEWTON = dict(root_finder=optx.Newton(rtol=1e-13, atol=1e-13))
# jaxparticles' implicit steps with their linear (and Newton) solves far below the errors measured.
_TIGHT = dict(rtol=1e-13, atol=1e-13, max_cg_steps=2000)
_NEWTON_TIGHT = dict(newton=True, newton_rtol=1e-11, newton_atol=1e-12, **_TIGHT)

# name, solver, theoretical order, coarsest dt: the convergence problem's fixed-step solvers.
CONVERGENCE_SOLVERS = [
    ("diffrax.Euler", diffrax.Euler(), 1, 1 / 200),
    ("jp.SymplecticEuler", jp.SymplecticEuler(), 1, 1 / 200),
    ("diffrax.ImplicitEuler", diffrax.ImplicitEuler(**_NEWTON), 1, 1 / 200),
    ("jp.ImplicitEuler", jp.ImplicitEuler(**_TIGHT), 1, 1 / 200),
    ("diffrax.Heun", diffrax.Heun(), 2, 1 / 100),
    ("diffrax.Midpoint", diffrax.Midpoint(), 2, 1 / 100),
    ("diffrax.Ralston", diffrax.Ralston(), 2, 1 / 100),
    ("jp.VelocityVerlet", jp.VelocityVerlet(), 2, 1 / 100),
    ("jp.ImplicitMidpoint", jp.ImplicitMidpoint(**_TIGHT), 2, 1 / 100),
    ("jp.ImplicitMidpoint(newton=True)", jp.ImplicitMidpoint(**_NEWTON_TIGHT), 2, 1 / 100),
    ("diffrax.Bosh3", diffrax.Bosh3(), 3, 1 / 50),
    ("diffrax.Kvaerno3", diffrax.Kvaerno3(**_NEWTON), 3, 1 / 50),
    ("diffrax.Kvaerno4", diffrax.Kvaerno4(**_NEWTON), 4, 1 / 25),
    ("diffrax.Tsit5", diffrax.Tsit5(), 5, 1 / 20),
    ("diffrax.Dopri5", diffrax.Dopri5(), 5, 1 / 20),
]


def convergence_problem():
    """A pinned rope with every kind of force (nonlinear damped springs, gravity, drag), so a
    solver that mishandled velocity-dependent forces would show a lower order."""
    return jp.scenes.rope(n=4, length=0.6, mass=4.0, stiffness=40.0, damping=0.5, drag=0.5)


@functools.cache
def convergence_reference(t1=1.0):
    """The convergence problem at `t1` by Dopri8 at rtol = atol = 1e-13 (run in float64)."""
    p, system = convergence_problem()
    return jp.simulate(system, p, t1=t1, dt=1e-3, solver=diffrax.Dopri8(),
                       stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13))


def measured_order(solver, dt0, t1=1.0, levels=4):
    """The least-squares slope of log error against log dt for `dt = dt0 / 2^k`, `k < levels`,
    errors (max over |x|, |v| at `t1`) below 1e-12 left out (round-off carries no order).
    Returns `(slope, dts, errors)`."""
    p, system = convergence_problem()
    ref = convergence_reference(t1)
    dts = dt0 / 2.0 ** np.arange(levels)
    # dt as an array and one step budget for every level: one compiled program for all of them.
    max_steps = int(np.ceil(t1 / dts[-1] * (1 + 1e-6))) + 1
    errs = []
    for dt in dts:
        traj = jp.simulate(system, p, t1=t1, dt=jnp.asarray(dt), solver=solver, max_steps=max_steps)
        errs.append(float(np.max(np.abs(np.concatenate([traj.x[-1] - ref.x[-1], traj.v[-1] - ref.v[-1]])))))
    errs = np.asarray(errs)
    keep = errs > 1e-12
    slope = np.polyfit(np.log(dts[keep]), np.log(errs[keep]), 1)[0]
    return slope, dts, errs


# name, solver, kind: the energy problem's solvers.
ENERGY_SOLVERS = [
    ("diffrax.Euler", diffrax.Euler(), "explicit, order 1"),
    ("diffrax.Heun", diffrax.Heun(), "explicit, order 2"),
    ("diffrax.Tsit5", diffrax.Tsit5(), "explicit, order 5"),
    ("jp.SymplecticEuler", jp.SymplecticEuler(), "symplectic, order 1"),
    ("jp.VelocityVerlet", jp.VelocityVerlet(), "symplectic, order 2"),
]


def energy_chain():
    """An undamped nonlinear chain: 4 particles, rest-length springs, gravity, one pin, the third
    particle kicked upwards. Returns `(particles, system)`."""
    p, system = jp.scenes.rope(n=4, length=0.9, mass=2.0, stiffness=60.0, damping=0.0)
    return jp.Particles(p.x, p.v.at[2].set(jnp.array([0.0, 1.5])), p.m, p.pinned), system


def nearest_non_adjacent(x, triangles) -> float:
    """The smallest distance (m) from any vertex of positions `x` `(N, 3)` to a triangle of
    `triangles` `(T, 3)` it is not part of, by brute force over every such pair: how close a
    mesh came to passing through itself."""
    tri = np.asarray(triangles)
    P = np.repeat(np.arange(len(x)), len(tri))
    T = np.tile(np.arange(len(tri)), len(x))
    keep = ~np.any(tri[T] == P[:, None], axis=1)
    P, T = P[keep], T[keep]
    return float(_nearest(jnp.asarray(x), P, tri[T]))


@jax.jit
def _nearest(x, points, triangles):
    # (One program per mesh, whatever the positions: the frames of a run share it.)
    d = jax.vmap(point_triangle_distance)(x[points], x[triangles[:, 0]], x[triangles[:, 1]], x[triangles[:, 2]])
    return jnp.min(d)
