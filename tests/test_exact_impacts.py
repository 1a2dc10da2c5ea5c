"""Exact, event-located impacts: impact times, apex heights and their derivatives in closed form."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import value_and_derivative

G = 9.81


def _run(h, kr, g=G, t1=2.0, saveat=None, **kw):
    system = jp.System([jp.Gravity(jnp.stack([jnp.zeros_like(g), -g]))],
                       colliders=[jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=kr)])
    return jp.simulate_exact(system, jp.Particles(jnp.stack([jnp.zeros_like(h), h])[None]), t1=t1, dt=1e-3,
                             saveat=saveat, **kw)


def _impact_times(h, kr, g, n):
    # t_1 = sqrt(2h/g); each bounce leaves at k_r^k v_1 and flies 2 k_r^k v_1 / g.
    v1 = np.sqrt(2 * g * h)
    return np.sqrt(2 * h / g) + np.concatenate([[0.0], np.cumsum(2 * kr ** np.arange(1, n) * v1 / g)])


def test_impact_times_and_apex_heights(x64):
    h, kr = 1.0, 0.7
    t = _impact_times(h, kr, G, 4)
    apex_t = t[:3] + kr ** np.arange(1, 4) * np.sqrt(2 * G * h) / G
    traj = _run(h, kr, saveat=jnp.asarray(apex_t), max_impacts=8, throw=False)
    np.testing.assert_allclose(traj.impacts[:4], t, rtol=1e-9)
    assert np.all(np.isinf(np.asarray(traj.impacts[4:])))
    # apex heights h k_r^(2n), exactly (to the solver tolerance)
    np.testing.assert_allclose(traj.x[:, 0, 1], h * kr ** (2 * np.arange(1, 4)), rtol=1e-7)


def test_impact_time_derivatives_match_closed_form(x64):
    # t_1 = sqrt(2h/g): dt_1/dh = 1/sqrt(2gh), dt_1/dg = -sqrt(2h/g^3)/2; and through the reset,
    # t_2 = t_1 + 2 k_r sqrt(2gh)/g: dt_2/dk_r = 2 sqrt(2gh)/g.
    h, kr, g = 1.0, 0.7, G
    first_two = lambda h, kr, g: _run(h, kr, g, throw=False).impacts[:2]
    (dh, dh2), (dkr, dkr2), (dg, _) = jax.jit(jax.jacrev(first_two, argnums=(0, 1, 2)))(h, kr, g)
    np.testing.assert_allclose(dh, 1 / np.sqrt(2 * g * h), rtol=1e-8)
    np.testing.assert_allclose(dg, -0.5 * np.sqrt(2 * h / g**3), rtol=1e-8)
    np.testing.assert_allclose(dkr, 0.0, atol=1e-12)
    np.testing.assert_allclose(dh2, (1 + 2 * kr) / np.sqrt(2 * g * h), rtol=1e-8)
    np.testing.assert_allclose(dkr2, 2 * np.sqrt(2 * g * h) / g, rtol=1e-8)


def test_exact_gradients_match_finite_differences(x64):
    # A state after two bounces, with respect to height, restitution and gravity.
    def f(theta):
        traj = _run(theta[0], theta[1], theta[2], saveat=jnp.array([1.3, 1.9]), throw=False)
        return jnp.sum(traj.x[..., 1] ** 2) + jnp.sum(traj.v[..., 1])
    theta = jnp.array([1.0, 0.7, G])
    both = value_and_derivative(f)
    grad = both(theta)[1]
    fd = np.array([(both(theta + e)[0] - both(theta - e)[0]) / 2e-6 for e in np.eye(3) * 1e-6])
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_more_impacts_than_allowed_is_an_error():
    with pytest.raises(Exception, match="max_impacts"):
        _run(jnp.array(1.0), jnp.array(0.7), jnp.array(G), t1=3.0, max_impacts=2)
    # errors as values: the trajectory stops at the last impact and says so
    traj = _run(jnp.array(1.0), jnp.array(0.7), jnp.array(G), t1=3.0, max_impacts=2, throw=False)
    assert traj.result == diffrax.RESULTS.max_steps_reached
    assert int(jnp.sum(jnp.isfinite(traj.impacts))) == 2  # num_steps counts solver steps, over both segments
    assert int(traj.num_steps) > 2


def test_exact_model_needs_colliders():
    with pytest.raises(ValueError, match="colliders"):
        jp.simulate_exact(jp.System([jp.Gravity(jnp.array([0.0, -G]))]), jp.Particles(jnp.zeros((1, 2))), t1=1.0)


def test_float32_impacts_use_tolerances_float32_can_meet():
    # In float32 the default controller's tolerances are 1e-5 (a float32 state cannot be held to
    # 1e-8): the drop from 1 m and its three bounces are located to float32's precision, in a
    # modest number of steps.
    h, kr = 1.0, 0.7
    traj = _run(jnp.float32(h), jnp.float32(kr), g=jnp.float32(G), max_impacts=8, throw=False)
    assert traj.x.dtype == jnp.float32
    np.testing.assert_allclose(traj.impacts[:4], _impact_times(h, kr, G, 4), rtol=1e-5)
    assert int(traj.num_steps) < 500
