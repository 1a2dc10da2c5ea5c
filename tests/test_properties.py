"""Invariants that hold for every force, collider and input: checked on random systems drawn by
hypothesis, and for every constructor inside `jax.jit`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import jaxparticles as jp

SETTINGS = settings(max_examples=10, deadline=None, derandomize=True)


def _every_force_and_collider(k):
    """One of each force and collider, built from the (possibly traced) scalar parameter `k`."""
    x = np.array([[0.0, 0.0], [0.3, 0.1], [0.1, 0.4]])  # data: concrete also inside jit
    nl = jp.neighbor_list(x, 0.2, skin=0.1, lower=[-1.0, -1.0], upper=[1.0, 1.0])
    pairs = jnp.array([[0, 1], [1, 2]])
    forces = [
        jp.Gravity(jnp.array([0.0, -k])),
        jp.Drag(k),
        jp.Springs(pairs, k, 0.1 * k, 0.2 * k),
        jp.GridSprings((3, 1), [(1, 0)], k, 0.1 * k, 0.1 * k),
        jp.SoftSpheres(nl, 0.05 * k, k, 0.1 * k),
        jp.Constraint(jp.Distance(0.1 * k), jnp.array([0, 2]), k, 0.1 * k),
        jp.Constraint(jp.Coincidence(), jnp.array([[0, 1]]), k),
        jp.ForceField(lambda x, t: jnp.array([k, 0.0])),
        jp.Potential(lambda x, t: k * jnp.sum(x**2)),
        jp.MouseSpring(2, stiffness=k, damping=0.1 * k, index=1, anchor=jnp.array([k, 0.0]), active=1.0),
    ]
    contact = dict(stiffness=100 * k, damping=k, friction=0.1 * k, mu=0.1 * k, restitution=0.5)
    colliders = [
        jp.Plane(jnp.array([0.0, -k]), jnp.array([0.0, 1.0]), **contact),
        jp.Sphere(jnp.array([0.0, -2.0]), k, **contact),
        jp.Box(jnp.array([0.0, 0.0]), jnp.array([2.0, 2.0]) * k, inside=True, **contact),
        jp.SDF(lambda x: x[1] + 2 * k, **contact),
    ]
    return jp.Particles(x, 0.1 * x), jp.System(forces, colliders)


def test_every_force_and_collider_builds_inside_jit_from_traced_parameters():
    def force(k):
        p, system = _every_force_and_collider(k)
        return system.force(p)

    # built from a concrete k (validated at construction) and from a traced one: the same force
    concrete, traced = jax.jit(lambda: force(1.0))(), jax.jit(force)(1.0)
    assert np.all(np.isfinite(concrete))
    np.testing.assert_allclose(traced, concrete, rtol=1e-5, atol=1e-5)
    # a simulation and a gradient with respect to the parameter every one of them was built from
    run = jax.jit(lambda k: jp.simulate(*_every_force_and_collider(k)[::-1], t1=0.01, dt=1e-3).x[-1])
    assert np.all(np.isfinite(run(1.0)))
    g = jax.jit(jax.grad(lambda k: jnp.sum(force(k) ** 2)))(1.0)
    assert np.isfinite(g) and g != 0


def test_soft_spheres_radius_larger_than_the_list_cutoff_raises_also_when_traced():
    x = jnp.array([[0.0, 0.0], [0.3, 0.0]])
    nl = jp.neighbor_list(x, 0.1, lower=[-1.0, -1.0], upper=[1.0, 1.0])
    with pytest.raises(ValueError, match="SoftSpheres.radius"):
        jp.SoftSpheres(nl, 0.2, 1.0)
    run = jax.jit(lambda r: jp.System([jp.SoftSpheres(nl, r, 1.0)]).force(jp.Particles(x)))
    np.testing.assert_allclose(run(0.04), 0.0)
    with pytest.raises(Exception, match="SoftSpheres.radius"):
        jax.block_until_ready(run(0.2))


# -- random spring networks ----------------------------------------------------------------------


@st.composite
def spring_networks(draw):
    """A random network as NumPy arrays: 2-6 particles in d = 1..3 (some coincident), 1-8
    springs between them (repeated pairs and zero rest lengths allowed), random stiffness,
    damping and masses."""
    n = draw(st.integers(2, 6))
    d = draw(st.integers(1, 3))
    coords = st.floats(-1.0, 1.0, allow_nan=False)
    x = draw(hnp.arrays(np.float64, (n, d), elements=coords))
    if draw(st.booleans()):
        x[1] = x[0]  # two coincident particles
    v = draw(hnp.arrays(np.float64, (n, d), elements=coords))
    s = draw(st.integers(1, 8))
    i = draw(hnp.arrays(np.int64, s, elements=st.integers(0, n - 1)))
    j = (i + draw(hnp.arrays(np.int64, s, elements=st.integers(1, n - 1)))) % n
    positive = st.floats(0.1, 10.0)
    ks = draw(hnp.arrays(np.float64, s, elements=positive))
    kd = draw(hnp.arrays(np.float64, s, elements=st.floats(0.0, 2.0)))
    rest = draw(hnp.arrays(np.float64, s, elements=st.sampled_from([0.0, 0.1, 0.5])))
    m = draw(hnp.arrays(np.float64, n, elements=positive))
    return x, v, m, np.stack([i, j], 1), ks, kd, rest


@SETTINGS
@given(spring_networks())
def test_random_spring_networks_force_is_minus_grad_energy_finite_and_momentum_free(net):
    x, v, m, pairs, ks, kd, rest = net
    with jax.enable_x64(True):
        springs = jp.Springs(pairs, ks, kd, rest)

        @eqx.filter_jit  # one compilation per drawn network, every quantity in it
        def quantities(springs, x, v, m):
            system = jp.System([springs])
            at = lambda x, v: jp.Particles(x, v, m)
            f = system.force(at(x, v))
            still = system.force(at(x, jnp.zeros_like(v)))
            grad_u = jax.grad(lambda x: system.potential_energy(at(x, v)))(x)
            grad_d = jax.grad(lambda v: system.dissipation(at(x, v)))(v)
            loss = lambda s, x: jnp.sum(jp.System([s]).force(at(x, v)) ** 2)
            return f, still, grad_u, grad_d, eqx.filter_grad(loss)(springs, x), jax.grad(loss, argnums=1)(springs, x)

        f, still, grad_u, grad_d, gs, gx = quantities(springs, *(jnp.asarray(a) for a in (x, v, m)))
        assert np.all(np.isfinite(f))
        # internal forces: no net force (momentum conserved)
        np.testing.assert_allclose(jnp.sum(f, axis=0), 0.0, atol=1e-9)
        # the conservative part is -dU/dx, the damping part -dD/dv (both derived by the pair
        # kernel, checked against jax.grad of the declared totals)
        np.testing.assert_allclose(still, -grad_u, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f - still, -grad_d, rtol=1e-9, atol=1e-9)
        # gradients of the force with respect to every parameter and the positions are finite,
        # also at coincident particles and zero-length springs
        assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves(gs))
        assert np.all(np.isfinite(gx))


@SETTINGS
@given(st.sampled_from(["plane", "sphere", "box"]), st.floats(0.0, 1.0), st.floats(0.0, 2.0),
       hnp.arrays(np.float64, (4, 2), elements=st.floats(-1.0, 1.0)))
def test_random_colliders_give_finite_forces_and_gradients(kind, friction, damping, x):
    contact = dict(stiffness=1e3, damping=damping, friction=friction, mu=friction)
    collider = {
        "plane": lambda: jp.Plane(jnp.zeros(2), jnp.array([0.3, 1.0]), **contact),
        "sphere": lambda: jp.Sphere(jnp.zeros(2), 0.5, **contact),
        "box": lambda: jp.Box(jnp.zeros(2), jnp.array([0.5, 0.4]), inside=bool(friction > 0.5), **contact),
    }[kind]()
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81]))], colliders=[collider])

    @jax.jit
    def quantities(system, x, v):
        force = lambda x, v: system.force(jp.Particles(x, v))
        grad_u = jax.grad(lambda x: system.potential_energy(jp.Particles(x)))(x)
        return force(x, v), force(x, jnp.zeros_like(v)), grad_u, jax.jacfwd(force, (0, 1))(x, v)

    f, still, grad_u, jacobians = quantities(system, jnp.asarray(x), jnp.ones(x.shape))
    assert np.all(np.isfinite(f))
    # the contact's conservative part is -dU/dx of its penetration energy
    np.testing.assert_allclose(still, -grad_u, rtol=1e-4, atol=1e-3)
    # finite derivatives of the force in the positions and the velocities
    assert all(np.all(np.isfinite(j)) for j in jacobians)


# -- random bad input ----------------------------------------------------------------------------

BAD_INPUTS = [
    (lambda v: jp.Particles(jnp.zeros((3, 2)), m=jnp.array([1.0, v, 1.0])), "Particles.m", st.floats(-10.0, 0.0)),
    (lambda v: jp.Particles(jnp.zeros((3, 2)) + v), "Particles.x", st.sampled_from([np.nan, np.inf, -np.inf])),
    (lambda v: jp.Springs(jnp.array([[0, 1]]), v), "Springs.stiffness", st.floats(-10.0, -1e-6)),
    (lambda v: jp.Springs(jnp.array([[0, int(v)]]), 1.0), "Springs.pairs", st.floats(-5.0, -1.0).map(np.floor)),
    (lambda v: jp.Drag(v), "Drag.k", st.floats(-10.0, -1e-6)),
    (lambda v: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=v), "Plane.stiffness", st.floats(-10.0, -1e-6)),
    (lambda v: jp.Sphere(jnp.zeros(2), v), "Sphere.radius", st.floats(-10.0, 0.0)),
    (lambda v: jp.Box(jnp.zeros(2), jnp.array([v, 1.0])), "Box.half_extents", st.floats(-10.0, 0.0)),
    (lambda v: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=v), "Plane.restitution", st.floats(1.01, 10.0)),
    (lambda v: jp.Gravity(jnp.zeros(int(v))), "Gravity.g", st.sampled_from([0.0, 4.0, 5.0])),
    (lambda v: jp.Distance(v), "Distance.r", st.floats(-10.0, -1e-6)),
    (lambda v: jp.Constraint(jp.Coincidence(), jnp.array([0, 1]), v), "Constraint.stiffness", st.floats(-10.0, -1e-6)),
]


@pytest.mark.parametrize("build, field, values", BAD_INPUTS, ids=[b[1] for b in BAD_INPUTS])
def test_random_bad_input_raises_a_value_error_naming_the_field(build, field, values):
    @SETTINGS
    @given(values)
    def check(value):
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            build(value)

    check()


@SETTINGS
@given(st.integers(-4, 8), st.sampled_from(["springs", "constraint", "mouse", "pinned"]))
def test_random_particle_indices_out_of_range_raise_a_value_error(index, where):
    n = 3
    if 0 <= index < n:
        return  # in range: nothing to refuse
    p = jp.Particles(jnp.zeros((n, 2)))
    build = {
        "springs": lambda: jp.System([jp.Springs(jnp.array([[0, index]]), 1.0)]).force(p),
        "constraint": lambda: jp.System([jp.Constraint(jp.Coincidence(), jnp.array([index, 0]), 1.0)]).force(p),
        "mouse": lambda: jp.System([jp.MouseSpring(2, index=index)]).force(p),
        "pinned": lambda: jp.Particles(jnp.zeros((n, 2)), pinned=[index]),
    }[where]
    with pytest.raises(ValueError, match="indices must lie|index"):
        build()
