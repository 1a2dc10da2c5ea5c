"""Each force law against Witkin's explicit formula, and force == -grad(energy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import lecture_spring_forces


def _random_state(key, n, d):
    kx, kv, km = jax.random.split(key, 3)
    x = jax.random.normal(kx, (n, d))
    v = jax.random.normal(kv, (n, d))
    m = jax.random.uniform(km, (n,), minval=0.5, maxval=2.0)
    return jp.Particles(x, v, m)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_gravity_is_m_g(d):
    p = _random_state(jax.random.key(0), 5, d)
    g = jnp.arange(1.0, d + 1.0) * -3.0
    f = jp.System([jp.Gravity(g)]).force(p)
    np.testing.assert_allclose(f, p.m[:, None] * g[None, :], rtol=1e-6)


def test_drag_is_minus_k_v():
    p = _random_state(jax.random.key(1), 6, 3)
    np.testing.assert_allclose(jp.System([jp.Drag(0.7)]).force(p), -0.7 * p.v, rtol=1e-6)
    k = jnp.linspace(0.0, 2.0, 6)
    np.testing.assert_allclose(jp.System([jp.Drag(k)]).force(p), -k[:, None] * p.v, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("per_spring", [False, True])
def test_damped_springs_match_lecture_formula(x64, d, per_spring):
    p = _random_state(jax.random.key(2), 7, d)
    rng = np.random.default_rng(0)
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [0, 6], [2, 5], [1, 4]])
    s = len(pairs)
    ks, kd, r = (rng.uniform(0.5, 3.0, s), rng.uniform(0.1, 1.0, s), rng.uniform(0.2, 1.0, s)) if per_spring else (40.0, 0.3, 0.5)
    f = jp.System([jp.Springs(pairs, ks, kd, r)]).force(p)
    np.testing.assert_allclose(f, lecture_spring_forces(p.x, p.v, pairs, ks, kd, r), rtol=1e-10, atol=1e-12)


def test_conservative_force_is_minus_grad_energy(x64):
    p = _random_state(jax.random.key(3), 6, 3)
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    system = jp.System([
        jp.Gravity(jnp.array([0.0, 0.0, -9.81])),
        jp.Springs(pairs, 30.0, 0.0, 0.4),
        jp.Potential(lambda x, t: 0.5 * jnp.sum(x**4) * (1 + t)),
        jp.Constraint(jp.Distance(0.3), jnp.array([[0, 3], [2, 5]]), 12.0),
        jp.Constraint(jp.Coincidence(), jnp.array([1, 4]), 5.0),
    ])
    still = jp.Particles(p.x, jnp.zeros_like(p.v), p.m)
    grad_u = jax.grad(lambda x: system.potential_energy(jp.Particles(x, still.v, p.m), 0.5))(p.x)
    np.testing.assert_allclose(system.force(still, 0.5), -grad_u, rtol=1e-12, atol=1e-12)


def test_dissipative_force_is_minus_grad_dissipation(x64):
    p = _random_state(jax.random.key(4), 5, 2)
    system = jp.System([jp.Drag(0.4), jp.Springs(jnp.array([[0, 1], [2, 3], [3, 4]]), 0.0, 2.5, 0.0),
                        jp.Constraint(jp.Distance(1.0), jnp.array([0, 4]), 0.0, 1.5)])
    grad_d = jax.grad(lambda v: system.dissipation(jp.Particles(p.x, v, p.m)))(p.v)
    np.testing.assert_allclose(system.force(p), -grad_d, rtol=1e-12, atol=1e-12)
    # Rayleigh: the power of the dissipative forces is -2D for D quadratic in v.
    power = jnp.sum(system.force(p) * p.v)
    np.testing.assert_allclose(power, -2 * system.dissipation(p), rtol=1e-12)


def test_coincidence_constraint_matches_lecture(x64):
    # f1 = -ks (x1 - x2) - kd (v1 - v2), f2 = -f1.
    p = _random_state(jax.random.key(5), 3, 3)
    ks, kd = 7.0, 0.9
    f = jp.System([jp.Constraint(jp.Coincidence(), jnp.array([0, 2]), ks, kd)]).force(p)
    f1 = -ks * (p.x[0] - p.x[2]) - kd * (p.v[0] - p.v[2])
    np.testing.assert_allclose(f[0], f1, rtol=1e-12)
    np.testing.assert_allclose(f[2], -f1, rtol=1e-12)
    np.testing.assert_allclose(f[1], 0.0, atol=1e-15)


def test_distance_constraint_matches_lecture_spring(x64):
    # The distance behaviour function with E = ks/2 c.c is Witkin's damped spring,
    # vectorised over (M, 2) index pairs with per-constraint coefficients.
    p = _random_state(jax.random.key(6), 6, 3)
    pairs = np.array([[0, 1], [2, 3], [4, 5], [1, 4]])
    ks, kd = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.5, 0.2, 0.1, 0.3])
    f = jp.System([jp.Constraint(jp.Distance(0.6), pairs, ks, kd)]).force(p)
    np.testing.assert_allclose(f, lecture_spring_forces(p.x, p.v, pairs, ks, kd, 0.6), rtol=1e-10)


def test_force_field_wind():
    p = _random_state(jax.random.key(7), 4, 2)
    wind = lambda x, t: jnp.stack([jnp.sin(t) * (1 + x[:, 1]), jnp.zeros(x.shape[0])], axis=-1)
    f = jp.System([jp.ForceField(wind)]).force(p, 0.3)
    np.testing.assert_allclose(f[:, 0], np.sin(0.3) * (1 + p.x[:, 1]), rtol=1e-6)
    np.testing.assert_allclose(f[:, 1], 0.0)
    # A constant (d,) field broadcasts to every particle; per_particle vmaps a one-particle fn.
    f = jp.System([jp.ForceField(lambda x, t: jnp.array([2.0, -1.0]))]).force(p)
    np.testing.assert_allclose(f, np.tile([2.0, -1.0], (4, 1)))
    swirl = lambda xi, t: jnp.array([-xi[1], xi[0]])
    f = jp.System([jp.ForceField(swirl, per_particle=True)]).force(p)
    np.testing.assert_allclose(f, np.stack([-p.x[:, 1], p.x[:, 0]], -1), rtol=1e-6)


def test_potential_harmonic_well():
    p = _random_state(jax.random.key(8), 5, 3)
    f = jp.System([jp.Potential(lambda x, t: 0.5 * 3.0 * jnp.sum(x**2))]).force(p)
    np.testing.assert_allclose(f, -3.0 * p.x, rtol=1e-6)


def test_forces_sum(x64):
    p = _random_state(jax.random.key(9), 4, 2)
    parts = [jp.Gravity(jnp.array([0.0, -9.81])), jp.Drag(0.2), jp.Springs(jnp.array([[0, 1], [2, 3]]), 5.0, 0.5, 0.3),
             jp.ForceField(lambda x, t: jnp.array([1.0, 0.0]))]
    total = jp.System(parts).force(p)
    np.testing.assert_allclose(total, sum(jp.System([f]).force(p) for f in parts), rtol=1e-12)


def test_kinetic_energy():
    p = _random_state(jax.random.key(10), 5, 3)
    np.testing.assert_allclose(jp.kinetic_energy(p), 0.5 * np.sum(np.asarray(p.m)[:, None] * np.asarray(p.v) ** 2), rtol=1e-6)
