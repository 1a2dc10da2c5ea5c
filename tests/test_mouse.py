"""The mouse spring: Witkin's damped spring from the pointer to one particle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import lecture_spring_forces


def test_mouse_spring_is_the_lecture_damped_spring_to_a_still_anchor(x64):
    # The force on the grabbed particle equals Witkin's damped spring (rest length 0)
    # between it and a particle at the anchor that does not move; every other particle is free.
    key = jax.random.key(0)
    x, v = jax.random.normal(key, (5, 3)), jax.random.normal(jax.random.key(1), (5, 3))
    anchor = jnp.array([0.3, -0.2, 1.0])
    mouse = jp.MouseSpring(3, stiffness=40.0, damping=2.5).grab(3, anchor)
    f = jp.System([mouse]).force(jp.Particles(x, v))
    ref = lecture_spring_forces(np.vstack([x, anchor]), np.vstack([v, np.zeros(3)]), [[3, 5]], 40.0, 2.5, 0.0)[:5]
    np.testing.assert_allclose(f, ref, rtol=1e-12, atol=1e-12)
    # released: no force; moved: the new anchor
    np.testing.assert_array_equal(jp.System([mouse.release()]).force(jp.Particles(x, v)), 0.0)
    moved = mouse.move(jnp.zeros(3))
    ref = lecture_spring_forces(np.vstack([x, np.zeros(3)]), np.vstack([v, np.zeros(3)]), [[3, 5]], 40.0, 2.5, 0.0)[:5]
    np.testing.assert_allclose(jp.System([moved]).force(jp.Particles(x, v)), ref, rtol=1e-12, atol=1e-12)


def test_dragged_particle_follows_the_damped_oscillator_closed_form(x64):
    # A free particle of mass m at rest, pulled toward a still anchor along a line (no gravity):
    # m x'' = -ks (x - a) - kd x', the underdamped oscillator
    # x(t) - a = (x0 - a) e^{-zeta w t} (cos(wd t) + zeta w / wd sin(wd t)).
    m, ks, kd, a, x0 = 0.5, 20.0, 1.0, 1.0, -0.5
    mouse = jp.MouseSpring(2, ks, kd).grab(0, jnp.array([a, 0.0]))
    p = jp.Particles(jnp.array([[x0, 0.0]]), m=m)
    ts = jnp.linspace(0.0, 2.0, 9)
    traj = jp.simulate(jp.System([mouse]), p, t1=2.0, saveat=ts, solver=jp.VelocityVerlet(), dt=1e-4)
    w = np.sqrt(ks / m)
    zeta = kd / (2 * np.sqrt(ks * m))
    wd = w * np.sqrt(1 - zeta**2)
    t = np.asarray(ts)
    exact = a + (x0 - a) * np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t))
    np.testing.assert_allclose(traj.x[:, 0, 0], exact, atol=2e-4)
    np.testing.assert_allclose(traj.x[:, 0, 1], 0.0, atol=1e-12)


def test_one_compiled_step_serves_every_grab_move_and_release():
    p, system = jp.scenes.rope(n=8)
    traces = []

    @jax.jit
    def step(mouse, particles):
        traces.append(1)
        return jp.simulate(jp.System(system.forces + (mouse,)), particles, t1=0.01, dt=1e-3).x[-1]

    mouse = jp.MouseSpring(2)
    for m in (mouse, mouse.grab(7, jnp.array([1.0, 0.5])), mouse.grab(3, jnp.array([0.0, 1.0])).move(jnp.array([2.0, 2.0])), mouse.release()):
        step(m, p)
    assert len(traces) == 1
    # and the grabbed particle (only it) is pulled toward the anchor
    far = jnp.array([1.0, 3.0])
    x_pulled, x_free = step(mouse.grab(7, far), p), step(mouse, p)
    assert jnp.linalg.norm(x_pulled[7] - far) < jnp.linalg.norm(x_free[7] - far)


def test_mouse_spring_rejects_bad_input():
    with pytest.raises(ValueError, match="MouseSpring.anchor"):
        jp.MouseSpring(3, anchor=jnp.zeros(2))
    with pytest.raises(ValueError, match="MouseSpring.index"):
        jp.MouseSpring(2, index=-1)
    with pytest.raises(ValueError, match="MouseSpring.stiffness"):
        jp.MouseSpring(2, stiffness=-1.0)
    with pytest.raises(ValueError, match="MouseSpring.index.*\\[0, 3\\)"):
        jp.System([jp.MouseSpring(2).grab(5, jnp.zeros(2))]).force(jp.Particles(jnp.zeros((3, 2))))
    with pytest.raises(ValueError, match="MouseSpring.anchor: has 2 coordinates"):
        jp.System([jp.MouseSpring(2)]).force(jp.Particles(jnp.zeros((3, 3))))


def test_mouse_spring_is_finite_with_the_particle_on_the_anchor():
    mouse = jp.MouseSpring(2, 10.0, 1.0).grab(0, jnp.zeros(2))
    x, v = jnp.zeros((1, 2)), jnp.ones((1, 2))
    f = jp.System([mouse]).force(jp.Particles(x, v))
    g = jax.grad(lambda x: jnp.sum(jp.System([mouse]).force(jp.Particles(x, v)) ** 2))(x)
    assert np.all(np.isfinite(f)) and np.all(np.isfinite(g))
