"""The fast force paths stay derived: every force equals -grad of the total energy."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
from helpers import lecture_spring_forces


def _state(p, key, scale=0.05):
    kx, kv = jax.random.split(key)
    return jp.Particles(p.x + scale * jax.random.normal(kx, p.x.shape), jax.random.normal(kv, p.x.shape), p.m, p.pinned)


def _energy_forces(system, p):
    """-dU/dx - dD/dv from the totals the forces declare, with one global jax.grad each."""
    potential = lambda x: sum(f.potential_energy(x, p.m, 0.0) for f in system.forces + system.colliders if isinstance(f, jp.AbstractPotential))
    dissipation = lambda v: sum(f.dissipation(p.x, v, p.m, 0.0) for f in system.forces + system.colliders if isinstance(f, jp.AbstractDissipation))
    return -jax.grad(potential)(p.x) - jax.grad(dissipation)(p.v)


def test_pair_path_equals_minus_grad_of_the_total_energy(x64):
    # A cloth with structural, shear and bend springs, per-spring stiffness, damping, gravity,
    # drag and a soft sphere: the system's force (pair path for the springs) against the
    # global gradient of the declared energy and dissipation, and against the lecture's law.
    p, system = jp.scenes.cloth(nx=7, ny=6, shear=True, bend=True, drag=0.1)
    springs = system.forces[1]
    ks = 50.0 + 10.0 * jnp.arange(springs.pairs.shape[0]) % 7
    system = eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), system, (ks, jnp.asarray(0.3)))
    system = jp.System(system.forces, colliders=[jp.Sphere(jnp.array([0.5, 0.0, -0.5]), 0.3, stiffness=1e3, damping=1.0)])
    q = _state(p, jax.random.key(1))
    np.testing.assert_allclose(system.force(q), _energy_forces(system, q), rtol=1e-12, atol=1e-12)
    springs = system.forces[1]
    lecture = lecture_spring_forces(q.x, q.v, springs.pairs, springs.stiffness, springs.damping, springs.rest_length)
    np.testing.assert_allclose(jp.System([springs]).force(q), lecture, rtol=1e-10, atol=1e-10)


def test_pair_path_gradients_match_the_global_gradient_path(x64):
    # Second order: d(force)/d(stiffness, damping) through the pair path equals that of the
    # global -grad of the summed energy.
    p, system = jp.scenes.cloth(nx=5, ny=5, shear=True)
    q = _state(p, jax.random.key(2))
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)

    def fast(theta):
        return jnp.sum(eqx.tree_at(where, system, tuple(theta)).force(q) ** 2)

    def reference(theta):
        return jnp.sum(_energy_forces(eqx.tree_at(where, system, tuple(theta)), q) ** 2)

    theta = jnp.array([300.0, 0.7])
    np.testing.assert_allclose(jax.grad(fast)(theta), jax.grad(reference)(theta), rtol=1e-11)
    np.testing.assert_allclose(jax.jacfwd(fast)(theta), jax.jacfwd(reference)(theta), rtol=1e-11)
    # and with respect to the state: the force Jacobians d f / d x and d f / d v (the damping
    # force depends on x through the spring direction)
    state_force = lambda x, v: system.force(jp.Particles(x, v, q.m, q.pinned))
    state_reference = lambda x, v: _energy_forces(system, jp.Particles(x, v, q.m, q.pinned))
    for argnum in (0, 1):
        np.testing.assert_allclose(jax.jacfwd(state_force, argnum)(q.x, q.v), jax.jacfwd(state_reference, argnum)(q.x, q.v), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(jax.jacrev(state_force, argnum)(q.x, q.v), jax.jacfwd(state_reference, argnum)(q.x, q.v), rtol=1e-10, atol=1e-9)


def test_pair_path_is_finite_for_coincident_particles_and_zero_length_springs():
    # Two springs whose ends coincide (one of rest length 0, one of rest length 0.5): force,
    # and its gradients with respect to positions and stiffness, stay finite.
    x = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    q = jp.Particles(x, jnp.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]))
    springs = jp.Springs(jnp.array([[0, 1], [1, 0], [1, 2]]), 10.0, 0.5, jnp.array([0.0, 0.5, 1.0]))
    system = jp.System([springs])
    f = system.force(q)
    assert np.all(np.isfinite(f))
    g = jax.grad(lambda x: jnp.sum(system.force(jp.Particles(x, q.v)) ** 2))(x)
    assert np.all(np.isfinite(g))
    gk = jax.grad(lambda k: jnp.sum(jp.System([eqx.tree_at(lambda s: s.stiffness, springs, k)]).force(q) ** 2))(10.0)
    assert np.isfinite(gk)
