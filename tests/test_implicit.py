"""The implicit solvers (`ImplicitEuler`, `ImplicitMidpoint`): the definiteness fix, static
equilibria against an independent minimiser, stability where explicit steps blow up, contact at
large steps, exact gradients against finite differences, and failures reported as failures.
(Their convergence orders are measured with the other solvers' in test_convergence.py.)"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import jaxparticles as jp
from jaxparticles._hessian import psd_part
from jaxparticles._preconditioner import Aggregation, coarse_matrix

# Tolerances far below what the finite differences resolve.
TIGHT = dict(rtol=1e-13, atol=1e-13, max_cg_steps=2000)
NEWTON_TIGHT = dict(newton=True, newton_rtol=1e-10, newton_atol=1e-11, **TIGHT)


class _Anisotropic(jp.AbstractPairInteraction):
    """A pair energy that is not a function of |l| alone: k/2 (l·a)² + k/4 |l|⁴ - k/2 |l|²."""

    pairs: jax.Array
    k: jax.Array

    def check(self, x):
        return x

    def pair_energy(self, l, t):
        a = jnp.asarray([1.0, 0.3, -0.2])[: l.shape[-1]]
        sq = jnp.sum(l * l, axis=-1)
        return self.k * (0.5 * (l @ a) ** 2 + 0.25 * sq**2 - 0.5 * sq)


def _projected_dense(energy_of_l, ls, params):
    """Per-pair Hessians of `energy_of_l(l, param)` by `jax.hessian` (one program for all pairs
    `ls` `(S, d)`, `params` `(S,)`), each projected with numpy's eigh."""
    out = []
    for B in np.asarray(jax.jit(jax.vmap(jax.hessian(energy_of_l)))(ls, params)):
        w, V = np.linalg.eigh(0.5 * (B + B.T))
        out.append((V * np.maximum(w, 0)) @ V.T)
    return out


@pytest.mark.parametrize("kind", ["springs", "anisotropic"])
def test_linearised_stiffness_is_each_pairs_hessian_projected_to_its_positive_part(x64, kind):
    # Springs (radial: the closed-form projection) and a non-radial pair energy (the
    # eigendecomposition): the linearisation's product equals the sum over pairs of each pair's
    # own Hessian, projected with numpy, scattered into a dense matrix.
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(5, 3)))
    pairs = jnp.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 4], [1, 3]])
    ls = x[pairs[:, 0]] - x[pairs[:, 1]]
    if kind == "springs":
        # half the springs stretched, half compressed (rest lengths about the pair distances)
        rest = jnp.linalg.norm(ls, axis=1) * jnp.array([0.7, 1.4, 0.5, 1.2, 0.9, 2.0])
        force = jp.Springs(pairs, 3.0, 0.0, rest)
        energy, params = (lambda l, r: 0.5 * 3.0 * (jnp.linalg.norm(l) - r) ** 2), rest
    else:
        x = 0.3 * x  # |l| < 1: the quartic energy is concave across and along some pairs
        ls = 0.3 * ls
        force = _Anisotropic(pairs, jnp.asarray(2.0))
        energy, params = (lambda l, _: force.pair_energy(l[None], 0.0)[0]), jnp.zeros(len(pairs))
    blocks = _projected_dense(energy, ls, params)
    dense = np.zeros((15, 15))
    for (i, j), B in zip(np.asarray(pairs), blocks):
        for a, b, sign in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            dense[3 * a:3 * a + 3, 3 * b:3 * b + 3] += sign * B
    probe = jnp.asarray(rng.normal(size=(5, 3)))
    field = jp.System([force]).prepare(jp.ImplicitEuler())

    @jax.jit
    def linearised(x, probe):  # (one program, not one per operation)
        lin = field.linearise(x, jnp.zeros_like(x), jnp.ones(5), 0.0)
        return lin.stiffness_mv(probe), lin.diagonal(0.0, 1.0, x), jax.hessian(lambda y: force.potential_energy(y, None, 0.0))(x)

    product, diagonal, exact = linearised(x, probe)
    np.testing.assert_allclose(product.ravel(), dense @ np.asarray(probe).ravel(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.asarray(diagonal).ravel(), np.diag(dense), rtol=1e-10, atol=1e-12)
    # The fix changed something (some pair is indefinite), and the result is positive semi-definite.
    exact = np.asarray(exact).reshape(15, 15)
    assert np.linalg.eigvalsh(exact).min() < -1e-3
    assert np.linalg.eigvalsh(dense).min() > -1e-10


class _AnisotropicDamped(_Anisotropic):
    """`_Anisotropic` with a dissipation not quadratic in l̇: k/8 |l̇|⁴ + k/2 (l̇·l)²."""

    def pair_dissipation(self, l, l_dot, t):
        return self.k * (0.125 * jnp.sum(l_dot * l_dot, axis=-1) ** 2 + 0.5 * jnp.sum(l_dot * l, axis=-1) ** 2)


class _AnisotropicStill(_Anisotropic):
    """`_Anisotropic`, declared velocity-independent: its linearisation has no damping blocks."""

    @property
    def velocity_dependent(self):
        return False


def _without_tables(springs):
    """The same springs without their incidence tables: the segment-sum path."""
    return eqx.tree_at(lambda s: s.incidence, springs, None, is_leaf=lambda v: v is None)


@pytest.mark.parametrize("kind", ["grid", "springs", "springs-no-tables", "anisotropic", "no-damping"])
def test_the_step_matrix_product_is_one_pass_of_the_summed_blocks(x64, kind):
    # The implicit step's matrix products α D p + β K p (`Linearisation.step_mv`) sum each
    # pair's blocks once and make one pass: equal to the two products, for radial blocks on the
    # grid and pair paths, and for dense (non-radial) blocks with and without a dissipation.
    rng = np.random.default_rng(4)
    if kind == "grid":
        p, system = jp.scenes.cloth(4, 3, stiffness=300.0, damping=0.7, bend=True, drag=0.1, layout="grid")
    elif kind in ("anisotropic", "no-damping"):
        p, _ = jp.scenes.rope(n=5)
        pairs, k = jnp.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 2]]), jnp.asarray(40.0)
        system = jp.System([(_AnisotropicDamped if kind == "anisotropic" else _AnisotropicStill)(pairs, k)])
    else:
        p, base = jp.scenes.cloth(4, 3, stiffness=300.0, damping=0.7, bend=True)
        springs = _without_tables(base.forces[1]) if kind == "springs-no-tables" else base.forces[1]
        system = jp.System([base.forces[0], springs])
    x = p.x + 0.05 * jnp.asarray(rng.normal(size=p.x.shape))
    v, z = (jnp.asarray(rng.normal(size=p.x.shape)) for _ in range(2))
    field = system.prepare(jp.ImplicitEuler())
    alpha, beta = 0.3, 0.02

    @jax.jit
    def products(x, v, z):  # (one program, not one per operation)
        lin = field.linearise(x, v, p.m, 0.0)
        return lin.step_mv(alpha, beta)(z), alpha * lin.damping_mv(z) + beta * lin.stiffness_mv(z)

    assert (jax.eval_shape(field.linearise, x, v, p.m, 0.0).parts[0].damping is None) == (kind == "no-damping")
    one, two = products(x, v, z)
    np.testing.assert_allclose(one, two, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("kind", ["grid", "springs", "springs-no-tables", "anisotropic"])
def test_linearisation_reverse_rules_equal_forward_derivatives_of_the_plain_blocks(x64, kind):
    # `simulate`'s default (reverse-only adjoint, linearised implicit step) builds the pair and
    # grid blocks with their reverse rules: their derivatives in x, v and the parameters equal
    # forward-mode derivatives of the blocks as jax derives them, on the grid path (13-offset
    # stencil of a cloth with bend springs), the pair path with and without incidence tables,
    # and a non-radial pair energy and dissipation (the eigendecomposition's blocks).
    rng = np.random.default_rng(3)
    if kind == "grid":
        p, system = jp.scenes.cloth(4, 3, stiffness=300.0, damping=0.7, bend=True, drag=0.1, layout="grid")
        theta = jnp.array([300.0, 0.7])
        g = system.forces[1]
        build = lambda th: eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), system,
                                       ((th[0],) * len(g.offsets), (th[1],) * len(g.offsets)))
    elif kind == "anisotropic":
        p, _ = jp.scenes.rope(n=5)
        theta = jnp.array([40.0])
        build = lambda th: jp.System([_AnisotropicDamped(jnp.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 2]]), th[0])])
    else:
        p, base = jp.scenes.cloth(4, 3, stiffness=300.0, damping=0.7, bend=True)
        theta = jnp.array([300.0, 0.7])
        springs = base.forces[1] if kind == "springs" else _without_tables(base.forces[1])
        build = lambda th: eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping),
                                       jp.System([base.forces[0], springs]), (th[0], th[1]))
    x = p.x + 0.05 * jnp.asarray(rng.normal(size=p.x.shape))
    v = jnp.asarray(rng.normal(size=p.x.shape))
    z = jnp.asarray(rng.normal(size=p.x.shape))

    def products(field_of):
        def f(th, x, v):
            lin = field_of(build(th)).linearise(x, v, p.m, 0.0)
            out = (jnp.sin(lin.stiffness_mv(z)) + jnp.cos(lin.damping_mv(z)) + lin.diagonal(0.3, 0.1, z)
                   + jnp.tanh(lin.step_mv(0.3, 0.1)(z)))
            return jnp.concatenate([out.ravel(), *[b.ravel() for *_, b in lin.grid_blocks(0.3, 0.1) + lin.pair_blocks(0.3, 0.1)]])
        return f

    reverse = lambda s: s.prepare(jp.ImplicitEuler(), diffrax.RecursiveCheckpointAdjoint())
    plain = lambda s: s.prepare(jp.ImplicitEuler(), diffrax.ForwardMode())
    assert reverse(build(theta)).reverse_mode and not plain(build(theta)).reverse_mode
    assert not build(theta).prepare(jp.ImplicitEuler(newton=True), diffrax.RecursiveCheckpointAdjoint()).reverse_mode
    fast, slow = products(reverse), products(plain)
    # (Values and derivatives in one program each, not one program per operation.)
    with_jacobian = lambda f, jac: jax.jit(lambda *a: (f(*a), jac(f, argnums=(0, 1, 2))(*a)))
    fast_value, got = with_jacobian(fast, jax.jacrev)(theta, x, v)
    slow_value, expected = with_jacobian(slow, jax.jacfwd)(theta, x, v)
    np.testing.assert_allclose(fast_value, slow_value, rtol=1e-14, atol=1e-14)
    # (The blocks of springs do not depend on v: their damping block is k_d û ûᵀ.)
    assert all(np.abs(np.asarray(b)).max() > 0 for b in (expected if kind == "anisotropic" else expected[:2]))
    for a, b in zip(got, expected):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(np.asarray(expected[1])).max())


def test_positive_part_has_finite_derivatives_at_repeated_eigenvalues(x64):
    # A spring's Hessian in 3-d has two equal transverse eigenvalues; eigh's own derivative is
    # NaN there. The Daleckii–Krein derivative is finite and matches central differences.
    u = jnp.array([1.0, 2.0, 2.0]) / 3.0
    for across in (-0.5, 0.0, 0.7):
        B = 2.0 * jnp.outer(u, u) + across * (jnp.eye(3) - jnp.outer(u, u))
        dB = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)))
        dB = dB + dB.T
        _, tangent = jax.jvp(psd_part, (B,), (dB,))
        assert np.all(np.isfinite(tangent))
        if across != 0.0:  # away from the kink of max(λ, 0)
            e = 1e-6
            fd = (psd_part(B + e * dB) - psd_part(B - e * dB)) / (2 * e)
            np.testing.assert_allclose(tangent, fd, rtol=1e-6, atol=1e-8)


def _hanging_chain():
    p, system = jp.scenes.rope(n=6, length=1.0, mass=0.6, stiffness=400.0, damping=2.0, pin_ends=True)
    return p, system


def _minimum_energy(system, p):
    """The free particles' positions that minimise the total potential energy, by scipy's BFGS."""
    free = ~np.asarray(p.pinned)
    x0 = np.asarray(p.x)

    def full(z):
        return jnp.asarray(x0).at[free].set(z.reshape(-1, x0.shape[1]))

    U = jax.jit(lambda z: system.potential_energy(jp.Particles(full(z), m=p.m, pinned=p.pinned)))
    dU = jax.jit(jax.grad(lambda z: system.potential_energy(jp.Particles(full(z), m=p.m, pinned=p.pinned))))
    start = x0[free] - 0.01 * np.eye(x0.shape[1])[-1]  # lowered a little
    d2U = jax.jit(jax.hessian(lambda z: system.potential_energy(jp.Particles(full(z), m=p.m, pinned=p.pinned))))
    res = minimize(lambda z: float(U(jnp.asarray(z))), start.ravel(), jac=lambda z: np.asarray(dU(jnp.asarray(z))),
                   hess=lambda z: np.asarray(d2U(jnp.asarray(z))), method="trust-exact", options=dict(gtol=1e-11))
    assert np.max(np.abs(res.jac)) < 1e-7  # (N: the softest mode, about 1 N/m, is then within 1e-7 m)
    return np.asarray(full(jnp.asarray(res.x)))


@pytest.mark.parametrize("scene", ["chain", "cloth"])
def test_large_damped_steps_settle_at_the_minimum_of_the_total_energy(x64, scene):
    # Backward Euler at steps far beyond the explicit limit settles where scipy's minimiser of
    # the total potential energy (an independent formulation: no dynamics) finds the minimum.
    if scene == "chain":
        p, system = _hanging_chain()
    else:
        # Hung from its whole top row, without shear springs: no spring is compressed, so the
        # cloth's plane is a minimum. (From two corners, or with the shear springs pulling the
        # columns together, the compressed rows buckle out of the plane: the in-plane
        # equilibrium the symmetric motion reaches is then a saddle of the energy.)
        p, system = jp.scenes.cloth(4, 4, mass=0.2, stiffness=2e3, damping=2.0, shear=False)
        p = jp.Particles(p.x, p.v, p.m, pinned=[0, 1, 2, 3])
    traj = jp.simulate(system, p, t1=40.0, dt=0.05, solver=jp.ImplicitEuler())
    np.testing.assert_allclose(traj.x[-1], _minimum_energy(system, p), atol=1e-6)
    pinned = np.asarray(p.pinned)
    np.testing.assert_array_equal(traj.x[-1][pinned], p.x[pinned])  # pins exactly put


def test_stiff_cloth_at_sixty_hertz_stays_bounded_where_symplectic_euler_blows_up():
    # k = 1e6 N/m on 1/64 kg particles: the explicit limit 2 sqrt(m/k) is 2.5e-4 s, 1/60 s is 67x it.
    p, system = jp.scenes.cloth(8, 8, mass=1.0, stiffness=1e6, damping=1.0)
    implicit = jp.simulate(system, p, t1=10.0, dt=1 / 60, solver=jp.ImplicitEuler(), saveat=jnp.linspace(0, 10, 21))
    assert np.all(np.isfinite(implicit.x))
    # Bounded: the cloth (1 m wide) never leaves a box of twice its size around its pins, and
    # hangs with its springs stretched by under 0.1 % (the static stretch of m g / k).
    assert np.max(np.abs(implicit.x)) < 2.0
    springs = system.forces[1]
    l = jnp.linalg.norm(implicit.x[-1][springs.pairs[:, 0]] - implicit.x[-1][springs.pairs[:, 1]], axis=1)
    assert np.max(np.abs(l / springs.rest_length - 1)) < 1e-3
    explicit = jp.simulate(system, p, t1=10.0, dt=1 / 60, throw=False)
    assert explicit.result != diffrax.RESULTS.successful or not np.all(np.isfinite(explicit.x))


def test_a_resting_particle_sinks_the_static_depth_of_a_stiff_plane_at_large_steps():
    # A particle on a plane of stiffness k rests at the depth m g / k (soft contact, closed form);
    # ω h = sqrt(k/m) h = 53 at 60 Hz, where explicit steps diverge. The contact stiffness is in
    # the implicit step's matrix. (Not for the implicit midpoint rule: it keeps the unresolved
    # contact oscillation undamped, as it keeps every mode.)
    m, k = 0.01, 1e5
    plane = jp.Plane(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), stiffness=k, damping=1.0)
    system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -9.81]))], colliders=[plane])
    p = jp.Particles(jnp.array([[0.0, 0.0, 0.05]]), m=m)
    traj = jp.simulate(system, p, t1=3.0, dt=1 / 60, solver=jp.ImplicitEuler())
    np.testing.assert_allclose(traj.x[-1, 0, 2], -m * 9.81 / k, rtol=2e-2)


def test_stiff_cloth_drapes_over_a_sphere_at_large_steps():
    # A 10 x 10 cloth of k = 1e4 N/m, held at one particle just above a ball of stiffness 1e4 N/m,
    # falls around it at 1/60 s a step (ω h = 24 for the contact of a 5 g particle).
    p, system = jp.scenes.cloth(10, 10, size=1.0, mass=0.5, stiffness=1e4, damping=0.5)
    x = jnp.stack([p.x[:, 0], -p.x[:, 2], jnp.zeros(100)], axis=1)  # horizontal
    x = x - x[44] + jnp.array([0.0, 0.0, 0.31])  # particle 44 (row 4, column 4) over the ball's top
    p = jp.Particles(x, m=p.m, pinned=[44])
    ball = jp.Sphere(jnp.zeros(3), 0.3, stiffness=1e4, damping=1.0)
    system = jp.System(system.forces, colliders=[ball])
    traj = jp.simulate(system, p, t1=4.0, dt=1 / 60, solver=jp.ImplicitEuler(), saveat=jnp.linspace(0, 4, 9))
    assert np.all(np.isfinite(traj.x))
    final = np.asarray(traj.x[-1])
    d = np.linalg.norm(final, axis=1) - 0.3
    # Draped: no particle deeper than 1 cm into the ball, a ring of them resting on it (within
    # 1 cm of its surface), the rim hanging below the ball's equator, and come to rest.
    assert d.min() > -0.01
    assert np.sum(np.abs(d) < 0.01) >= 8, np.sort(d)[:12]
    assert final[:, 2].min() < 0.0
    assert np.max(np.abs(traj.v[-1])) < 0.05


def _gradient_problem():
    """A damped 3-d chain of 5 particles hanging at its static equilibrium (every spring
    stretched by the weight below it), pinned at the top; its bottom particle is pushed. Its
    springs stay stretched by at least 1 %, away from the definiteness fix's kink at the rest
    length, where finite differences would straddle a change of slope. Steps of 0.05 s are 3.5x
    the explicit limit 2/ω of its stiffest mode."""
    n, m, k, r, g = 5, 0.4, 500.0, 0.25, 9.81
    below = np.arange(n - 1, 0, -1)  # particles below spring i
    z = -np.concatenate([[0.0], np.cumsum(r + below * m * g / k)])
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -g])), jp.Springs(pairs, k, 2.0, r), jp.Drag(0.1)])
    return jp.Particles(np.stack([np.zeros(n), np.zeros(n), z], 1), m=m, pinned=[0]), system


def _loss(params, solver, problem, adjoint=diffrax.RecursiveCheckpointAdjoint()):
    p, system = problem
    k, c, m, v0 = params
    system = eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), system, (k, c))
    q = jp.Particles(p.x, p.v.at[-1].set(v0), m * jnp.ones(5), p.pinned)
    traj = jp.simulate(system, q, t1=0.5, dt=0.05, solver=solver, saveat=jnp.array([0.25, 0.5]), adjoint=adjoint)
    return jnp.sum(traj.x[:, :, :2] ** 2) + jnp.sum(traj.x[:, :, 2]) + jnp.sum(traj.v[-1, 3])


@pytest.mark.parametrize("solver", [jp.ImplicitEuler(**TIGHT), jp.ImplicitMidpoint(**TIGHT), jp.ImplicitMidpoint(**NEWTON_TIGHT)],
                         ids=["euler", "midpoint", "midpoint-newton"])
def test_gradients_match_central_differences_under_jit_vmap_and_grad(x64, solver):
    # Stiffness, damping, mass and an initial velocity, through linear (and Newton) solves
    # differentiated implicitly; two initial velocities batched with vmap, all under jit. Forward
    # mode (diffrax.ForwardMode with jax.jvp) gives the same numbers as reverse mode.
    # Both are linear in the loss and the tangent: grad(s L) = s grad(L), jvp(L, s t) = s jvp(L, t)
    # for any s. The solves of the reverse pass have right-hand sides proportional to the loss's
    # scale, and forward mode's tangent solves to the tangent's; with tolerances absolute in them,
    # a tiny s would stop them at 0 and lose the derivative. (The scale is an argument: each mode
    # runs one compiled program for both scales.)
    problem = _gradient_problem()
    v0s = jnp.array([[0.3, 0.2, 0.1], [-0.2, 0.0, 0.3]])
    base = (jnp.array(500.0), jnp.array(2.0), jnp.array(0.4))
    tiny = 1e-20
    values_and_grads = jax.jit(jax.vmap(
        jax.value_and_grad(lambda k, c, m, v0, s: s * _loss((k, c, m, v0), solver, problem), argnums=(0, 1, 2, 3)),
        in_axes=(None, None, None, 0, None)))
    _, grads = values_and_grads(*base, v0s, 1.0)
    for scaled, exact in zip(values_and_grads(*base, v0s, tiny)[1], grads):
        np.testing.assert_allclose(scaled / tiny, exact, rtol=1e-6)

    def difference(i, e):  # the fourth-order central difference along parameter i, for both v0s
        def at(s):  # (the values of the gradient's own program)
            args = [*base, v0s]
            args[i] = args[i] + s * e
            return np.asarray(values_and_grads(*args, 1.0)[0])
        return (-at(2) + 8 * at(1) - 8 * at(-1) + at(-2)) / 12

    for i, (name, e) in enumerate((("stiffness", 5.0), ("damping", 2e-2), ("mass", 4e-3))):
        np.testing.assert_allclose(grads[i], difference(i, e) / e, rtol=1e-6, err_msg=name)
    for a in range(3):
        np.testing.assert_allclose(grads[3][:, a], difference(3, 1e-3 * jnp.eye(3)[a]) / 1e-3, rtol=1e-6, atol=1e-10)
    forward_of = jax.jit(lambda k, dk: jax.jvp(lambda k: _loss((k, *base[1:], v0s[0]), solver, problem, diffrax.ForwardMode()),
                                               (k,), (dk,))[1])
    np.testing.assert_allclose(forward_of(base[0], 1.0), grads[0][0], rtol=1e-8)
    np.testing.assert_allclose(forward_of(base[0], tiny) / tiny, grads[0][0], rtol=1e-6)


def _grid_cloth(nx, ny, k, layout="grid", shear=True, bend=True):
    return jp.scenes.cloth(nx, ny, mass=0.5, stiffness=k, damping=2.0, shear=shear, bend=bend, layout=layout)


def _galerkin_check(system, m, mask, x, v, aggs, rng):
    """The coarse matrices of `system`'s step matrix at (x, v), one per aggregation of `aggs`,
    against P^T S A S P, with A formed column by column from its matrix-free product (once, in
    one program with every coarse matrix); restrict and prolong against P^T and P (P the
    aggregates' modes, `agg.basis()`, on each component)."""
    h = 1 / 60
    N, d = x.shape

    @jax.jit
    def both(x, v):
        lin = system.prepare(jp.ImplicitEuler()).linearise(x, v, m, 0.0)

        def step_matrix(z):
            z = z.reshape(N, d) * mask[:, None]
            return ((m[:, None] * z + h * lin.damping_mv(z) + h * h * lin.stiffness_mv(z)) * mask[:, None]).ravel()

        A = jax.vmap(step_matrix)(jnp.eye(N * d)).T
        return A, [coarse_matrix(lin, h, h * h, agg, m, mask, d) for agg in aggs]

    A, coarses = both(x, v)
    A = np.asarray(A)
    for agg, coarse in zip(aggs, coarses):
        basis = agg.basis()
        P = np.kron(basis, np.eye(d))
        np.testing.assert_allclose(np.asarray(coarse), P.T @ A @ P, rtol=1e-12, atol=1e-12 * np.abs(A).max())
        z = np.asarray(rng.normal(size=(basis.shape[1], d)))
        # (with linear modes each node's value is a sum of products: rounding, not equality)
        np.testing.assert_allclose(np.asarray(agg.prolong(jnp.asarray(z))).ravel(), P @ z.ravel(), rtol=1e-15,
                                   atol=1e-15 * np.abs(z).max())
        np.testing.assert_allclose(np.asarray(agg.restrict(x)).ravel(), P.T @ np.asarray(x).ravel(), rtol=1e-12,
                                   atol=1e-14 * np.abs(x).max())


def test_two_level_coarse_matrix_is_the_galerkin_product_of_the_step_matrix(x64):
    # A 20 x 12 grid cloth (blocks of 2 rows x 3 columns, 2 x 2 at the last column: 42
    # aggregates; with linear modes blocks of 2 x 4, 30 aggregates of 3 modes), pinned at two
    # corners, with extra springs between random particles (on the pair path), at a disturbed
    # state (springs stretched and compressed, moving): the coarse matrix, with constant and
    # with linear modes, summed over the grid's blocks for the grid families (bend springs two
    # nodes long, as long as a block) and scattered for the other pairs, equals P^T S A S P, S
    # the free particles and P the aggregates' prolongation.
    p, cloth = _grid_cloth(20, 12, 3e3)
    rng = np.random.default_rng(3)
    extra = jp.Springs(jnp.asarray(rng.choice(240, size=(30, 2), replace=False)), 500.0, 1.0, 0.3)
    system = jp.System([*cloth.forces, extra])
    x = p.x + 0.01 * jnp.asarray(rng.normal(size=p.x.shape))
    v = jnp.asarray(rng.normal(size=p.x.shape))
    constant, linear = (Aggregation(cloth.forces[1].shape, mode) for mode in (False, True))
    assert constant.n_groups == 42 and np.bincount(constant.groups()).tolist() == ([6] * 6 + [4]) * 6
    assert linear.counts == (6, 5) and linear.n_modes == 3 and linear.basis().shape == (240, 90)
    _galerkin_check(system, p.m, jnp.asarray(p.free, x.dtype), x, v, (constant, linear), rng)


def test_two_level_coarse_matrix_on_a_3d_lattice_is_the_galerkin_product(x64):
    # A 9 x 7 x 6 soft-body lattice on the grid path (13 families: edges, face and body
    # diagonals, in all sign combinations), in blocks of 2 x 2 x 3 (3 x 4 x 3 = 36 aggregates,
    # uneven at the ends; with linear modes 2 x 3 x 3, 27 aggregates of 4 modes), with 20
    # random particles pinned, at a disturbed state.
    p, system = jp.scenes.lattice(9, 7, 6, stiffness=3e3, damping=2.0, layout="grid")
    rng = np.random.default_rng(5)
    x = p.x + 0.01 * jnp.asarray(rng.normal(size=p.x.shape))
    v = jnp.asarray(rng.normal(size=p.x.shape))
    mask = np.ones(len(x))
    mask[rng.choice(len(x), size=20, replace=False)] = 0.0
    constant, linear = (Aggregation(system.forces[1].shape, mode) for mode in (False, True))
    assert constant.counts == (3, 4, 3) and linear.counts == (3, 3, 3) and len(system.forces[1].offsets) == 13
    assert linear.n_modes == 4
    _galerkin_check(system, p.m, jnp.asarray(mask), x, v, (constant, linear), rng)


def test_two_level_preconditioner_leaves_the_steps_and_their_gradients_unchanged(x64, monkeypatch):
    # A stiff 10 x 10 grid cloth stepped with the two-level preconditioner (blocks of 2 x 2) and
    # with Jacobi's alone takes the same implicit steps, and the gradient through the two-level
    # solves equals central differences, at any scale of the loss: the preconditioner changes
    # iterations, not solutions.
    # Between MIN_TWO_LEVEL_REVERSE and MIN_TWO_LEVEL particles (`two_level=None`) the forward
    # solves use Jacobi's preconditioner and the reverse pass's transposed solves the two-level
    # one (a Cholesky factor in the gradient's program, none in the forward's): that gradient
    # equals the one with the two-level preconditioner throughout. (The reverse threshold lowered
    # to this cloth; a step budget of its own, so that no step compiled under the real
    # thresholds is reused.)
    from jaxparticles._solver import implicit
    monkeypatch.setattr(implicit, "MIN_TWO_LEVEL_REVERSE", 100)
    # (Structural springs alone: each offset family is a pass of its own in the programs, and
    # the preconditioner, which the Galerkin tests check on every family, carries no derivative.)
    p, grid = _grid_cloth(10, 10, 1e4, shear=False, bend=False)
    families = len(grid.forces[1].offsets)

    def run(k, two_level):
        system = eqx.tree_at(lambda s: s.forces[1].stiffness, grid, (k,) * families)
        solver = jp.ImplicitEuler(rtol=1e-12, atol=1e-12, two_level=two_level, max_cg_steps=997)
        return jp.simulate(system, p, t1=0.5, dt=1 / 60, solver=solver).x[-1]

    def loss(k, scale, two_level):  # (the final positions as auxiliary output: one program for both)
        x = run(k, two_level)
        return scale * jnp.sum(x[:, 2]), x

    k, e = jnp.asarray(1e4), 10.0
    # (Each program traced once: its jaxpr is inspected, then the same trace is compiled and run.)
    both, reverse_only = (jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=2).trace(k, 1.0, two_level)
                          for two_level in (True, None))
    assert "cholesky" in str(reverse_only.jaxpr)
    assert "cholesky" not in str(jax.make_jaxpr(run, static_argnums=1)(k, None))
    both, reverse_only = both.lower().compile(), reverse_only.lower().compile()
    (_, x), grad = both(k, 1.0)
    (_, x_jacobi), grad_reverse_only = reverse_only(k, 1.0)  # (its forward steps: Jacobi's alone)
    np.testing.assert_allclose(x, x_jacobi, atol=1e-9)
    # The gradient is linear in the loss through the two-level transposed solves too.
    tiny = 1e-20
    np.testing.assert_allclose(both(k, tiny)[1] / tiny, grad, rtol=1e-6)
    value = lambda k: both(k, 1.0)[0][0]
    fd = (-value(k + 2 * e) + 8 * value(k + e) - 8 * value(k - e) + value(k - 2 * e)) / (12 * e)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    np.testing.assert_allclose(grad_reverse_only, grad, rtol=1e-9)


def test_pinned_particles_stay_exactly_put_and_coincident_particles_stay_finite():
    # Two particles start at the same point, joined by a zero-length spring, beside pins.
    x = jnp.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.0], [1.0, 0.0]])
    pairs = jnp.array([[0, 1], [1, 2], [2, 3]])
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81])), jp.Springs(pairs, 1e5, 1.0, jnp.array([0.5, 0.0, 0.5]))])
    p = jp.Particles(x, m=0.1, pinned=jnp.array([0, 3]))

    def loss(k):  # (the trajectory as auxiliary output: one program for the motion and the gradient)
        traj = jp.simulate(eqx.tree_at(lambda s: s.forces[1].stiffness, system, k), p, t1=0.5, dt=1 / 30,
                           solver=jp.ImplicitEuler(), saveat=jnp.linspace(0, 0.5, 6))
        return jnp.sum(traj.x[-1] ** 2), traj

    grad, traj = jax.jit(jax.grad(loss, has_aux=True))(jnp.array(1e5))
    assert np.all(np.isfinite(traj.x))
    np.testing.assert_array_equal(traj.x[:, 0], np.broadcast_to(x[0], (6, 2)))
    np.testing.assert_array_equal(traj.x[:, 3], np.broadcast_to(x[3], (6, 2)))
    assert np.isfinite(grad)


def test_an_unconverged_solve_is_a_failure_raised_or_returned():
    p, system = jp.scenes.cloth(6, 6, stiffness=1e5)
    starved = jp.ImplicitEuler(max_cg_steps=2)
    # Raised under jit(grad): the failure of the forward pass's solves, through the steps' reverse
    # rule (its raising under jit alone is the same check, `tests/test_failures.py`).
    with pytest.raises(Exception, match="did not converge"):
        jax.jit(jax.grad(lambda k: jnp.sum(jp.simulate(eqx.tree_at(lambda s: s.forces[1].stiffness, system, k), p, t1=0.1,
                                                         dt=1 / 60, solver=starved).x)))(jnp.array(1e5)).block_until_ready()
    traj = jp.simulate(system, p, t1=0.1, dt=1 / 60, solver=starved, throw=False)
    # Returned, it reads as what it is: the step's conjugate gradients, not a root finder.
    assert traj.result == diffrax.RESULTS.breakdown
    assert "conjugate gradients" in traj.message and "max_cg_steps" in traj.message
    assert "likely cause" not in traj.message  # springs' blocks are projected: definite
    # With an energy whose Hessian the step takes as it is (a `Potential` of all positions),
    # that is named as the likely cause; a `Constraint`'s blocks are projected, so it is not.
    rod = lambda x, t: 5.0 * (jnp.linalg.norm(x[0] - x[7]) - 0.3) ** 2
    bent = jp.System(system.forces + (jp.Potential(rod), jp.Constraint(jp.Distance(0.3), [[0, 7]], 10.0)))
    traj = jp.simulate(bent, p, t1=0.1, dt=1 / 60, solver=starved, throw=False)
    assert traj.result == diffrax.RESULTS.breakdown
    assert "likely cause" in traj.message and "(Potential)" in traj.message and "Constraint" not in traj.message
    newton = jp.ImplicitEuler(newton=True, max_newton_steps=1, newton_rtol=1e-12, newton_atol=1e-12)
    assert jp.simulate(system, p, t1=0.1, dt=1 / 60, solver=newton, throw=False).result != diffrax.RESULTS.successful


def test_newton_finishes_in_float32_as_accurate_as_float32_allows():
    # Float32 positions of a cloth near 1 m carry rounding of 6e-8 m, which springs of 1e4 N/m
    # turn into force errors far above Newton's default 1e-3 sqrt(eps) m/s: its default tolerance
    # is raised to that floor, and the float32 Newton trajectory matches float64's to 1e-3 of the
    # distance moved (the linearised float32 step's own accuracy here). The cloth, hung from
    # two corners, is pushed out of its plane at 1 m/s.
    solver = jp.ImplicitMidpoint(newton=True)

    def final_positions():
        p, system = jp.scenes.cloth(8, 8, stiffness=1e4)
        p = jp.Particles(p.x, p.v.at[:, 1].set(p.free), p.m, p.pinned)
        return p.x, jp.simulate(system, p, t1=1 / 6, dt=1 / 60, solver=solver).x[-1]  # raises if a step failed

    _, x32 = final_positions()
    with jax.enable_x64(True):
        start, x64 = final_positions()
        moved = np.max(np.abs(np.asarray(x64) - np.asarray(start)))
    assert x32.dtype == jnp.float32 and moved > 0.1
    np.testing.assert_allclose(np.asarray(x32, np.float64), x64, atol=1e-3 * moved)


def test_diffeqsolve_with_the_prepared_vector_field_equals_simulate_and_bad_settings_are_refused(x64):
    # The same steps: equal to rounding (float64, where the CG solves' stopping points cannot
    # differ by a float32-sized amount between the two compiled programs).
    p, system = jp.scenes.rope(n=5, stiffness=1e4)
    solver = jp.ImplicitMidpoint()
    sol = diffrax.diffeqsolve(diffrax.ODETerm(system.prepare(solver)), solver, 0.0, 0.5, 0.01, (p.x, p.v), (p.m, p.free))
    traj = jp.simulate(system, p, t1=0.5, dt=0.01, solver=solver)
    np.testing.assert_allclose(sol.ys[0][-1], traj.x[-1], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="needs a jaxparticles vector field"):
        diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, args: y), solver, 0.0, 0.1, 0.01, (p.x, p.v), (p.m, p.free))
    for bad in (dict(rtol=-1.0), dict(max_cg_steps=0), dict(iterations=0), dict(max_newton_steps=1.5, newton=True),
                dict(two_level="yes")):
        with pytest.raises(ValueError, match=next(iter(bad))):
            jp.ImplicitEuler(**bad)
    # Newton's settings without Newton's method would change nothing: refused, each named.
    for unused in (dict(newton_rtol=1e-10), dict(newton_atol=1e-12), dict(max_newton_steps=4)):
        with pytest.raises(ValueError, match=f"{next(iter(unused))}: Newton's settings apply with newton=True only"):
            jp.ImplicitMidpoint(**unused)
        assert jp.ImplicitMidpoint(newton=True, **unused).newton
    # The two-level preconditioner asked for where no grid interaction lays out the particles
    # (the rope's `Springs`) is refused at set-up, not replaced by Jacobi's alone.
    for method in (jp.ImplicitEuler, jp.ImplicitMidpoint):
        with pytest.raises(ValueError, match="two_level=True: the two-level preconditioner coarsens"):
            jp.simulate(system, p, t1=0.02, dt=0.01, solver=method(two_level=True))
