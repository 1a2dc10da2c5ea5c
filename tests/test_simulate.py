"""simulate and the solvers: exact cases, pins, dimensions, dtypes, batching, diffrax interop."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("solver", [jp.VelocityVerlet(), diffrax.Heun()], ids=["verlet", "heun"])
def test_free_fall_is_exact_for_second_order_solvers(x64, d, solver):
    # Constant acceleration: x(t) = x0 + v0 t + g t^2 / 2 is reproduced to round-off by any
    # second-order method, in every dimension.
    g = -np.arange(1.0, d + 1.0)
    x0, v0 = np.linspace(0, 1, 3 * d).reshape(3, d), np.ones((3, d))
    p = jp.Particles(x0, v0, jnp.array([1.0, 2.0, 3.0]))
    traj = jp.simulate(jp.System([jp.Gravity(g)]), p, t1=1.5, dt=0.01, t0=0.5, solver=solver,
                       saveat=jnp.array([0.5, 1.0, 1.5]))
    t = np.array([0.0, 0.5, 1.0])[:, None, None]
    np.testing.assert_allclose(traj.x, x0 + v0 * t + 0.5 * g * t**2, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(traj.ts, [0.5, 1.0, 1.5])


@pytest.mark.parametrize("solver", [jp.SymplecticEuler(), jp.VelocityVerlet()], ids=["symplectic_euler", "verlet"])
def test_solvers_work_in_plain_diffeqsolve(x64, solver):
    # The solvers are diffrax solvers: here on a user's own (q, p) harmonic oscillator of mass
    # mu, whose rate dq/dt = p/mu is not p (the solvers take it from the vector field, which
    # only a jaxparticles field may skip): q = cos(w t), p = -mu w sin(w t).
    w, mu = 3.0, 2.0
    term = diffrax.ODETerm(lambda t, y, args: (y[1] / mu, -mu * w**2 * y[0]))
    sol = diffrax.diffeqsolve(term, solver, 0.0, 2.0, 1e-4, (jnp.array(1.0), jnp.array(0.0)), max_steps=30_000)
    tol = 1e-3 if isinstance(solver, jp.SymplecticEuler) else 1e-7
    np.testing.assert_allclose(sol.ys[0][-1], np.cos(w * 2.0), atol=tol)
    np.testing.assert_allclose(sol.ys[1][-1], -mu * w * np.sin(w * 2.0), atol=3 * mu * tol)


def test_pinned_corners_of_hanging_cloth_stay_put():
    p, system = jp.scenes.cloth(nx=6, ny=6, damping=2.0)
    ts = jnp.linspace(0.0, 1.0, 11)
    traj = jp.simulate(system, p, t1=1.0, dt=1e-3, saveat=ts)
    corners = np.asarray(p.pinned).nonzero()[0]
    np.testing.assert_array_equal(corners, [0, 5])
    np.testing.assert_array_equal(traj.x[:, corners], np.broadcast_to(p.x[corners], (11, 2, 3)))
    # the rest of the cloth, hung vertically at rest length, stretches under its weight
    assert float(traj.x[-1, -1, 2]) < float(p.x[-1, 2]) - 1e-3
    # and the pins carry the cloth's weight once it has settled: sum of forces on free particles ~ 0
    settled = jp.simulate(system, p, t1=8.0, dt=1e-3)
    f = system.force(jp.Particles(settled.x[-1], settled.v[-1], p.m, p.pinned))
    free = ~np.asarray(p.pinned)
    assert float(jnp.max(jnp.abs(f[free]))) < 0.02 * 9.81 * float(p.m[0])
    # the pins' own weight plus the pull of the cloth they hold: the weight of the whole cloth
    np.testing.assert_allclose(jnp.sum(f[~free], axis=0), [0.0, 0.0, -9.81 * float(jnp.sum(p.m))], rtol=2e-3, atol=1e-3)


def test_pinned_particle_with_velocity_is_driven_kinematically(x64):
    p = jp.Particles(jnp.array([[0.0, 0.0], [0.0, -1.0]]), jnp.array([[0.5, 0.0], [0.0, 0.0]]), pinned=[0])
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81])), jp.Springs(jnp.array([[0, 1]]), 100.0, 1.0, 1.0)])
    traj = jp.simulate(system, p, t1=2.0, dt=1e-3, saveat=jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(traj.x[:, 0], [[0.5, 0.0], [1.0, 0.0]], atol=1e-12)


def test_float32_default_matches_float64_reference():
    p, system = jp.scenes.rope(n=6, stiffness=300.0, damping=0.8, drag=0.1)
    traj = jp.simulate(system, p, t1=1.0, dt=1e-3, solver=jp.VelocityVerlet())
    assert traj.x.dtype == jnp.float32 and traj.v.dtype == jnp.float32
    with jax.enable_x64(True):
        p64, system64 = jp.scenes.rope(n=6, stiffness=300.0, damping=0.8, drag=0.1)
        ref = jp.simulate(system64, p64, t1=1.0, dt=1e-3, solver=jp.VelocityVerlet())
        assert ref.x.dtype == jnp.float64
        ref_x = np.asarray(ref.x)
    np.testing.assert_allclose(traj.x, ref_x, atol=2e-4)


def test_vmap_over_initial_states_equals_loop():
    p, system = jp.scenes.rope(n=4)
    v0s = jnp.stack([p.v.at[-1, 1].set(s) for s in (-1.0, 0.0, 2.0)])
    run = lambda v0: jp.simulate(system, jp.Particles(p.x, v0, p.m, p.pinned), t1=0.5, dt=1e-3).x[-1]
    batched = jax.vmap(run)(v0s)
    for i in range(3):
        np.testing.assert_allclose(batched[i], run(v0s[i]), rtol=1e-5, atol=1e-6)


def test_saveat_forms():
    p, system = jp.scenes.rope(n=3)
    final = jp.simulate(system, p, t1=0.5, dt=1e-2)
    assert final.x.shape == (1, 3, 2) and final.ts.shape == (1,)
    traj = jp.simulate(system, p, t1=0.5, dt=1e-2, saveat=diffrax.SaveAt(t0=True, ts=jnp.array([0.25]), t1=True))
    assert traj.x.shape == (3, 3, 2)
    np.testing.assert_allclose(traj.x[0], p.x)
    np.testing.assert_allclose(traj.x[-1], final.x[-1], rtol=1e-6)


def test_fixed_step_solvers_refuse_adaptive_controllers():
    p, system = jp.scenes.rope(n=3)
    with pytest.raises(ValueError, match="fixed steps"):
        jp.simulate(system, p, t1=0.5, dt=1e-2, solver=jp.VelocityVerlet(),
                    stepsize_controller=diffrax.PIDController(rtol=1e-5, atol=1e-5))
