"""A random spring network with gravity, drag and a pinned particle against scipy's solve_ivp."""

import diffrax
import numpy as np
from scipy.integrate import solve_ivp

import jaxparticles as jp
from helpers import lecture_spring_forces


def test_random_spring_network_matches_scipy(x64):
    rng = np.random.default_rng(42)
    n, d = 9, 3
    x0 = rng.normal(size=(n, d))
    v0 = rng.normal(size=(n, d)) * 0.3
    m = rng.uniform(0.5, 2.0, n)
    pairs = np.array(sorted({tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(20)}))
    s = len(pairs)
    ks, kd = rng.uniform(5.0, 30.0, s), rng.uniform(0.05, 0.5, s)
    r = np.linalg.norm(x0[pairs[:, 0]] - x0[pairs[:, 1]], axis=1) * rng.uniform(0.8, 1.2, s)
    g, k_drag = np.array([0.0, -9.81, 0.0]), 0.15
    free = np.ones(n)
    free[0] = 0.0
    v0[0] = 0.0

    def rhs(t, y):  # Witkin's derivative loop, written independently in numpy
        x, v = y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
        f = m[:, None] * g - k_drag * v + lecture_spring_forces(x, v, pairs, ks, kd, r)
        return np.concatenate([v.ravel(), (free[:, None] * f / m[:, None]).ravel()])

    ts = np.linspace(0.0, 2.0, 21)
    ref = solve_ivp(rhs, (0.0, 2.0), np.concatenate([x0.ravel(), v0.ravel()]), method="DOP853",
                    t_eval=ts, rtol=1e-12, atol=1e-12)
    assert ref.success
    x_ref = ref.y[: n * d].T.reshape(-1, n, d)
    v_ref = ref.y[n * d :].T.reshape(-1, n, d)

    p = jp.Particles(x0, v0, m, pinned=[0])
    system = jp.System([jp.Gravity(g), jp.Drag(k_drag), jp.Springs(pairs, ks, kd, r)])
    traj = jp.simulate(system, p, t1=2.0, dt=1e-3, saveat=ts, solver=diffrax.Dopri8(),
                       stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12))
    np.testing.assert_allclose(traj.x, x_ref, atol=1e-8)
    np.testing.assert_allclose(traj.v, v_ref, atol=1e-8)
    np.testing.assert_array_equal(traj.x[:, 0], np.broadcast_to(x0[0], (len(ts), d)))
