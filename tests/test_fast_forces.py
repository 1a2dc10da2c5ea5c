"""The fast force paths stay derived: every force equals -grad of the total energy."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import lecture_spring_forces, value_and_derivative


def _state(p, key, scale=0.05):
    kx, kv = jax.random.split(key)
    return jp.Particles(p.x + scale * jax.random.normal(kx, p.x.shape), jax.random.normal(kv, p.x.shape), p.m, p.pinned)


def _without_tables(springs):
    """The same springs without their incidence tables: the segment-sum (scatter) path."""
    return eqx.tree_at(lambda s: s.incidence, springs, None, is_leaf=lambda v: v is None)


def _jit(transform):
    """`transform` (jax.jacrev, jax.jacfwd) with the derivative jitted: one compilation instead
    of op-by-op dispatch of every pair kernel's operations."""
    return lambda *args, **kwargs: jax.jit(transform(*args, **kwargs))


def _in_x_and_v(transform, force, q):
    """The Jacobians of `force(x, v)` in x and in v at the state `q`, one compiled program."""
    return _jit(transform)(force, argnums=(0, 1))(q.x, q.v)


class _ReverseMode:
    """A system's forces as `simulate` prepares them for a reverse-only adjoint and an explicit
    solver: pair and grid forces with their hand-organised reverse rules."""

    def __init__(self, system):
        self.field = system.prepare(jp.SymplecticEuler(), diffrax.RecursiveCheckpointAdjoint())
        assert self.field.reverse_mode

    def force(self, p):
        return _field_force(self.field, p.x, p.v, p.m, jnp.zeros((), p.x.dtype))


@eqx.filter_jit
def _field_force(field, x, v, m, t):
    # Compiled as one program (called eagerly, every operation of every kernel would compile
    # on its own); inlined under a test's jit.
    return field.force(x, v, m, t)


_reverse_mode = _ReverseMode


@eqx.filter_jit
def _energy_forces(system, p):
    """-dU/dx - dD/dv from the totals the forces declare, with one global jax.grad each
    (compiled as one program)."""
    potential = lambda x: sum(f.potential_energy(x, p.m, 0.0) for f in system.forces + system.colliders if isinstance(f, jp.AbstractPotential))
    dissipation = lambda v: sum(f.dissipation(p.x, v, p.m, 0.0) for f in system.forces + system.colliders if isinstance(f, jp.AbstractDissipation))
    return -jax.grad(potential)(p.x) - jax.grad(dissipation)(p.v)


def test_pair_path_equals_minus_grad_of_the_total_energy(x64):
    # A cloth with structural, shear and bend springs, per-spring stiffness, damping, gravity,
    # drag and a soft sphere: the system's force (pair path for the springs) against the
    # global gradient of the declared energy and dissipation, and against Witkin's law.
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
    np.testing.assert_allclose(_jit(jax.jacfwd)(fast)(theta), _jit(jax.jacfwd)(reference)(theta), rtol=1e-11)
    # and with respect to the state: the force Jacobians d f / d x and d f / d v (the damping
    # force depends on x through the spring direction)
    state_force = lambda x, v: system.force(jp.Particles(x, v, q.m, q.pinned))
    state_reference = lambda x, v: _energy_forces(system, jp.Particles(x, v, q.m, q.pinned))
    expected = _in_x_and_v(jax.jacfwd, state_reference, q)
    for got in (_in_x_and_v(jax.jacfwd, state_force, q), _in_x_and_v(jax.jacrev, state_force, q)):
        for a, b in zip(got, expected):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9)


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


def test_reverse_mode_pair_rule_equals_jax_derivatives_of_the_pair_path(x64):
    # simulate gives pair forces a hand-organised reverse-mode rule (gather the cotangent at the
    # ends, jax.vjp of each pair's own gradient, scatter): its Jacobians in x, v and the
    # parameters, and its second derivatives, equal forward-mode derivatives of the plain path.
    p, system = jp.scenes.cloth(nx=4, ny=4, shear=True, bend=True)
    q = _state(p, jax.random.key(5))
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
    build = lambda theta: eqx.tree_at(where, system, tuple(theta))
    reverse = _reverse_mode
    theta = jnp.array([300.0, 0.7])
    plain = lambda theta: build(theta).force(q)
    fast = lambda theta: reverse(build(theta)).force(q)
    np.testing.assert_allclose(fast(theta), plain(theta), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(_jit(jax.jacrev)(fast)(theta), _jit(jax.jacfwd)(plain)(theta), rtol=1e-11, atol=1e-12)
    loss = lambda f: lambda theta: jnp.sum(jnp.sin(f(theta)))
    np.testing.assert_allclose(_jit(jax.jacrev)(jax.grad(loss(fast)))(theta), _jit(jax.jacfwd)(_jit(jax.jacfwd)(loss(plain)))(theta), rtol=1e-10)
    # In x and v, with the springs' incidence tables (one pass adds both cotangents back) and
    # without them (segment sums).
    no_tables = eqx.tree_at(lambda s: s.forces[1], system, _without_tables(system.forces[1]))
    state = lambda s: lambda x, v: s.force(jp.Particles(x, v, q.m, q.pinned))
    expected = _in_x_and_v(jax.jacfwd, state(system), q)
    for s in (system, no_tables):
        for a, b in zip(_in_x_and_v(jax.jacrev, state(reverse(s)), q), expected):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9)


def test_per_spring_parameters_are_taken_per_pair_on_every_path(x64):
    # Springs with tables evaluate each pair's terms one pair at a time (vmap over the pairs):
    # per-spring stiffness, damping and rest length must follow their own spring, in the force
    # and in the reverse rule's parameter cotangents; against the same springs without tables
    # (segment sums over the whole (S, d) arrays) and the global -grad of the energy; the
    # reverse rule is checked with and without tables (its two ways of adding cotangents back).
    p, system = jp.scenes.cloth(nx=4, ny=3, shear=True, bend=True)
    springs = system.forces[1]
    s = springs.pairs.shape[0]
    rng = np.random.default_rng(3)
    theta = tuple(jnp.asarray(rng.uniform(lo, hi, s)) for lo, hi in ((20.0, 80.0), (0.1, 0.9), (0.05, 0.4)))
    q = _state(p, jax.random.key(8))
    where = lambda g: (g.stiffness, g.damping, g.rest_length)

    def force(theta, tables=True, reverse=False):
        g = eqx.tree_at(where, springs, theta)
        system = jp.System([g if tables else _without_tables(g)])
        return (_reverse_mode(system) if reverse else system).force(q)

    reference = _energy_forces(jp.System([eqx.tree_at(where, springs, theta)]), q)
    np.testing.assert_allclose(force(theta), reference, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(force(theta, tables=False), reference, rtol=1e-12, atol=1e-12)
    expected = _jit(jax.jacfwd)(lambda th: force(th, tables=False))(theta)
    reverse_rules = (_jit(jax.jacrev)(lambda th: force(th, reverse=True))(theta), _jit(jax.jacrev)(lambda th: force(th, tables=False, reverse=True))(theta))
    for got in reverse_rules + (_jit(jax.jacrev)(force)(theta),):
        for a, b in zip(got, expected):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)


def test_reverse_mode_pair_rule_through_simulate_matches_forward_mode_and_differences(x64):
    # The default adjoint (which uses the rule) against diffrax.ForwardMode (which cannot) and
    # central differences, for stiffness and damping of a damped, falling cloth.
    p, system = jp.scenes.cloth(nx=4, ny=4, size=1.0, mass=0.1, stiffness=50.0, damping=0.5, shear=True, bend=True, drag=0.01)
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)

    def loss(theta, adjoint=None):
        s = eqx.tree_at(where, system, tuple(theta))
        return jnp.sum(jp.simulate(s, p, t1=0.2, dt=1e-3, adjoint=adjoint).x[-1] ** 2)

    theta = jnp.array([50.0, 0.5])
    both = value_and_derivative(loss)
    reverse = both(theta)[1]
    forward = _jit(jax.jacfwd)(lambda th: loss(th, diffrax.ForwardMode()))(theta)
    np.testing.assert_allclose(reverse, forward, rtol=1e-10)
    # a checkpoint at each of the 200 steps (simulate raises it to the step budget: the fast path)
    every_step = jax.jit(jax.grad(lambda th: loss(th, diffrax.RecursiveCheckpointAdjoint(checkpoints=200))))(theta)
    np.testing.assert_allclose(every_step, forward, rtol=1e-10)
    h = jnp.array([1e-4, 1e-6])
    fd = [(both(theta.at[k].add(h[k]))[0] - both(theta.at[k].add(-h[k]))[0]) / (2 * h[k]) for k in range(2)]
    np.testing.assert_allclose(reverse, fd, rtol=1e-6)


def test_reverse_mode_pair_rule_is_finite_for_coincident_particles():
    x = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    v = jnp.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    springs = jp.Springs(jnp.array([[0, 1], [1, 0], [1, 2]]), 10.0, 0.5, jnp.array([0.0, 0.5, 1.0]))
    system = _reverse_mode(jp.System([springs]))
    gx, gv = jax.grad(lambda x, v: jnp.sum(system.force(jp.Particles(x, v)) ** 2), argnums=(0, 1))(x, v)
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gv))


# -- the grid-stencil path ---------------------------------------------------------------------


def test_grid_path_equals_minus_grad_of_the_total_energy_and_the_pair_path(x64):
    # A cloth declared as a grid (GridSprings) with per-family stiffness (one family given per
    # spring), damping, gravity, drag and a sphere: the system's force against the global
    # gradient of the declared energy and dissipation, and against the same springs as pairs.
    p, system = jp.scenes.cloth(nx=7, ny=6, shear=True, bend=True, drag=0.1, layout="grid")
    grid = system.forces[1]
    assert isinstance(grid, jp.GridSprings) and grid.shape == (6, 7)
    ks = [50.0 + k for k in range(len(grid.offsets))]
    ks[2] = 40.0 + jnp.arange(5 * 6.0).reshape(5, 6)  # the first shear family, per spring
    grid = jp.GridSprings(grid.shape, grid.offsets, ks, 0.3, grid.rest_length)
    sphere = jp.Sphere(jnp.array([0.5, 0.0, -0.5]), 0.3, stiffness=1e3, damping=1.0)
    system = jp.System([system.forces[0], grid, system.forces[2]], colliders=[sphere])
    q = _state(p, jax.random.key(3))
    np.testing.assert_allclose(system.force(q), _energy_forces(system, q), rtol=1e-12, atol=1e-12)
    as_pairs = jp.System([system.forces[0], grid.to_springs(), system.forces[2]], colliders=[sphere])
    np.testing.assert_allclose(system.force(q), as_pairs.force(q), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(system.potential_energy(q), as_pairs.potential_energy(q), rtol=1e-13)
    np.testing.assert_allclose(system.dissipation(q), as_pairs.dissipation(q), rtol=1e-13)
    springs = grid.to_springs()
    lecture = lecture_spring_forces(q.x, q.v, springs.pairs, springs.stiffness, springs.damping, springs.rest_length)
    np.testing.assert_allclose(jp.System([grid]).force(q), lecture, rtol=1e-10, atol=1e-10)


def test_grid_path_on_one_and_three_dimensional_grids_equals_minus_grad_and_the_pair_path(x64):
    # The grid path lays a grid out with its first axis outermost: check it on a 1-D chain of
    # planar particles (per-spring rest lengths, two families) and on a 3-D lattice, forward and
    # through the reverse rule.
    x = jnp.stack([jnp.linspace(0.0, 1.0, 6), 0.1 * jnp.sin(jnp.arange(6.0))], axis=1)
    chain = jp.GridSprings((6,), [(1,), (2,)], [30.0, 20.0], 0.4, [0.1 + 0.01 * jnp.arange(5.0), 0.3])
    p, lattice = jp.scenes.lattice(nx=2, ny=3, nz=4, layout="grid")
    cases = [(jp.System([chain]), jp.Particles(x, jnp.cos(x))), (lattice, _state(p, jax.random.key(8), scale=0.02))]
    for system, q in cases:
        grid = next(f for f in system.forces if isinstance(f, jp.GridSprings))
        expected = _energy_forces(system, q)
        np.testing.assert_allclose(system.force(q), expected, rtol=1e-12, atol=1e-12)
        as_pairs = jp.System([grid.to_springs() if f is grid else f for f in system.forces])
        np.testing.assert_allclose(system.force(q), as_pairs.force(q), rtol=1e-12, atol=1e-12)
        state = lambda s: lambda x: s.force(jp.Particles(x, q.v, q.m, q.pinned))
        np.testing.assert_allclose(_jit(jax.jacrev)(state(_reverse_mode(system)))(q.x), _jit(jax.jacfwd)(state(system))(q.x), rtol=1e-10, atol=1e-9)


def test_grid_scenes_have_the_same_springs_as_the_pair_scenes():
    for build, kw in ((jp.scenes.cloth, dict(nx=6, ny=4, shear=True, bend=True)), (jp.scenes.lattice, dict(nx=3, ny=4, nz=5))):
        _, pairs = build(**kw)
        _, grid = build(**kw, layout="grid")
        springs = grid.forces[1].to_springs()
        key = lambda pr: set(map(tuple, np.sort(np.asarray(pr), axis=1)))
        assert key(springs.pairs) == key(pairs.forces[1].pairs)
        np.testing.assert_array_equal(springs.pairs, pairs.forces[1].pairs)  # the same order, too
        np.testing.assert_allclose(springs.rest_length, pairs.forces[1].rest_length, rtol=1e-6)


def test_grid_path_gradients_match_the_global_gradient_path(x64):
    p, system = jp.scenes.lattice(nx=2, ny=3, nz=3, layout="grid")
    q = _state(p, jax.random.key(4), scale=0.02)
    g = system.forces[1]
    build = lambda theta: jp.System([system.forces[0], jp.GridSprings(g.shape, g.offsets, theta[0], theta[1], g.rest_length)])

    theta = jnp.array([300.0, 0.7])
    fast = lambda theta: jnp.sum(build(theta).force(q) ** 2)
    reference = lambda theta: jnp.sum(_energy_forces(build(theta), q) ** 2)
    jit = lambda d, f, *a: jax.jit(d(f, *a))  # compiled: op-by-op Jacobians of 13 offsets are slow
    np.testing.assert_allclose(jit(jax.grad, fast)(theta), jit(jax.grad, reference)(theta), rtol=1e-11)
    np.testing.assert_allclose(jit(jax.jacfwd, fast)(theta), jit(jax.jacfwd, reference)(theta), rtol=1e-11)
    state_force = lambda x, v: system.force(jp.Particles(x, v, q.m, q.pinned))
    state_reference = lambda x, v: _energy_forces(system, jp.Particles(x, v, q.m, q.pinned))
    expected = _in_x_and_v(jax.jacfwd, state_reference, q)
    for got in (_in_x_and_v(jax.jacfwd, state_force, q), _in_x_and_v(jax.jacrev, state_force, q)):
        for a, b in zip(got, expected):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9)


def test_reverse_mode_grid_rule_equals_jax_derivatives_of_the_grid_path(x64):
    # The grid path's hand-organised reverse-mode rule (used by simulate): Jacobians in x, v and
    # the parameters, and second derivatives, equal forward-mode derivatives of the plain path.
    p, system = jp.scenes.cloth(nx=4, ny=3, shear=True, bend=True, drag=0.1, layout="grid")
    q = _state(p, jax.random.key(6))
    g = system.forces[1]
    build = lambda theta: jp.System([system.forces[0], jp.GridSprings(g.shape, g.offsets, theta[0], theta[1], g.rest_length), system.forces[2]])
    theta = jnp.array([300.0, 0.7])
    plain = lambda theta: build(theta).force(q)
    fast = lambda theta: _reverse_mode(build(theta)).force(q)
    np.testing.assert_allclose(fast(theta), plain(theta), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(_jit(jax.jacrev)(fast)(theta), _jit(jax.jacfwd)(plain)(theta), rtol=1e-11, atol=1e-12)
    loss = lambda f: lambda theta: jnp.sum(jnp.sin(f(theta)))
    np.testing.assert_allclose(jax.jit(_jit(jax.jacrev)(jax.grad(loss(fast))))(theta), jax.jit(_jit(jax.jacfwd)(_jit(jax.jacfwd)(loss(plain))))(theta), rtol=1e-10)
    state = lambda s: lambda x, v: s.force(jp.Particles(x, v, q.m, q.pinned))
    for a, b in zip(_in_x_and_v(jax.jacrev, state(_reverse_mode(system)), q), _in_x_and_v(jax.jacfwd, state(system), q)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9)


def test_grid_path_is_finite_for_coincident_nodes():
    # A 1x3 grid whose first two nodes coincide: zero-length springs (rest 0) and a collapsed
    # spring of rest length 0.5; forces and their gradients stay finite.
    x = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    v = jnp.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    springs = jp.GridSprings((1, 3), [(0, 1), (0, 2)], 10.0, 0.5, [jnp.array([[0.5, 1.0]]), 0.0])
    system = jp.System([springs])
    assert np.all(np.isfinite(system.force(jp.Particles(x, v))))
    for s in (system, _reverse_mode(system)):
        g = jax.jit(jax.grad(lambda x: jnp.sum(s.force(jp.Particles(x, v)) ** 2)))(x)
        assert np.all(np.isfinite(g))


def test_grid_springs_reject_bad_input():
    import pytest

    with pytest.raises(ValueError, match="GridSprings.offsets\\[0\\]"):
        jp.GridSprings((3, 3), [(0, 0)], 1.0)
    with pytest.raises(ValueError, match="GridSprings.offsets\\[1\\]"):
        jp.GridSprings((3, 3), [(0, 1), (1,)], 1.0)
    with pytest.raises(ValueError, match="reaches past"):
        jp.GridSprings((3, 3), [(0, 3)], 1.0)
    with pytest.raises(ValueError, match="GridSprings.stiffness\\[0\\].*region shape \\(3, 2\\)"):
        jp.GridSprings((3, 3), [(0, 1)], [jnp.ones((3, 3))])
    with pytest.raises(ValueError, match="GridSprings.damping"):
        jp.GridSprings((3, 3), [(0, 1)], 1.0, damping=-1.0)
    with pytest.raises(ValueError, match="GridSprings.shape.*9 particles, got 8"):
        jp.System([jp.GridSprings((3, 3), [(0, 1)], 1.0)]).force(jp.Particles(jnp.zeros((8, 2))))
    with pytest.raises(ValueError, match="layout"):
        jp.scenes.cloth(layout="csr")


def test_incidence_gather_equals_the_scatter_it_replaces(x64):
    # Springs built from concrete pairs gather each particle's springs (PairIncidence) instead
    # of scattering: the sums must equal segment sums over the pairs, for particles with many,
    # one or no springs, repeated pairs, and more particles than the pairs mention.
    rng = np.random.default_rng(0)
    pairs = np.concatenate([rng.integers(0, 9, size=(40, 2)), [[3, 3], [0, 8], [0, 8]]])
    n = 12
    a = jnp.asarray(rng.normal(size=(pairs.shape[0], 3)))
    incidence = jp.numerics.PairIncidence.build(pairs)
    expected = jax.ops.segment_sum(a, pairs[:, 1], n) - jax.ops.segment_sum(a, pairs[:, 0], n)
    np.testing.assert_allclose(incidence.accumulate(a, n), expected, rtol=1e-14, atol=1e-14)
    # The same per-pair values given components-first, as a (d, S) array or as d rows (S,).
    np.testing.assert_allclose(incidence.accumulate_by_component(a.T, n), expected, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(incidence.accumulate_by_component(list(a.T), n), expected, rtol=1e-14, atol=1e-14)
    # The whole force, and its Jacobians, against the same springs without the tables.
    springs = jp.Springs(pairs, stiffness=jnp.asarray(rng.uniform(1, 2, pairs.shape[0])), damping=0.3, rest_length=0.1)
    assert springs.incidence is not None
    scattered = _without_tables(springs)
    q = jp.Particles(jnp.asarray(rng.normal(size=(n, 3))), jnp.asarray(rng.normal(size=(n, 3))), jnp.ones(n))
    force = lambda s, x, v: jp.System([s]).force(jp.Particles(x, v, q.m))
    np.testing.assert_allclose(force(springs, q.x, q.v), force(scattered, q.x, q.v), rtol=1e-13, atol=1e-13)
    for argnums in (1, 2):
        np.testing.assert_allclose(_jit(jax.jacrev)(force, argnums)(springs, q.x, q.v), _jit(jax.jacfwd)(force, argnums)(scattered, q.x, q.v), rtol=1e-12, atol=1e-12)
    # Pairs known only at run time (traced) have no tables and keep the scatter.
    seen = []
    jax.jit(lambda p: seen.append(jp.Springs(p, 1.0).incidence) or p)(pairs)
    assert seen == [None]


def test_springs_refuse_pairs_replaced_after_construction():
    p, system = jp.scenes.rope(n=6)
    (springs,) = [f for f in system.forces if isinstance(f, jp.Springs)]
    moved = eqx.tree_at(lambda s: s.pairs, springs, springs.pairs[::-1])
    with pytest.raises(ValueError, match="Springs.incidence"):
        jp.System([moved]).force(p)
    with pytest.raises(ValueError, match="Springs.incidence"):
        jp.simulate(jp.System([moved]), p, t1=0.01, dt=1e-3)
