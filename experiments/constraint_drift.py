"""How far hard constraints drift with each solver, projected (the default) and not.

A double pendulum of two rigid 1 m rods (`jp.HardConstraint(jp.Distance(1.0), ...)`, bobs of
1 kg, the pivot pinned), released from the horizontal, the lower rod hanging straight down from
the upper one's end. For every fixed-step solver, the largest rod-length error max |c| (m) over
the run, saved at every step, with `simulate(..., project=False)` (the multipliers' feedback
alone holds the rods, to the solver's truncation error) and with the default (each step
projected back onto the rods, `jp.ProjectedSolver`); and for an adaptive `diffrax.Tsit5` (never
projected: its error control bounds the drift). In float32 (the default) and float64.

    python experiments/constraint_drift.py
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp

PAIRS = np.array([[0, 1], [1, 2]])


def double_pendulum(dtype):
    x = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0]], dtype)
    p = jp.Particles(x, m=jnp.asarray([1.0, 1.0, 1.0], dtype), pinned=[0])
    rods = jp.HardConstraint(jp.Distance(jnp.asarray(1.0, dtype)), PAIRS)
    return p, jp.System([jp.Gravity(jnp.asarray([0.0, -9.81], dtype))], constraints=[rods])


# (label, simulate's keywords, dt, t1)
ROWS = [
    ("jp.SymplecticEuler()", dict(solver=jp.SymplecticEuler()), 1e-3, 5.0),
    ("jp.VelocityVerlet()", dict(solver=jp.VelocityVerlet()), 1e-3, 5.0),
    ("contact=jp.HardContact()", dict(contact=jp.HardContact()), 1e-3, 5.0),
    ("jp.ImplicitEuler()", dict(solver=jp.ImplicitEuler()), 1e-2, 2.0),
    ("jp.ImplicitMidpoint()", dict(solver=jp.ImplicitMidpoint()), 1e-2, 2.0),
    ("diffrax.Tsit5(), fixed", dict(solver=diffrax.Tsit5()), 1e-3, 5.0),
]


def drift(kwargs, dt, t1, dtype, project=None):
    p, system = double_pendulum(dtype)
    n = int(round(t1 / dt))
    traj = jp.simulate(system, p, t1=t1, dt=dt, saveat=jnp.linspace(0.0, t1, n + 1), throw=False, project=project,
                       **kwargs)
    if not bool(traj.succeeded):
        return "failed"
    x = np.asarray(traj.x, np.float64)
    c = np.linalg.norm(x[:, PAIRS[:, 0]] - x[:, PAIRS[:, 1]], axis=-1) - 1.0
    return f"{np.max(np.abs(c)):.1e}"


def adaptive(dtype):
    p, system = double_pendulum(dtype)
    traj = jp.simulate(system, p, t1=5.0, dt=1e-3, solver=diffrax.Tsit5(), saveat=jnp.linspace(0.0, 5.0, 5001),
                       stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6), max_steps=100_000)
    x = np.asarray(traj.x, np.float64)
    return f"{np.max(np.abs(np.linalg.norm(x[:, PAIRS[:, 0]] - x[:, PAIRS[:, 1]], axis=-1) - 1.0)):.1e}"


def main():
    print("double pendulum, two 1 m rods released from the horizontal: max |c| (m) over the run")
    print(f"{'solver':<28}{'dt (s)':>8}{'t1 (s)':>8}{'float32 plain':>15}{'projected':>11}"
          f"{'float64 plain':>15}{'projected':>11}")
    for label, kwargs, dt, t1 in ROWS:
        cells = []
        for dtype in (jnp.float32, jnp.float64):
            with jax.enable_x64(dtype == jnp.float64):
                cells += [drift(kwargs, dt, t1, dtype, project=False), drift(kwargs, dt, t1, dtype)]
        print(f"{label:<28}{dt:>8g}{t1:>8g}{cells[0]:>15}{cells[1]:>11}{cells[2]:>15}{cells[3]:>11}", flush=True)
    cells = []
    for dtype in (jnp.float32, jnp.float64):
        with jax.enable_x64(dtype == jnp.float64):
            cells.append(adaptive(dtype))
    print(f"{'diffrax.Tsit5(), rtol 1e-6':<28}{'adapt.':>8}{5:>8g}{cells[0]:>15}{'-':>11}{cells[1]:>15}{'-':>11}")


if __name__ == "__main__":
    main()
