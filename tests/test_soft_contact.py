"""Soft contact: rest depth, restitution, Coulomb and linear friction, gradients, every shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import central_difference, value_and_derivative

G = 9.81


def _down(d):
    return jnp.zeros(d).at[-1].set(-G)


def _up(d):
    return jnp.zeros(d).at[-1].set(1.0)


def _settle(collider, x0, d, m=2.0, t1=3.0, dt=2e-4):
    p = jp.Particles(jnp.asarray(x0)[None], m=jnp.array([m]))
    system = jp.System([jp.Gravity(_down(d))], colliders=[collider])
    return jp.simulate(system, p, t1=t1, dt=dt, solver=jp.VelocityVerlet())


@pytest.mark.parametrize("d", [1, 2, 3])
def test_rest_depth_on_plane_is_mg_over_k(x64, d):
    k, m = 2e4, 2.0
    c = jp.damping_for_restitution(0.2, k, m)
    plane = jp.Plane(jnp.zeros(d), _up(d), stiffness=k, damping=c)
    traj = _settle(plane, jnp.zeros(d).at[-1].set(0.01), d, m)
    np.testing.assert_allclose(traj.x[-1, 0, -1], -m * G / k, rtol=1e-6)
    np.testing.assert_allclose(traj.v[-1, 0], 0.0, atol=1e-8)


@pytest.mark.parametrize("d", [2, 3])
def test_sphere_box_and_sdf_rest_depth(x64, d):
    k, m = 2e4, 2.0
    c = jp.damping_for_restitution(0.2, k, m)
    kw = dict(stiffness=k, damping=c)
    top = jnp.zeros(d).at[-1].set(1.0)
    depth = m * G / k
    cases = [
        (jp.Sphere(jnp.zeros(d), 1.0, **kw), top + 0.01 * _up(d), top - depth * _up(d)),            # on a ball
        (jp.Sphere(jnp.zeros(d), 1.0, inside=True, **kw), jnp.zeros(d), -top - depth * _up(d)),      # in a bowl
        (jp.Box(jnp.zeros(d), jnp.ones(d), **kw), top + 0.01 * _up(d), top - depth * _up(d)),         # on a box
        (jp.Box(jnp.zeros(d), jnp.ones(d), inside=True, **kw), jnp.zeros(d), -top - depth * _up(d)),  # in a box
        (jp.SDF(lambda x: x[-1] - 1.0, **kw), top + 0.01 * _up(d), top - depth * _up(d)),             # a floor at 1
    ]
    for collider, x0, rest in cases:
        traj = _settle(collider, x0, d, m)
        np.testing.assert_allclose(traj.x[-1, 0], rest, atol=1e-9, err_msg=type(collider).__name__)


def test_sdf_equals_plane(x64):
    # The same geometry given two ways gives the same motion, friction and damping included.
    n = jnp.array([0.3, 1.0, 0.2]) / jnp.linalg.norm(jnp.array([0.3, 1.0, 0.2]))
    kw = dict(stiffness=5e3, damping=10.0, friction=0.3, mu=0.4)
    p = jp.Particles(jnp.array([[0.0, 0.2, 0.0]]), jnp.array([[1.0, -1.0, 0.5]]))
    run = lambda c: jp.simulate(jp.System([jp.Gravity(_down(3))], colliders=[c]), p, t1=1.0, dt=1e-4,
                                solver=jp.VelocityVerlet()).x[-1]
    np.testing.assert_allclose(run(jp.SDF(lambda x: jnp.dot(x, n), **kw)), run(jp.Plane(jnp.zeros(3), n, **kw)), rtol=1e-10)


@pytest.mark.parametrize("e", [0.9, 0.6, 0.3])
def test_bounce_restitution_matches_helper(x64, e):
    k, m = 1e6, 1.0
    plane = jp.Plane(jnp.zeros(2), _up(2), stiffness=k, damping=jp.damping_for_restitution(e, k, m), damping_width=0.0)
    # Without gravity the contact is exactly the helper's damped oscillator: speed out = e * speed in.
    p = jp.Particles(jnp.array([[0.0, 0.0]]), jnp.array([[0.0, -3.0]]), m=m)
    out = jp.simulate(jp.System([], colliders=[plane]), p, t1=0.01, dt=1e-6, solver=jp.VelocityVerlet())
    np.testing.assert_allclose(out.v[-1, 0, 1] / 3.0, e, rtol=1e-3)
    # Dropped from h under gravity, the apex after the bounce is about e^2 h. Gravity also acts
    # during the contact (m g is g/(v w) ~ 0.3% of the peak contact force here), which the
    # helper ignores: hence the 1.5% allowance.
    h = 0.5
    p = jp.Particles(jnp.array([[0.0, h]]), m=m)
    t_impact = np.sqrt(2 * h / G)
    ts = jnp.linspace(t_impact + 0.01, t_impact * (1 + e) + 0.02, 4001)  # past the contact, around the apex
    traj = jp.simulate(jp.System([jp.Gravity(_down(2))], colliders=[plane]), p, t1=float(ts[-1]), dt=2e-6,
                       solver=jp.VelocityVerlet(), saveat=ts)
    np.testing.assert_allclose(np.sqrt(float(np.max(traj.x[:, 0, 1])) / h), e, rtol=1.5e-2)
    np.testing.assert_allclose(jp.restitution_for_damping(jp.damping_for_restitution(e, k, m), k, m), e, rtol=1e-10)


def test_smooth_damping_switch_changes_restitution_only_slightly(x64):
    k, m, e = 1e5, 1.0, 0.5
    c = jp.damping_for_restitution(e, k, m)
    p = jp.Particles(jnp.array([[0.0, 0.0]]), jnp.array([[0.0, -3.0]]), m=m)
    out = []
    for width in (0.0, 1e-4):
        plane = jp.Plane(jnp.zeros(2), _up(2), stiffness=k, damping=c, damping_width=width)
        out.append(float(jp.simulate(jp.System([], colliders=[plane]), p, t1=0.02, dt=1e-6, solver=jp.VelocityVerlet()).v[-1, 0, 1]) / 3.0)
    np.testing.assert_allclose(out[0], e, rtol=1e-3)
    assert e < out[1] < e + 0.05  # the switch-on (width << max depth ~ 9.5 mm) removes a little less


def test_linear_friction_decays_tangential_velocity_exponentially(x64):
    # At rest depth on a level plane the normal force is m g, so f_f = -k_f m g v_T and
    # v_T(t) = v_T(0) exp(-k_f g t): Witkin's linear friction, closed form.
    k, m, kf = 1e5, 0.5, 0.2
    plane = jp.Plane(jnp.zeros(3), _up(3), stiffness=k, damping=jp.damping_for_restitution(0.1, k, m), friction=kf)
    p = jp.Particles(jnp.array([[0.0, 0.0, -m * G / k]]), jnp.array([[1.5, -0.5, 0.0]]), m=m)
    ts = jnp.linspace(0.0, 1.0, 11)
    traj = jp.simulate(jp.System([jp.Gravity(_down(3))], colliders=[plane]), p, t1=1.0, dt=1e-4,
                       solver=jp.VelocityVerlet(), saveat=ts)
    np.testing.assert_allclose(traj.v[:, 0, :2], np.array([1.5, -0.5]) * np.exp(-kf * G * np.asarray(ts))[:, None], rtol=1e-5)


@pytest.mark.parametrize("angle_deg, mu", [(20.0, 0.6), (30.0, 0.2)], ids=["sticks", "slides"])
def test_coulomb_friction_on_inclined_plane(x64, angle_deg, mu):
    th = np.deg2rad(angle_deg)
    k, m, eps = 1e5, 1.0, 1e-3
    n = jnp.array([-np.sin(th), np.cos(th)])   # the slope rises to the left; down-slope is +x
    s = jnp.array([np.cos(th), np.sin(th)])
    plane = jp.Plane(jnp.zeros(2), n, stiffness=k, damping=jp.damping_for_restitution(0.1, k, m), mu=mu, friction_eps=eps)
    x0 = -(m * G * np.cos(th) / k) * n         # at rest depth, at rest
    p = jp.Particles(x0[None], m=m)
    ts = jnp.array([1.0, 2.0])
    traj = jp.simulate(jp.System([jp.Gravity(_down(2))], colliders=[plane]), p, t1=2.0, dt=1e-4,
                       solver=jp.VelocityVerlet(), saveat=ts)
    v_slope = -np.asarray(traj.v[:, 0] @ s)     # down-slope speed
    if mu > np.tan(th):
        # Smoothed Coulomb balances gravity at v/sqrt(v^2 + eps^2) = tan(th)/mu: a creep of order eps.
        r = np.tan(th) / mu
        np.testing.assert_allclose(v_slope, eps * r / np.sqrt(1 - r**2), rtol=1e-3)
    else:
        # Sliding: a = g (sin th - mu cos th), up to the O(eps^2/v^2) smoothing.
        a = G * (np.sin(th) - mu * np.cos(th))
        np.testing.assert_allclose(v_slope[1] - v_slope[0], a * 1.0, rtol=1e-4)


def _bounce_loss(theta, x0y):
    stiffness, damping, mu, friction, vx = theta
    plane = jp.Plane(jnp.zeros(2), _up(2), stiffness=stiffness, damping=damping, mu=mu, friction=friction)
    p = jp.Particles(jnp.array([[0.0, x0y]]), jnp.array([[vx, -1.0]]), m=1.0)
    traj = jp.simulate(jp.System([jp.Gravity(_down(2))], colliders=[plane]), p, t1=0.3, dt=1e-4,
                       solver=jp.VelocityVerlet(), saveat=jnp.array([0.1, 0.2, 0.3]))
    return jnp.sum(traj.x**2) + jnp.sum(traj.v[-1] ** 2)


@pytest.mark.parametrize("x0y", [0.05, 0.0, -0.02], ids=["falling", "exactly_touching", "deeply_penetrating"])
def test_soft_contact_gradients_match_finite_differences(x64, x0y):
    theta = jnp.array([3e3, 20.0, 0.3, 0.2, 0.8])   # stiffness, damping, mu, k_f, initial horizontal speed
    both = value_and_derivative(lambda t: _bounce_loss(t, x0y))
    grad = both(theta)[1]
    assert np.all(np.isfinite(grad))
    fd = central_difference(lambda t: both(t)[0], theta, eps=1e-6 * np.maximum(np.abs(np.asarray(theta)), 1.0))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("make, field", [
    (lambda: jp.Plane(jnp.zeros(2), jnp.zeros(2)), "Plane.normal"),
    (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0, 0.0])), "Plane.normal"),
    (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=-1.0), "Plane.stiffness"),
    (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), damping=jnp.nan), "Plane.damping"),
    (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), friction_eps=0.0), "Plane.friction_eps"),
    (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=1.5), "Plane.restitution"),
    (lambda: jp.Sphere(jnp.zeros(3), -1.0), "Sphere.radius"),
    (lambda: jp.Sphere(jnp.zeros(3), 1.0, mu=-0.1), "Sphere.mu"),
    (lambda: jp.Box(jnp.zeros(3), jnp.array([1.0, 0.0, 1.0])), "Box.half_extents"),
    (lambda: jp.Box(jnp.zeros(3), jnp.ones(2)), "Box.half_extents"),
    (lambda: jp.SDF("floor"), "SDF.fn"),
])
def test_bad_colliders(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()


def test_collider_dimension_must_match_particles():
    system = jp.System([], colliders=[jp.Plane(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))])
    with pytest.raises(ValueError, match="Plane"):
        system.force(jp.Particles(jnp.zeros((2, 2))))


def test_several_colliders_at_once(x64):
    # Pressed into the corner of a floor and a wall by gravity and a horizontal push F, a
    # particle rests at depth m g / k_floor in the floor and F / k_wall in the wall.
    m, F = 2.0, 3.0
    floor = jp.Plane(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), stiffness=2e4, damping=40.0)
    wall = jp.Plane(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), stiffness=5e3, damping=40.0)
    system = jp.System([jp.Gravity(_down(3)), jp.ForceField(lambda x, t: jnp.array([-F, 0.0, 0.0]))], colliders=[floor, wall])
    traj = jp.simulate(system, jp.Particles(jnp.array([[0.01, 0.0, 0.01]]), m=m), t1=3.0, dt=2e-4, solver=jp.VelocityVerlet())
    np.testing.assert_allclose(traj.x[-1, 0], [-F / 5e3, 0.0, -m * G / 2e4], atol=1e-9)


def test_contact_models_in_float32():
    # The default dtype: each model reproduces its closed form to float32 accuracy.
    k, m = 2e4, 2.0
    plane = jp.Plane(jnp.zeros(2), _up(2), stiffness=k, damping=jp.damping_for_restitution(0.2, k, m), restitution=0.7)
    system = jp.System([jp.Gravity(_down(2))], colliders=[plane])
    soft = jp.simulate(system, jp.Particles(jnp.array([[0.0, 0.01]]), m=m), t1=3.0, dt=2e-4, solver=jp.VelocityVerlet())
    assert soft.x.dtype == jnp.float32
    np.testing.assert_allclose(soft.x[-1, 0, 1], -m * G / k, rtol=1e-3)
    hard = jp.simulate(system, jp.Particles(jnp.array([[0.0, 0.0]]), m=m), t1=3.0, dt=1e-3, solver=jp.HardContactEuler())
    np.testing.assert_array_equal(hard.x[-1, 0], [0.0, 0.0])
    exact = jp.simulate_exact(system, jp.Particles(jnp.array([[0.0, 1.0]]), m=m), t1=1.2, dt=1e-3)
    np.testing.assert_allclose(exact.impacts[:2], [np.sqrt(2 / G), np.sqrt(2 / G) * (1 + 2 * 0.7)], rtol=1e-5)


def test_containers_work_under_jit_of_the_whole_system():
    # `inside` chooses the geometry: it must stay static when a system is a jit argument. A
    # ball dropped from 1.5 m above the container's floor (elastic contact, k = 1e4 N/m, m = 1
    # kg) reaches it and is held: it sinks in by at most delta with k delta^2 / 2 = m g (h +
    # delta), and the jitted run equals the eager one.
    g, k, h = 9.81, 1e4, 1.5
    delta = (m_g := g) / k * (1 + np.sqrt(1 + 2 * k * h / m_g))
    p = jp.Particles(jnp.array([[0.0, 0.0, 0.5]]))
    ts = jnp.linspace(0.0, 1.0, 1001)
    for collider in (jp.Sphere(jnp.zeros(3), 1.0, inside=True), jp.Box(jnp.zeros(3), jnp.ones(3), inside=True)):
        system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -g]))], colliders=[collider])
        z = jax.jit(lambda s: jp.simulate(s, p, t1=1.0, dt=1e-3, saveat=ts).x[:, 0, 2])(system)
        assert float(jnp.min(z)) < -1.0  # it reached the floor ...
        assert float(jnp.min(z)) > -1.0 - 1.05 * delta  # ... and was held by it
        np.testing.assert_allclose(z, jp.simulate(system, p, t1=1.0, dt=1e-3, saveat=ts).x[:, 0, 2], atol=1e-5)


def test_zero_contact_coefficients_left_out_keep_values_and_gradients(x64):
    # A collider whose damping, friction and mu are concrete zeros leaves those terms out of
    # the trace; the motion must equal the one with the same zeros traced (all terms kept), and
    # the gradient with respect to those coefficients at 0 (now traced: kept) must equal
    # central differences.
    def loss(theta, x0y=0.0):
        return _bounce_loss(theta, x0y)

    zeros = jnp.array([3e3, 0.0, 0.0, 0.0, 0.8])
    concrete = _bounce_loss(zeros, 0.0)                  # closed over: the terms are left out
    both = value_and_derivative(loss)
    traced, grad = both(zeros)                           # traced: every term is evaluated
    np.testing.assert_allclose(concrete, traced, rtol=1e-13)
    assert np.all(grad[1:4] != 0)                        # each coefficient moves the bounce
    fd = central_difference(lambda t: both(t)[0], zeros, eps=1e-6 * np.maximum(np.abs(np.asarray(zeros)), 1.0))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-9)
