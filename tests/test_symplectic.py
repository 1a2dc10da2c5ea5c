"""Energy behaviour over 10^4 steps: bounded, drift-free error for the symplectic solvers;
explicit Euler's growth at its closed-form rate."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from problems import energy_chain


def _energies(system, p, traj):
    return np.asarray(jax.vmap(lambda x, v: system.energy(jp.Particles(x, v, p.m)))(traj.x, traj.v))


@pytest.mark.parametrize("solver, order", [(jp.SymplecticEuler(), 1), (jp.VelocityVerlet(), 2)],
                         ids=["symplectic_euler", "velocity_verlet"])
def test_symplectic_energy_is_bounded_without_drift(x64, solver, order):
    p, system = energy_chain()  # the chain of experiments/energy_behaviour.py
    n, dt = 10_000, 2e-3
    ts = jnp.arange(n + 1) * dt
    traj = jp.simulate(system, p, t1=n * dt, dt=dt, solver=solver, saveat=ts)
    e = _energies(system, p, traj)
    err = e - e[0]
    scale = np.max(np.abs(err))
    ke_max = float(np.max(jax.vmap(lambda v: jp.kinetic_energy(jp.Particles(p.x, v, p.m)))(traj.v)))
    # Bounded: the error stays at the size of the method's error, (w dt)^order of the energy
    # exchanged (w dt ~ 0.04 here): nowhere near the growth of a non-symplectic method.
    assert scale < {1: 0.05, 2: 1e-3}[order] * ke_max
    # ...and does not drift: the mean error over the last tenth equals that over the first tenth
    # to within a fraction of its oscillation.
    tenth = n // 10
    assert abs(err[-tenth:].mean() - err[:tenth].mean()) < 0.25 * scale


def test_explicit_euler_energy_grows_at_closed_form_rate(x64):
    # Harmonic oscillator (a zero-length spring to a pin): explicit Euler multiplies the energy
    # by exactly (1 + w^2 h^2) every step.
    k, m, h, n = 4.0, 1.0, 1e-3, 10_000
    p = jp.Particles(jnp.array([[0.0, 0.0], [1.0, 0.0]]), jnp.array([[0.0, 0.0], [0.0, 0.5]]),
                     jnp.array([1.0, m]), pinned=[0])
    system = jp.System([jp.Springs(jnp.array([[0, 1]]), k, 0.0, 0.0)])
    ts = jnp.arange(n + 1) * h
    traj = jp.simulate(system, p, t1=n * h, dt=h, solver=diffrax.Euler(), saveat=ts)
    e = _energies(system, p, traj)
    growth = (1 + k / m * h**2) ** np.arange(n + 1)
    np.testing.assert_allclose(e, e[0] * growth, rtol=1e-8)
    assert e[-1] > 1.04 * e[0]  # 4% gained over 10^4 steps, for nothing
    # On the same oscillator, symplectic Euler conserves the modified energy
    # E~ = E - h k/2 x.v exactly (for this method: v' = v - h w^2 x, x' = x + h v').
    traj = jp.simulate(system, p, t1=n * h, dt=h, solver=jp.SymplecticEuler(), saveat=ts)
    e = _energies(system, p, traj)
    rel = traj.x[:, 1] - traj.x[:, 0]
    shadow = e - 0.5 * h * k * np.sum(np.asarray(rel) * np.asarray(traj.v[:, 1]), axis=-1)
    np.testing.assert_allclose(shadow, shadow[0], rtol=1e-10)
