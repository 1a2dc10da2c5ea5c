"""Simulations against closed-form solutions."""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

TIGHT = dict(solver=diffrax.Tsit5(), stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-12))


def test_projectile_with_linear_drag(x64):
    # m v' = m g - k v:  v(t) = v_inf + (v0 - v_inf) e^{-kt/m},  v_inf = m g / k.
    m, k = 2.0, 0.8
    g = np.array([0.0, 0.0, -9.81])
    x0, v0 = np.array([0.0, 1.0, 2.0]), np.array([3.0, -1.0, 8.0])
    ts = np.linspace(0.0, 3.0, 31)
    p = jp.Particles(x0[None], v0[None], jnp.array([m]))
    traj = jp.simulate(jp.System([jp.Gravity(g), jp.Drag(k)]), p, t1=3.0, dt=1e-3, saveat=ts, **TIGHT)
    tau, v_inf = m / k, m * g / k
    decay = np.exp(-ts / tau)[:, None]
    x_exact = x0 + v_inf * ts[:, None] + (v0 - v_inf) * tau * (1 - decay)
    v_exact = v_inf + (v0 - v_inf) * decay
    np.testing.assert_allclose(traj.x[:, 0], x_exact, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(traj.v[:, 0], v_exact, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("solver", [jp.VelocityVerlet(), jp.SymplecticEuler()], ids=["verlet", "symplectic_euler"])
def test_projectile_with_drag_fixed_step(x64, solver):
    # The same closed form with the fixed-step symplectic solvers (they see the drag).
    m, k, g = 1.0, 1.5, np.array([0.0, -9.81])
    x0, v0 = np.zeros(2), np.array([4.0, 6.0])
    p = jp.Particles(x0[None], v0[None], m)
    traj = jp.simulate(jp.System([jp.Gravity(g), jp.Drag(k)]), p, t1=2.0, dt=1e-4, solver=solver)
    tau, v_inf = m / k, m * g / k
    x_exact = x0 + v_inf * 2.0 + (v0 - v_inf) * tau * (1 - np.exp(-2.0 / tau))
    # Global error: O(h^2) for Verlet; h t |a| / 2 ~ 1e-3 for first-order symplectic Euler.
    tol = 1e-6 if isinstance(solver, jp.VelocityVerlet) else 2e-3
    np.testing.assert_allclose(traj.x[-1, 0], x_exact, atol=tol)


def _two_body_exact(ts, m1, m2, k, c, r, s0, sdot0):
    # Relative coordinate u = |x1 - x2| - r: mu u'' = -k u - c u', underdamped.
    mu = m1 * m2 / (m1 + m2)
    gamma, w0 = c / (2 * mu), np.sqrt(k / mu)
    wd = np.sqrt(w0**2 - gamma**2)
    u0 = s0 - r
    u = np.exp(-gamma * ts) * (u0 * np.cos(wd * ts) + (sdot0 + gamma * u0) / wd * np.sin(wd * ts))
    return u + r


def test_damped_two_body_oscillator(x64):
    m1, m2, k, c, r = 1.0, 3.0, 50.0, 1.2, 1.0
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    com_v = np.array([0.5, -0.2, 0.1])  # uniform motion of the centre of mass
    s0, sdot0 = 1.3, 0.4                 # separation and its rate, along `axis`
    x0 = np.stack([m2 / (m1 + m2) * s0 * axis, -m1 / (m1 + m2) * s0 * axis])
    v0 = np.stack([com_v + m2 / (m1 + m2) * sdot0 * axis, com_v - m1 / (m1 + m2) * sdot0 * axis])
    p = jp.Particles(x0, v0, jnp.array([m1, m2]))
    ts = np.linspace(0.0, 4.0, 41)
    traj = jp.simulate(jp.System([jp.Springs(jnp.array([[0, 1]]), k, c, r)]), p, t1=4.0, dt=1e-3, saveat=ts, **TIGHT)
    sep = traj.x[:, 0] - traj.x[:, 1]
    np.testing.assert_allclose(sep, _two_body_exact(ts, m1, m2, k, c, r, s0, sdot0)[:, None] * axis, atol=1e-9)
    com = (m1 * traj.x[:, 0] + m2 * traj.x[:, 1]) / (m1 + m2)
    np.testing.assert_allclose(com, ts[:, None] * com_v, atol=1e-9)
    # The spring loses energy to its damping only: dE/dt = -c sdot^2 < 0, so E falls monotonically.
    system = jp.System([jp.Springs(jnp.array([[0, 1]]), k, c, r)])
    e = [float(system.energy(jp.Particles(traj.x[i], traj.v[i], p.m))) for i in range(len(ts))]
    assert np.all(np.diff(e) < 0)


def test_stiff_spring_with_implicit_solver(x64):
    # A stiff, heavily damped spring (overdamped, stiffness ratio ~1e4) with Kvaerno5:
    # u(t) = A e^{l1 t} + B e^{l2 t}.
    m, k, c = 1.0, 1e4, 2.02e3  # one particle on a zero-length spring to a pinned anchor
    p = jp.Particles(jnp.array([[0.0], [1.0]]), m=jnp.array([1.0, m]), pinned=[0])
    system = jp.System([jp.Springs(jnp.array([[0, 1]]), k, c, 0.0)])
    ts = np.linspace(0.0, 1.0, 11)
    traj = jp.simulate(system, p, t1=1.0, dt=1e-4, saveat=ts, solver=diffrax.Kvaerno5(),
                       stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-11))
    l1, l2 = np.roots([m, c, k])
    a = np.linalg.solve([[1, 1], [l1, l2]], [1.0, 0.0])
    exact = a[0] * np.exp(l1 * ts) + a[1] * np.exp(l2 * ts)
    np.testing.assert_allclose(traj.x[:, 1, 0], exact, atol=1e-8)
    assert int(traj.num_steps) < 2000  # an explicit solver would need > 1e4 steps for stability
