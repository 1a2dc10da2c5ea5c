"""Witkin's hard contact model: restitution per bounce, resting contact, linear friction."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

G = 9.81
DOWN = jnp.array([0.0, -G])
UP = jnp.array([0.0, 1.0])


def _drop(kr, h=1.0, t1=3.0, dt=1e-4, **plane):
    system = jp.System([jp.Gravity(DOWN)], colliders=[jp.Plane(jnp.zeros(2), UP, restitution=kr, **plane)])
    p = jp.Particles(jnp.array([[0.0, h]]))
    return jp.simulate(system, p, t1=t1, dt=dt, solver=jp.HardContactEuler(), saveat=diffrax.SaveAt(steps=True))


@pytest.mark.parametrize("kr", [0.9, 0.7, 0.4])
def test_restitution_per_bounce(x64, kr):
    traj = _drop(kr)
    n = int(np.sum(np.isfinite(np.asarray(traj.ts))))
    y, vy = np.asarray(traj.x[:n, 0, 1]), np.asarray(traj.v[:n, 0, 1])
    # At every bounce the step's velocity reset is exactly v' = -k_r v_N ...
    bounce = np.nonzero((vy[1:] > 0) & (vy[:-1] < 0))[0]
    assert len(bounce) >= 3
    for i in bounce[:3]:
        v_before = vy[i] - 1e-4 * G  # the velocity the reset acted on (after that step's kick)
        np.testing.assert_allclose(vy[i + 1], -kr * v_before, rtol=1e-9)
    # ... so the apex heights fall as h k_r^(2n), up to one step's travel at impact speed per
    # bounce (the reset happens up to one step late).
    apex = np.array([y[a:b].max() for a, b in zip(bounce[:3], bounce[1:4])])
    k = np.arange(1, 4)
    assert np.all(np.abs(apex - kr ** (2 * k)) <= k * np.sqrt(2 * G) * 1e-4), apex


def test_resting_particle_stays_put_for_ten_seconds(x64):
    system = jp.System([jp.Gravity(DOWN)], colliders=[jp.Plane(jnp.zeros(2), UP, restitution=0.5)])
    ts = jnp.linspace(0.0, 10.0, 1001)
    traj = jp.simulate(system, jp.Particles(jnp.array([[0.3, 0.0]])), t1=10.0, dt=1e-3,
                       solver=jp.HardContactEuler(), saveat=ts)
    # exactly at rest: the wall cancels gravity every step, no sinking and no jitter at all
    np.testing.assert_array_equal(traj.x[:, 0], np.broadcast_to([0.3, 0.0], (1001, 2)))
    # Dropped from 5 mm it bounces down to rest: it never sinks below the surface by more than
    # one step's fall (g dt^2), and once settled it stays within the distance tolerance (1e-4 m)
    # of the surface, without any jitter.
    p = jp.Particles(jnp.array([[0.3, 0.005]]))
    traj = jp.simulate(system, p, t1=10.0, dt=1e-3, solver=jp.HardContactEuler(), saveat=ts)
    y = np.asarray(traj.x[:, 0, 1])
    assert y.min() >= -G * 1e-3**2
    settled = y[np.asarray(ts) > 1.0]
    assert np.all((settled >= -G * 1e-3**2) & (settled < 1e-4))
    np.testing.assert_array_equal(settled, settled[0])


def test_linear_friction_closed_form(x64):
    # Resting on a level plane, Witkin's f_f = -k_f (-n.f) v_T = -k_f m g v_T gives
    # v_T(t) = v_T(0) exp(-k_f g t) (to the O(dt) of the step).
    kf = 0.3
    system = jp.System([jp.Gravity(DOWN)], colliders=[jp.Plane(jnp.zeros(2), UP, friction=kf)])
    ts = jnp.linspace(0.0, 1.0, 11)
    traj = jp.simulate(system, jp.Particles(jnp.array([[0.0, 0.0]]), jnp.array([[2.0, 0.0]])), t1=1.0,
                       dt=1e-4, solver=jp.HardContactEuler(), saveat=ts)
    np.testing.assert_allclose(traj.v[:, 0, 0], 2.0 * np.exp(-kf * G * np.asarray(ts)), rtol=1e-3)
    np.testing.assert_allclose(traj.x[:, 0, 1], 0.0, atol=1e-15)


def test_hard_contact_on_a_sphere_reflects_along_the_normal(x64):
    # A particle falling onto a ball off its axis leaves along the mirrored direction.
    system = jp.System([], colliders=[jp.Sphere(jnp.zeros(2), 1.0, restitution=1.0)])
    n = jnp.array([np.sin(0.3), np.cos(0.3)])
    p = jp.Particles((n + jnp.array([0.0, 0.05]))[None], jnp.array([[0.0, -1.0]]))
    traj = jp.simulate(system, p, t1=0.1, dt=1e-5, solver=jp.HardContactEuler())
    v_expected = jnp.array([0.0, -1.0]) - 2 * jnp.dot(jnp.array([0.0, -1.0]), n) * n
    np.testing.assert_allclose(traj.v[-1, 0], v_expected, atol=2e-4)


def test_hard_model_is_jit_vmap_grad_compatible(x64):
    def height(kr):
        system = jp.System([jp.Gravity(DOWN)], colliders=[jp.Plane(jnp.zeros(2), UP, restitution=kr)])
        return jp.simulate(system, jp.Particles(jnp.array([[0.0, 1.0]])), t1=0.7, dt=1e-4,
                           solver=jp.HardContactEuler()).x[-1, 0, 1]
    krs = jnp.array([0.5, 0.7, 0.9])
    grads = jax.jit(jax.vmap(jax.grad(height)))(krs)
    for kr, g in zip(krs, grads):
        fd = (height(kr + 1e-6) - height(kr - 1e-6)) / 2e-6
        np.testing.assert_allclose(g, fd, rtol=1e-6)
    # the gradient is the closed form's: after the bounce at t_i = sqrt(2h/g) with speed
    # v_i = g t_i, y(t) = k_r v_i (t - t_i) - g (t - t_i)^2 / 2, so dy/dk_r = v_i (t - t_i).
    t_i = np.sqrt(2 / G)
    np.testing.assert_allclose(grads, G * t_i * (0.7 - t_i), rtol=2e-3)
