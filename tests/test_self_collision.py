"""Self-collision of triangle meshes (`jp.SelfCollision`): its distances against brute force,
its candidates against every non-adjacent pair, the rest height of a triangle resting on
another against its closed form (explicit and implicit steps, and the gradient of that height
in the stiffness), a strip piling onto the floor that never passes through itself, and the
gradient of a drape held up by self-collision against finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import step_derivatives
from problems import nearest_non_adjacent
from jaxparticles._forces.self_collision import mesh_edges, point_triangle_distance, segment_distance


def _brute_point_triangle(p, a, b, c, n=300):
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    inside = u + v <= 1
    q = a + u[inside, None] * (b - a) + v[inside, None] * (c - a)
    return np.min(np.linalg.norm(q - p, axis=1))


def _brute_segments(a, b, c, d, n=1200):
    s = np.linspace(0, 1, n)
    return np.min(np.linalg.norm((a + s[:, None] * (b - a))[:, None] - (c + s[:, None] * (d - c))[None], axis=-1))


def test_distances_match_brute_force_and_stay_finite_where_degenerate(x64):
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, a, b, c, d = rng.normal(size=(5, 3))
        # (the brute force's grids resolve the distance to about 1e-5 of these unit sizes)
        assert abs(float(point_triangle_distance(p, a, b, c)) - _brute_point_triangle(p, a, b, c)) < 5e-5
        assert abs(float(segment_distance(a, b, c, d)) - _brute_segments(a, b, c, d)) < 5e-5
    z, ex, ey = jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.1, 0.0])
    cases = [jax.grad(lambda p: point_triangle_distance(p, z, z, z))(z),  # a collapsed triangle, on it
             jax.grad(lambda p: point_triangle_distance(p, z, ex, ey))(0.3 * ex + 0.2 * ey),  # on the triangle
             jax.grad(lambda a: segment_distance(a, a, a, a))(z),  # coincident points
             jax.grad(lambda a: segment_distance(a, a + ex, a + ey, a + ex + ey))(z)]  # parallel
    assert all(np.all(np.isfinite(np.asarray(g))) for g in cases)
    assert abs(float(segment_distance(z, ex, ey, ex + ey)) - 0.1) < 1e-12


def _sheet(n=5, size=0.4):
    """A crumpled `n x n` triangle sheet: random heights on a grid, so layers come near."""
    p, s = jp.scenes.cloth_mesh(n, n, size=size)
    tri = np.asarray(s.forces[1].indices)
    rng = np.random.default_rng(1)
    x = np.asarray(p.x, np.float64)
    x = x + rng.normal(scale=0.03, size=x.shape)
    return x, tri


def test_distance_derivatives_between_millimetre_elements_in_float32_are_float64s():
    # Triangles and segments of about 3 mm (points up to 2 mm from them; segment pairs at 1 to
    # 0.03 rad): the derivatives an implicit step and its gradient take of each distance (its
    # gradient, Hessian product and the gradient of v.H v) divide by powers of the squared
    # normal and of |d1|^2 |d2|^2 - (d1.d2)^2 up to the fourth, ~1e-40 in square metres here.
    # Computed in the elements' own length units, in float32 they are float64's at the same
    # positions, to float32's precision, and finite.
    rng = np.random.default_rng(0)
    scale = 3e-3
    tri = rng.normal(size=(12, 3, 3)) * scale * np.array([1.0, 1.0, 0.2])
    pts = tri.mean(axis=1) + rng.normal(size=(12, 3)) * scale * np.array([0.7, 0.7, 0.3])
    segments = []
    for angle in (1.0, 0.3, 0.1, 0.03):
        for _ in range(3):
            a, d1, side, offset = rng.normal(size=(4, 3))
            d1 /= np.linalg.norm(d1)
            perp = np.cross(d1, side) / np.linalg.norm(np.cross(d1, side))
            d2 = np.cos(angle) * d1 + np.sin(angle) * perp
            c = scale * (a + 0.5 * offset)
            segments.append([scale * a, scale * (a + d1), c, c + scale * d2])
    cases = {"point-triangle": (np.concatenate([pts[:, None], tri], axis=1), point_triangle_distance),
             "segments": (np.asarray(segments), segment_distance)}
    for name, (z, distance) in cases.items():
        v = rng.normal(size=z.shape)

        @jax.jit
        @jax.vmap
        def derivatives(z, v):
            return step_derivatives(lambda z: distance(*z), z, v)

        single = derivatives(jnp.asarray(z, jnp.float32), jnp.asarray(v, jnp.float32))
        with jax.enable_x64(True):
            double = [np.asarray(d) for d in derivatives(jnp.asarray(z), jnp.asarray(v))]
        for order, a, b, rtol in zip(("gradient", "Hessian product", "third"), single, double, (1e-5, 1e-4, 1e-3)):
            a, b = np.asarray(a).reshape(len(z), -1), b.reshape(len(z), -1)
            assert np.all(np.isfinite(a)), (name, order)
            largest = np.max(np.abs(b), axis=1, keepdims=True)
            assert np.all(np.abs(a - b) <= rtol * largest), (name, order, np.max(np.abs(a - b) / largest))


def test_the_energy_is_the_sum_over_every_non_adjacent_pair_within_the_thickness(x64):
    # The candidates from the neighbour list (triangles and edges listed under their first
    # vertex) against brute force over every vertex-triangle and edge-edge pair that shares no
    # vertex: each pair counted once, none missed, adjacent ones left out. Folded onto itself
    # by a reflection, the sheet has many pairs within the thickness.
    x, tri = _sheet()
    x[:, 2] = np.abs(x[:, 0] - 0.2) * 0.3 + x[:, 2]
    fold = x[:, 0] > 0.2
    x[fold, 0] = 0.4 - x[fold, 0]  # the right half folded over the left, 1-3 cm apart
    x[fold, 2] += 0.02
    h, k = 0.05, 7.0
    nl = jp.self_collision_neighbors(x, tri, h)
    collision = jp.SelfCollision(tri, nl, h, k)
    got = float(jax.jit(lambda y: collision.potential_energy(y, None, 0.0))(jnp.asarray(x)))
    edges = mesh_edges(tri)
    expected, pairs = 0.0, 0
    for p in range(len(x)):
        for t in tri:
            if p not in t:
                d = _point_triangle(x, p, t)
                expected += 0.5 * k * max(h - d, 0.0) ** 2
                pairs += d < h
    for i, e in enumerate(edges):
        for f in edges[i + 1:]:
            if not set(e) & set(f):
                d = float(_segment_distance(*(jnp.asarray(x[q]) for q in (*e, *f))))
                expected += 0.5 * k * max(h - d, 0.0) ** 2
                pairs += d < h
    assert pairs > 50
    np.testing.assert_allclose(got, expected, rtol=1e-10)
    # Flat and at rest, nothing within the thickness: no energy, no force.
    q, s = jp.scenes.cloth_mesh(5, 5, size=0.4)  # spacing 0.1 m: 0.071 m to the nearest non-adjacent edge
    flat, ftri = np.asarray(q.x, np.float64), np.asarray(s.forces[1].indices)
    rest = jp.SelfCollision(ftri, jp.self_collision_neighbors(flat, ftri, 0.05), 0.05, k)
    assert float(jax.jit(lambda y: rest.potential_energy(y, None, 0.0))(jnp.asarray(flat))) == 0.0


# (Jitted: one program for the brute-force loops, not one per operation.)
_point_triangle_distance, _segment_distance = jax.jit(point_triangle_distance), jax.jit(segment_distance)


def _point_triangle(x, p, t):
    return float(_point_triangle_distance(*(jnp.asarray(x[q]) for q in (p, *t))))


def _resting_triangles(k, m):
    """A large pinned triangle in z = 0 and a small one 2 cm above its interior (its vertices
    at least 5 cm inside every edge, so only its three vertices meet the large triangle within
    the 1 cm thickness), vertex masses `m`, under gravity with drag."""
    x = np.array([[-1.0, -1.0, 0.0], [1.5, -1.0, 0.0], [-1.0, 1.5, 0.0],
                  [0.0, 0.0, 0.02], [0.1, 0.0, 0.02], [0.0, 0.1, 0.02]])
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    nl = jp.neighbor_list(x, 10.0)  # every pair
    masses = jnp.array([1.0, 1.0, 1.0, m, m, m])
    p = jp.Particles(jnp.asarray(x), m=masses, pinned=jnp.array([True, True, True, False, False, False]))
    system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -9.81])), jp.Drag(0.4),
                        jp.SelfCollision(tri, nl, 0.01, k)])
    return p, system


@pytest.mark.parametrize("solver,dt", [(jp.SymplecticEuler(), 1e-3), (jp.ImplicitEuler(), 1 / 60)])
def test_a_triangle_rests_where_the_repulsion_carries_its_weight(x64, solver, dt):
    # Each of the small triangle's vertices rests where the repulsion k (h - d) equals its
    # weight m g: d = h - m g / k above the large triangle, in explicit and implicit steps.
    # And the gradient of that height in k through the implicit steps is m g / k^2.
    k, m, h = 100.0, 0.01, 0.01
    p, system = _resting_triangles(k, m)

    def end(k):  # the first small-triangle vertex's height, with all final positions as aux
        x = jp.simulate(eqx.tree_at(lambda s: s.forces[2].stiffness, system, k), p, 3.0, dt, solver=solver).x[-1]
        return x[3, 2], x

    if isinstance(solver, jp.ImplicitEuler):  # (one program for the motion and its gradient)
        (_, final), grad = jax.jit(jax.value_and_grad(end, has_aux=True))(jnp.asarray(k))
        np.testing.assert_allclose(float(grad), m * 9.81 / k**2, rtol=1e-3)
    else:
        final = jax.jit(end)(jnp.asarray(k))[1]
    np.testing.assert_allclose(np.asarray(final[3:, 2]), h - m * 9.81 / k, rtol=1e-4)


def _strip(stiffness, nx=4, ny=16, size=0.45, thickness=0.02):
    """A 4 x 16 triangle strip held nearly upright (tilted 14 degrees), its foot 3 cm above the
    floor, to fall and pile onto itself; its self-collision's stiffness `stiffness` (N/m), 0 for
    none (with no energy, force or Hessian: the same motion as no `SelfCollision`)."""
    h = size / (ny - 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    i, j = i.ravel(), j.ravel()
    uv = np.stack([i * h, j * h], 1)
    verts = np.stack([i * h, 0.25 * j * h, 0.03 + 0.97 * j * h], 1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tri = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    p, s = jp.scenes.cloth_mesh(vertices=verts, triangles=tri, uv=uv, mass=0.1, bend=1e-4, stretch=(300.0, 300.0),
                                shear=30.0)
    forces = list(s.forces) + [jp.SelfCollision(tri, jp.neighbor_list(p.x, 10.0), thickness, stiffness)]
    return p, jp.System(forces, colliders=[jp.Plane(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))]), tri


def test_a_strip_piling_on_the_floor_never_passes_through_itself():
    # The strip falls onto the floor and folds onto itself (1 s, backward Euler at 4 ms, float32;
    # its fastest vertex moves under 1 cm a step, half the thickness).
    # With self-collision no vertex comes nearer than half the thickness to a triangle it is
    # not part of, at any saved frame; without (stiffness 0), layers pass through each other
    # (distance 0). (The stiffness is an argument of one compiled program for both runs.)
    ts = jnp.linspace(0.0, 1.0, 21)[1:]
    p, system, tri = _strip(1e3)
    run = eqx.filter_jit(lambda system: jp.simulate(system, p, 1.0, 0.004, solver=jp.ImplicitEuler(), saveat=ts).x)
    nearest = {}
    for stiffness in (1e3, 0.0):
        xs = run(eqx.tree_at(lambda s: s.forces[-1].stiffness, system, jnp.asarray(stiffness, jnp.float32)))
        nearest[stiffness] = [nearest_non_adjacent(np.asarray(x), tri) for x in xs]
        if stiffness:
            assert float(jnp.max(xs[-1][:, 2])) < 0.1  # it has fallen and piled up
    assert min(nearest[1e3]) > 0.5 * 0.02, nearest[1e3]
    assert min(nearest[0.0]) < 0.002, nearest[0.0]


def _grid(n, size, z):
    """An `n x n` grid (`cloth_mesh`'s) of side `size` (m), centred on the z axis at height `z`,
    and its triangles."""
    p, system = jp.scenes.cloth_mesh(n, n, size=size, height=z)
    return np.asarray(p.x, float) - np.array([size / 2, size / 2, 0.0]), np.asarray(system.forces[1].indices)


def test_a_drape_held_up_by_self_collision_has_the_finite_difference_gradient_in_bending(x64):
    # A 5 x 5 sheet (20 cm) dropped from 1.5 cm onto a pinned 3 x 3 patch (8 cm) of the same
    # mesh: only self-collision (1 cm, 100 N/m) holds it up, and its overhang droops against its
    # bending stiffness. After 0.5 s of backward-Euler steps at 1/60 s the repulsion is acting
    # (pairs within the thickness) and the sheet rests on the patch; the gradient of its mean
    # height with respect to the bending stiffness (through the implicit steps' solves and the
    # self-collision's energy and Hessian) equals central differences.
    import diffrax

    top, top_tri = _grid(5, 0.2, 0.015)
    patch, patch_tri = _grid(3, 0.08, 0.0)
    x, tri = np.concatenate([top, patch]), np.concatenate([top_tri, patch_tri + 25])
    p, cloth = jp.scenes.cloth_mesh(vertices=x, triangles=tri, uv=x[:, :2], mass=0.06, bend=1e-4,
                                    stretch=(50.0, 50.0), shear=5.0, pinned=np.arange(25, 34))
    collision = jp.SelfCollision(tri, jp.neighbor_list(p.x, 10.0), 0.01, 100.0)
    system = jp.System(list(cloth.forces) + [collision])
    solver = jp.ImplicitEuler(rtol=1e-12, atol=1e-12, max_cg_steps=2000)

    def loss(k):  # the mean height, with the end's repulsion energy and lowest height as aux
        end = jp.simulate(eqx.tree_at(lambda s: s.forces[4].stiffness, system, k), p, t1=0.5, dt=1 / 60,
                          solver=solver, adjoint=diffrax.ForwardMode()).x[-1]
        return jnp.mean(end[:25, 2]), (collision.potential_energy(end, p.m, 0.0), jnp.min(end[:25, 2]))

    # One program for the value, its derivative (forward mode: one parameter; reverse mode through
    # self-collision is the resting-triangle test's) and the differences' values.
    both = jax.jit(lambda k: jax.jvp(loss, (k,), (jnp.ones_like(k),), has_aux=True))
    k = jnp.asarray(1e-4)
    _, grad, (energy, lowest) = both(k)
    assert float(energy) > 0  # self-collision is acting
    assert float(lowest) > -0.1  # held up: falling freely it would be 1.2 m down
    fd = (float(both(k * (1 + 1e-5))[0]) - float(both(k * (1 - 1e-5))[0])) / (2e-5 * float(k))
    grad = float(grad)
    assert abs(grad) > 1.0  # m per J: the bending stiffness matters to the drape
    assert grad == pytest.approx(fd, rel=1e-6)


def test_bad_self_collision_input_is_a_value_error():
    x, tri = _sheet()
    nl = jp.self_collision_neighbors(x, tri, 0.05)
    with pytest.raises(ValueError, match="thickness"):
        jp.SelfCollision(tri, nl, 0.0, 1.0)
    with pytest.raises(ValueError, match="thickness"):
        jp.SelfCollision(tri, nl, -0.01, 1.0)
    with pytest.raises(ValueError, match="cutoff"):
        jp.SelfCollision(tri, jp.neighbor_list(x, 0.05), 0.05, 1.0)
    with pytest.raises(ValueError, match="triangles"):
        jp.SelfCollision(tri + 100, nl, 0.05, 1.0)
    with pytest.raises(ValueError, match="hessian_mode"):
        jp.SelfCollision(tri, nl, 0.05, 1.0, hessian_mode="exact")


def test_cloth_mesh_checks_its_thickness_against_the_rest_shape():
    # A 6 x 6 grid of spacing 0.2 m: its nearest non-adjacent elements at rest are a vertex and
    # the diagonal edge of a neighbouring cell, 0.2 / sqrt(2) = 0.141 m apart.
    p, system = jp.scenes.cloth_mesh(6, 6, size=1.0, thickness=0.1, self_collision=50.0)
    assert isinstance(system.forces[-1], jp.SelfCollision)
    assert float(jax.jit(lambda x: system.forces[-1].potential_energy(x, p.m, 0.0))(p.x)) == 0.0  # (one program)
    with pytest.raises(ValueError, match="thickness.*0.141"):
        jp.scenes.cloth_mesh(6, 6, size=1.0, thickness=0.15, self_collision=50.0)
    with pytest.raises(ValueError, match="thickness"):
        jp.scenes.cloth_mesh(6, 6, size=1.0, thickness=0.0, self_collision=50.0)
    with pytest.raises(ValueError, match="thickness"):
        jp.scenes.cloth_mesh(6, 6, size=1.0, self_collision=50.0)
