"""Triangle-mesh cloth: Baraff–Witkin's stretch and shear conditions and discrete-shell bending
against their closed forms, on a flat sheet, a uniform stretch and a cylinder; bad meshes; and
finite forces and gradients where a triangle collapses."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import step_derivatives, value_and_derivative


# A force's energy at positions `x`, one compiled program per force and shape (evaluated op by
# op, each operation would compile its own).
_energy = eqx.filter_jit(lambda f, x: f.potential_energy(jnp.asarray(x), None, 0.0))


def _energies(system, x):
    """Each constraint's energy at positions `x` (the gravity's left out)."""
    return [float(_energy(f, x)) for f in system.forces[1:]]


def test_a_flat_sheet_at_rest_has_no_elastic_energy_and_no_in_plane_force(x64):
    p, system = jp.scenes.cloth_mesh(6, 5, size=0.8)
    np.testing.assert_allclose(_energies(system, p.x), 0.0, atol=1e-24)
    force = system.force(p) - p.m[:, None] * jnp.array([0.0, 0.0, -9.81])
    np.testing.assert_allclose(force, 0.0, atol=1e-10)
    # Lumped masses: a third of each triangle's area, summing to the mass.
    assert float(jnp.sum(p.m)) == pytest.approx(0.5, rel=1e-12)


def test_stretch_and_shear_energies_of_a_uniform_deformation_are_the_closed_forms(x64):
    # x = F (u, v, 0) with F = [[s_u, g], [0, s_v]] in the plane: every triangle has
    # w_u = (s_u, 0), w_v = (g, s_v), so with stiffness Y / a per triangle the warp energy is
    # Σ Y/2 a (s_u - 1)^2 = Y/2 A (s_u - 1)^2 (A the total rest area), the weft
    # Y/2 A (|w_v| - 1)^2, the shear G/2 A (w_u·w_v)^2 = G/2 A (s_u g)^2; bending stays 0.
    p, system = jp.scenes.cloth_mesh(5, 4, size=0.6, stretch=(300.0, 700.0), shear=40.0)
    s_u, s_v, g = 1.1, 0.95, 0.07
    uv = np.asarray(p.x[:, :2])
    x = jnp.asarray(np.stack([s_u * uv[:, 0] + g * uv[:, 1], s_v * uv[:, 1], np.zeros(len(uv))], axis=1))
    area = 0.6 * 0.6 * (3 / 4)  # the 5 x 4 grid spans 0.6 x 0.45 m
    warp, weft, shear, bend = _energies(system, x)
    assert warp == pytest.approx(300.0 / 2 * area * (s_u - 1) ** 2, rel=1e-10)
    assert weft == pytest.approx(700.0 / 2 * area * (np.hypot(g, s_v) - 1) ** 2, rel=1e-10)
    assert shear == pytest.approx(40.0 / 2 * area * (s_u * g) ** 2, rel=1e-10)
    assert bend == pytest.approx(0.0, abs=1e-20)


def _cylinder(nu, nv, radius, length):
    """A rectangle of `nu x nv` vertices (arc length 2 pi R / 3 around, `length` along the axis
    y) rolled onto a cylinder of `radius`: vertex angles phi = u / R on the circle."""
    width = 2 * np.pi * radius / 3
    u, v = np.meshgrid(np.linspace(0, width, nu), np.linspace(0, length, nv))
    u, v = u.ravel(), v.ravel()
    rolled = np.stack([radius * np.sin(u / radius), v, radius * (1 - np.cos(u / radius))], axis=1)
    flat = np.stack([u, v, np.zeros_like(u)], axis=1)
    return flat, rolled, np.stack([u, v], axis=1), width


@pytest.mark.parametrize("nu", [7, 13, 25, 49])
def test_bending_on_a_cylinder_is_the_discrete_closed_form_and_converges_to_the_smooth_one(x64, nu):
    # The flat rectangle (rest) rolled onto a cylinder of radius R: every axial edge is a
    # hinge of the regular polygon, its dihedral angle exactly phi = du / R; diagonal and
    # circumferential edges stay unbent. With w = l^2 / (A1 + A2) = l / du per axial hinge,
    # E = k/2 (nu - 2)(nv - 1) (l / du) phi^2, which tends to the smooth k/2 ∫ (2H)^2 dA =
    # k/2 A / R^2 as (nu - 2)/(nu - 1) -> 1.
    R, length, nv, k = 0.3, 0.5, 5, 2e-3
    flat, rolled, uv, width = _cylinder(nu, nv, R, length)
    idx = np.arange(nu * nv).reshape(nv, nu)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, d], axis=1), np.stack([a, d, c], axis=1)])
    _, system = jp.scenes.cloth_mesh(vertices=flat, triangles=triangles, uv=uv, bend=k)
    bending = system.forces[4]
    energy = float(_energy(bending, rolled))
    du, dl = width / (nu - 1), length / (nv - 1)
    closed = k / 2 * (nu - 2) * (nv - 1) * (dl / du) * (du / R) ** 2
    assert energy == pytest.approx(closed, rel=1e-9)
    smooth = k / 2 * width * length / R**2
    assert energy / smooth == pytest.approx((nu - 2) / (nu - 1), rel=1e-9)
    angles = np.asarray(jax.vmap(jp.dihedral_angle)(jnp.asarray(rolled[np.asarray(bending.indices)])))
    assert np.sum(np.abs(angles) > 1e-9) == (nu - 2) * (nv - 1)  # only the axial hinges bend


def test_the_dihedral_angle_is_signed_and_the_rest_angle_is_kept(x64):
    # A hinge folded by +-60 degrees about its edge, and a mesh built folded: its rest angle is
    # its own, so its bending energy is 0 there and grows when it is flattened.
    x = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0]])
    for angle in (np.pi / 3, -np.pi / 3):
        folded = x.copy()
        folded[3] = [0.5, -np.cos(angle), np.sin(angle)]
        assert abs(float(jp.dihedral_angle(jnp.asarray(folded)))) == pytest.approx(np.pi / 3, rel=1e-12)
    up = x.copy()
    up[3] = [0.5, -np.cos(np.pi / 3), np.sin(np.pi / 3)]
    down = x.copy()
    down[3] = [0.5, -np.cos(np.pi / 3), -np.sin(np.pi / 3)]
    assert float(jp.dihedral_angle(jnp.asarray(up))) == pytest.approx(-float(jp.dihedral_angle(jnp.asarray(down))))
    tri = np.array([[0, 1, 2], [1, 0, 3]])
    _, system = jp.scenes.cloth_mesh(vertices=up, triangles=tri, uv=x[:, :2], bend=1.0)
    bending = system.forces[4]
    assert float(_energy(bending, up)) == pytest.approx(0.0, abs=1e-24)
    assert float(_energy(bending, x)) > 0.1


def test_the_hinges_cross_product_and_its_derivatives_are_the_closed_forms(x64):
    # The bending angle's cross product (a contraction with the Levi-Civita symbol): its value is
    # numpy's, its Jacobians are the skew matrices d(a x b)/da = -[b]x and d(a x b)/db = [a]x,
    # its mixed second derivative is the symbol itself, and its third derivatives vanish; the
    # implicit steps and their gradients differentiate it that often.
    from jaxparticles._numerics import cross

    a, b = np.random.default_rng(0).normal(size=(2, 5, 3))
    skew = lambda w: np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    levi_civita = np.array([[[np.linalg.det(np.eye(3)[[i, j, k]]) for k in range(3)] for j in range(3)] for i in range(3)])

    @jax.jit
    @jax.vmap
    def derivatives(a, b):
        d_a, d_b = jax.jacfwd(cross, argnums=(0, 1))(a, b)
        d_ab = jax.jacfwd(jax.jacrev(cross, argnums=0), argnums=1)(a, b)
        d_aab = jax.jacfwd(jax.jacfwd(jax.jacrev(cross, argnums=0), argnums=1), argnums=0)(a, b)
        return cross(a, b), d_a, d_b, d_ab, d_aab

    value, d_a, d_b, d_ab, d_aab = derivatives(jnp.asarray(a), jnp.asarray(b))
    np.testing.assert_allclose(value, np.cross(a, b), rtol=1e-14, atol=1e-15)
    for n in range(5):
        np.testing.assert_allclose(d_a[n], -skew(b[n]), atol=1e-15)
        np.testing.assert_allclose(d_b[n], skew(a[n]), atol=1e-15)
        np.testing.assert_allclose(d_ab[n], levi_civita, atol=1e-15)
    np.testing.assert_array_equal(d_aab, 0.0)


def test_bending_derivatives_on_a_millimetre_mesh_in_float32_are_float64s():
    # A 10 cm cloth of 32 x 32 vertices (3.2 mm apart, each moved up to about a millimetre at
    # random): the hinges' normals are ~1e-5 m^2, so atan2's arguments, undivided, would be
    # ~1e-10 and the squares and cubes of their squared norm that its derivatives divide by
    # would underflow float32 (NaN Hessian products). The bending energy's force, its Hessian
    # product (implicit steps) and the gradient of v.H v (their pullbacks) in float32 are the
    # float64 values at the same positions, to float32's precision.
    rng = np.random.default_rng(0)
    p, system = jp.scenes.cloth_mesh(32, 32, size=0.1, bend=1e-3)
    x = np.asarray(p.x) + 1e-3 * rng.normal(size=p.x.shape).astype(np.float32)
    v = rng.normal(size=x.shape)

    def derivatives(bending, x, v):
        grad, product, third = step_derivatives(lambda x: bending.potential_energy(x, None, 0.0), x, v)
        return -grad, product, third

    single = eqx.filter_jit(derivatives)(system.forces[4], jnp.asarray(x), jnp.asarray(v, jnp.float32))
    with jax.enable_x64(True):
        _, system64 = jp.scenes.cloth_mesh(32, 32, size=0.1, bend=1e-3)
        double = eqx.filter_jit(derivatives)(system64.forces[4], jnp.asarray(x, jnp.float64), jnp.asarray(v))
    for a, b in zip(single, double):
        assert a.dtype == jnp.float32 and b.dtype == jnp.float64
        np.testing.assert_allclose(a, b, atol=1e-5 * np.max(np.abs(np.asarray(b))))


def test_a_collapsed_or_inverted_triangle_gives_finite_forces_and_gradients(x64):
    # All three vertices of a triangle at one point, and a triangle turned inside out: the
    # forces, and the gradient of a loss of them with respect to the stiffnesses, are finite.
    p, system = jp.scenes.cloth_mesh(4, 4, size=0.3, bend=1e-2)
    x = p.x.at[1].set(p.x[0]).at[5].set(p.x[0])  # triangle (0, 1, 5) collapsed
    x = x.at[10].set(2 * x[11] - x[10])  # a vertex pushed through its neighbour
    where = lambda s: tuple(f.stiffness for f in s.forces[1:])

    def loss(ks):
        s = eqx.tree_at(where, system, ks)
        return jnp.sum(s.force(jp.Particles(x, p.v, p.m)) ** 2)

    ks = where(system)
    assert bool(jnp.all(jnp.isfinite(system.force(jp.Particles(x, p.v, p.m)))))
    grads = jax.grad(loss)(ks)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_bad_meshes_name_the_triangle():
    uv = np.array([[0.0, 0], [1, 0], [0, 1], [2, 0]])
    x = np.concatenate([uv, np.zeros((4, 1))], axis=1)
    with pytest.raises(ValueError, match=r"triangle 1 \[1, 1, 2\] repeats a vertex"):
        jp.scenes.cloth_mesh(vertices=x, triangles=[[0, 1, 2], [1, 1, 2]], uv=uv)
    with pytest.raises(ValueError, match=r"triangle 1 \[0, 1, 3\] has zero rest area"):
        jp.scenes.cloth_mesh(vertices=x, triangles=[[0, 1, 2], [0, 1, 3]], uv=uv)
    with pytest.raises(ValueError, match=r"vertex indices must lie in 0..3"):
        jp.scenes.cloth_mesh(vertices=x, triangles=[[0, 1, 4]], uv=uv)
    with pytest.raises(ValueError, match=r"the edge \(0, 1\) belongs to 3 triangles"):
        jp.mesh_hinges(np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    with pytest.raises(ValueError, match=r"cloth_mesh.uv: expected shape \(4, 2\)"):
        jp.scenes.cloth_mesh(vertices=x, triangles=[[0, 1, 2]], uv=uv[:3])
    with pytest.raises(ValueError, match=r"BendCondition.hinge_indices: vertex indices must lie in 0..3"):
        jp.BendCondition(np.array([[0, 1, 2, 4]]), x)
    with pytest.raises(ValueError, match="StretchCondition.axis"):
        jp.StretchCondition(np.array([[0, 1, 2]]), uv, axis=2)


def test_the_implicit_midpoint_rule_keeps_an_undamped_cloths_energy_to_second_order(x64):
    # A 5 x 5 triangle cloth without damping, pinned at two corners, falls and swings for 0.5 s
    # under the implicit midpoint rule: the largest error of its total energy (kinetic, elastic,
    # gravitational) over ten saved frames falls by about 4 as the step halves, and is a small
    # fraction of the energy that changes form.
    p, system = jp.scenes.cloth_mesh(5, 5, size=0.4, stretch=200.0, shear=20.0, bend=1e-3, stretch_damping=0.0,
                                     shear_damping=0.0, pinned=[0, 4])

    @jax.jit  # (one program, not one per operation)
    def energy(x, v):
        return 0.5 * jnp.sum(p.m[:, None] * v**2) + sum(f.potential_energy(x, p.m, 0.0) for f in system.forces)

    e0, errors = float(energy(p.x, p.v)), []
    for dt in (1 / 100, 1 / 200, 1 / 400):  # (an array step and one budget: one program for the three)
        traj = jp.simulate(system, p, t1=0.5, dt=jnp.asarray(dt), solver=jp.ImplicitMidpoint(),
                           saveat=jnp.linspace(0.05, 0.5, 10), max_steps=201)
        errors.append(max(abs(float(energy(x, v)) - e0) for x, v in zip(traj.x, traj.v)))
        kinetic = max(float(0.5 * jnp.sum(p.m[:, None] * v**2)) for v in traj.v)
    assert errors[0] / errors[1] > 3 and errors[1] / errors[2] > 3
    assert errors[-1] < 1e-3 * kinetic * 10


def test_a_draping_loss_has_the_finite_difference_gradient_in_the_bending_stiffness(x64):
    # A 4 x 4 cloth with bending dropped onto a ball for 0.3 s of backward-Euler steps: the
    # gradient of its mean height at the end with respect to the bending stiffness (through the
    # implicit steps' solves and the contact) equals central differences.
    p, system = jp.scenes.cloth_mesh(4, 4, size=0.3, height=0.12, bend=5e-3)
    p = jp.Particles(p.x - jnp.array([0.15, 0.15, 0.0]), p.v, p.m)
    system = jp.System(system.forces, colliders=[jp.Sphere(jnp.array([0.0, 0.0, 0.0]), 0.1)])
    where = lambda s: s.forces[4].stiffness

    def loss(k):
        traj = jp.simulate(eqx.tree_at(where, system, k), p, t1=0.3, dt=1 / 60, solver=jp.ImplicitEuler())
        return jnp.mean(traj.x[-1, :, 2])

    both = value_and_derivative(loss)  # one program for the gradient and the differences' values
    k = jnp.asarray(5e-3)
    grad = float(both(k)[1])
    fd = (float(both(k * (1 + 1e-4))[0]) - float(both(k * (1 - 1e-4))[0])) / (2e-4 * float(k))
    assert abs(grad) > 0
    assert grad == pytest.approx(fd, rel=1e-5)


def test_backward_euler_is_first_order_with_the_projection_active(x64):
    # A 5 x 5 cloth started compressed to 95 % in its plane and bumped out of it: its stretch
    # elements' exact Hessians are indefinite (the projection changes them), yet the linearised
    # backward-Euler step stays consistent: its error at 0.3 s against an adaptive Tsit5
    # reference (rtol 1e-10) halves as the step halves (steps with omega h < 1 for its
    # stiffest mode, where backward Euler's error is in its first-order regime).
    import diffrax

    p, system = jp.scenes.cloth_mesh(5, 5, size=0.4, stretch=50.0, shear=5.0, bend=1e-3, pinned=[0, 4])
    x = np.asarray(p.x)
    centre = x.mean(axis=0)
    x = centre + 0.95 * (x - centre)
    x[:, 2] += 0.01 * np.sin(np.pi * x[:, 0] / 0.34) * np.sin(np.pi * x[:, 1] / 0.34)
    p = jp.Particles(jnp.asarray(x), p.v, p.m, p.pinned)
    warp = system.forces[1]
    blocks = jax.jit(jax.vmap(jax.hessian(lambda xs, fn: 0.5 * fn(xs) ** 2), in_axes=(0, 0)))(
        jnp.asarray(x)[warp.indices], warp.fn)
    assert np.min(np.linalg.eigvalsh(np.asarray(blocks).reshape(-1, 9, 9))) < 0  # the projection is active
    ts = jnp.array([0.3])
    reference = jp.simulate(system, p, t1=0.3, dt=1e-3, solver=diffrax.Tsit5(), saveat=ts,
                            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12), max_steps=100_000).x[-1]
    # (An array step and one budget: one program for the three steps.)
    errors = [float(jnp.max(jnp.abs(jp.simulate(system, p, t1=0.3, dt=jnp.asarray(dt), solver=jp.ImplicitEuler(), saveat=ts,
                                                max_steps=481).x[-1] - reference))) for dt in (1 / 400, 1 / 800, 1 / 1600)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(1.6 < r < 2.6 for r in ratios), (errors, ratios)
