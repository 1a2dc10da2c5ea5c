"""Hard constraints (Witkin's constrained dynamics): pendulum periods against closed forms, a
double pendulum against scipy on its Lagrangian equations in the two angles, a bead on a wire,
stiff springs converging to rigid rods, redundant constraints, gradients against finite
differences, and bad input."""

import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import ellipk

import jaxparticles as jp
from helpers import value_and_derivative

G = 9.81


def _pendulum(theta0, length=1.0, mass=0.5):
    """A bob on a rigid rod from a pinned pivot at the origin, released from rest at `theta0`."""
    x0 = jnp.array([[0.0, 0.0], [length * np.sin(theta0), -length * np.cos(theta0)]])
    p = jp.Particles(x0, m=jnp.array([1.0, mass]), pinned=[0])
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))],
                       constraints=[jp.HardConstraint(jp.Distance(length), jnp.array([0, 1]))])
    return p, system


def _period(ts, xs):
    """The mean period of a signal from its downward zero crossings (linearly interpolated)."""
    i = np.where((xs[:-1] > 0) & (xs[1:] <= 0))[0]
    crossings = ts[i] + (ts[i + 1] - ts[i]) * xs[i] / (xs[i] - xs[i + 1])
    return np.mean(np.diff(crossings))


@pytest.mark.parametrize("theta0", [0.01, 2.5])
def test_pendulum_period_matches_the_closed_form(x64, theta0):
    # Small amplitude: 2π sqrt(L/g) (the next term, θ0²/16, is 6e-6 at 0.01 rad). Large: the
    # exact period 4 sqrt(L/g) K(sin²(θ0/2)), K the complete elliptic integral of the first kind.
    p, system = _pendulum(theta0)
    exact = 4 * np.sqrt(1.0 / G) * ellipk(np.sin(theta0 / 2) ** 2)
    if theta0 < 0.1:
        np.testing.assert_allclose(exact, 2 * np.pi * np.sqrt(1.0 / G), rtol=1e-5)
    ts = np.linspace(0.0, 3.2 * exact, 4001)
    traj = jp.simulate(system, p, t1=float(ts[-1]), dt=1e-3, solver=diffrax.Dopri8(), saveat=jnp.asarray(ts),
                       stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-11), max_steps=100_000)
    np.testing.assert_allclose(_period(ts, np.asarray(traj.x[:, 1, 0])), exact, rtol=1e-7)
    # Released from rest the rod carries the bob's weight along it: tension m g cos θ0, λ = -T.
    (lam,) = system.multipliers(p)
    np.testing.assert_allclose(lam, -0.5 * G * np.cos(theta0), rtol=1e-12)
    np.testing.assert_allclose(system.constraint_force(p)[1] + system.force(p)[1],
                               -0.5 * G * np.sin(theta0) * np.array([np.cos(theta0), np.sin(theta0)]), rtol=1e-10, atol=1e-12)


def _double_pendulum_reference(th, w, m1, m2, l1, l2, ts):
    """The double pendulum's Lagrangian equations in the angles from the vertical, by scipy."""

    def rhs(t, y):
        t1, t2, w1, w2 = y
        d = t1 - t2
        den = 2 * m1 + m2 - m2 * np.cos(2 * d)
        a1 = (-G * (2 * m1 + m2) * np.sin(t1) - m2 * G * np.sin(t1 - 2 * t2)
              - 2 * np.sin(d) * m2 * (w2**2 * l2 + w1**2 * l1 * np.cos(d))) / (l1 * den)
        a2 = 2 * np.sin(d) * (w1**2 * l1 * (m1 + m2) + G * (m1 + m2) * np.cos(t1) + w2**2 * l2 * m2 * np.cos(d)) / (l2 * den)
        return [w1, w2, a1, a2]

    sol = solve_ivp(rhs, (0.0, ts[-1]), [*th, *w], method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-13)
    t1, t2 = sol.y[0], sol.y[1]
    x1 = np.stack([l1 * np.sin(t1), -l1 * np.cos(t1)], -1)
    return x1, x1 + np.stack([l2 * np.sin(t2), -l2 * np.cos(t2)], -1)


def test_double_pendulum_matches_scipy_on_its_lagrangian_equations(x64):
    m1, m2, l1, l2 = 1.0, 0.6, 0.8, 0.5
    th, w = (1.2, -0.4), (0.5, 2.0)
    x1 = np.array([l1 * np.sin(th[0]), -l1 * np.cos(th[0])])
    x2 = x1 + np.array([l2 * np.sin(th[1]), -l2 * np.cos(th[1])])
    v1 = l1 * w[0] * np.array([np.cos(th[0]), np.sin(th[0])])
    v2 = v1 + l2 * w[1] * np.array([np.cos(th[1]), np.sin(th[1])])
    p = jp.Particles(jnp.asarray([[0.0, 0.0], x1, x2]), jnp.asarray([[0.0, 0.0], v1, v2]), m=jnp.array([1.0, m1, m2]), pinned=[0])
    rods = [jp.HardConstraint(jp.Distance(l1), jnp.array([0, 1])), jp.HardConstraint(jp.Distance(l2), jnp.array([1, 2]))]
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=rods)
    ts = np.linspace(0.0, 2.0, 21)
    traj = jp.simulate(system, p, t1=2.0, dt=1e-3, solver=diffrax.Dopri8(), saveat=jnp.asarray(ts),
                       stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12), max_steps=100_000)
    ref1, ref2 = _double_pendulum_reference(th, w, m1, m2, l1, l2, ts)
    np.testing.assert_allclose(traj.x[:, 1], ref1, atol=1e-6)
    np.testing.assert_allclose(traj.x[:, 2], ref2, atol=1e-6)


def _bead(R=0.5):
    """A 0.2 kg bead on a circular wire of radius R about the origin (a world anchor: the
    constraint c = |x| - R of one particle), started at the side moving down at 1 m/s."""
    wire = jp.HardConstraint(lambda xs: jnp.sqrt(jnp.sum(xs[0] ** 2)) - R, jnp.array([0]))
    p = jp.Particles(jnp.array([[R, 0.0]]), jnp.array([[0.0, -1.0]]), m=0.2)
    return p, jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[wire])


@pytest.mark.parametrize("solver, c_max, e_max", [
    (diffrax.Tsit5(), 1e-9, 1e-9),                                   # 4th order, feedback only
    (jp.ProjectedSolver(jp.VelocityVerlet()), 1e-12, 1e-3),          # 2nd order, projected
    (jp.ProjectedSolver(jp.ImplicitMidpoint()), 1e-12, 1e-3),
    (jp.ImplicitMidpoint(), 1e-5, 1e-3),
], ids=["tsit5", "projected-verlet", "projected-implicit-midpoint", "implicit-midpoint"])
def test_bead_on_a_wire_stays_on_it_and_keeps_its_energy(x64, solver, c_max, e_max):
    # 10^4 steps of 1 ms. The constraint force does no work: the energy is conserved, and the
    # bead stays on the wire (|c| = ||x| - R|) to the solver's or the projection's precision.
    R = 0.5
    p, system = _bead(R)
    ts = jnp.linspace(0.0, 10.0, 1001)
    # (project=False: each solver's own drift; a ProjectedSolver passed projects all the same.)
    traj = jp.simulate(system, p, t1=10.0, dt=1e-3, solver=solver, saveat=ts, project=False)
    c = np.abs(np.linalg.norm(np.asarray(traj.x[:, 0]), axis=1) - R)
    energy = 0.5 * 0.2 * np.sum(np.asarray(traj.v[:, 0]) ** 2, axis=1) + 0.2 * G * np.asarray(traj.x[:, 0, 1])
    assert c.max() < c_max
    assert np.abs(energy - energy[0]).max() < e_max * energy[0]
    # The bead went around: from the side, at 1 m/s it swings up to 5 cm above the start.
    np.testing.assert_allclose(np.asarray(traj.x[:, 0, 1]).max(), 1.0 / (2 * G), rtol=1e-3)


def test_projection_holds_the_wire_in_float32():
    R = 0.5
    p, system = _bead(R)
    traj = jp.simulate(system, p, t1=10.0, dt=1e-3, solver=jp.ProjectedSolver(jp.VelocityVerlet()),
                       saveat=jnp.linspace(0.0, 10.0, 101))
    assert traj.x.dtype == jnp.float32
    assert np.abs(np.linalg.norm(np.asarray(traj.x[:, 0]), axis=1) - R).max() < 1e-6


def test_redundant_rods_give_a_rigid_body_without_nan(x64):
    # A square of four particles braced by both diagonals: six rods on eight coordinates, of
    # which only five are independent (a rigid body in the plane keeps three), so J W Jᵀ is
    # singular and the multipliers are the least-squares, minimum-norm solution. Thrown
    # spinning, it stays rigid; the rods' forces are internal, so its centre of mass falls
    # freely (x = x0 + v0 t + g t²/2), and its angular momentum about the centre is constant.
    a = 0.3
    x = jnp.array([[0.0, 0.0], [a, 0.0], [a, a], [0.0, a]])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2], [1, 3]])
    lengths = np.linalg.norm(np.asarray(x)[pairs[:, 0]] - np.asarray(x)[pairs[:, 1]], axis=1)
    rods = [jp.HardConstraint(jp.Distance(jnp.asarray(lengths)), jnp.asarray(pairs))]  # (one length a rod)
    omega, v0 = 3.0, jnp.array([0.5, 2.0])  # spin (rad/s) about the centre, and a throw (m/s)
    centre = x.mean(axis=0)
    v = v0 + omega * jnp.stack([-(x[:, 1] - centre[1]), x[:, 0] - centre[0]], axis=1)
    m = jnp.array([0.1, 0.2, 0.3, 0.4])
    p = jp.Particles(x, v, m=m)
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=rods)
    lams = system.multipliers(p)
    assert all(np.all(np.isfinite(lam)) for lam in lams)
    ts = jnp.linspace(0.0, 1.0, 11)
    traj = jp.simulate(system, p, t1=1.0, dt=1e-3, solver=diffrax.Tsit5(), saveat=ts)
    xs = np.asarray(traj.x)
    np.testing.assert_allclose(np.linalg.norm(xs[:, pairs[:, 0]] - xs[:, pairs[:, 1]], axis=-1),
                               np.broadcast_to(lengths, (11, 6)), atol=1e-9)
    com = np.einsum("n,tnd->td", np.asarray(m), xs) / float(m.sum())
    com0, vcom0, t = np.asarray(m @ x / m.sum()), np.asarray(m @ v / m.sum()), np.asarray(ts)[:, None]
    np.testing.assert_allclose(com, com0 + vcom0 * t + 0.5 * np.array([0.0, -G]) * t**2, atol=1e-9)
    rel, vel = xs - com[:, None], np.asarray(traj.v) - np.einsum("n,tnd->td", np.asarray(m), np.asarray(traj.v))[:, None] / float(m.sum())
    spin = np.einsum("n,tn->t", np.asarray(m), rel[..., 0] * vel[..., 1] - rel[..., 1] * vel[..., 0])
    np.testing.assert_allclose(spin, spin[0], rtol=1e-9)
    # Matrix-free least squares (LSMR) gives the same motion as the dense SVD.
    lsmr = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=rods, constraint_solver=lx.LSMR(rtol=1e-12, atol=1e-12))
    np.testing.assert_allclose(jp.simulate(lsmr, p, t1=1.0, dt=1e-3, solver=diffrax.Tsit5(), saveat=ts).x, xs, atol=1e-8)
    # Through the pseudo-inverse of the singular J W Jᵀ the gradient is finite, and it is the
    # central difference (a rod made longer than its braces allow: least-squares motion).
    longer = lambda r: eqx.tree_at(lambda s: s.constraints[0].fn.r, system, system.constraints[0].fn.r.at[0].set(r))
    final = value_and_derivative(lambda r: jnp.sum(jp.simulate(longer(r), p, t1=0.1, dt=1e-2).x[-1]))
    r = jnp.asarray(lengths[0])
    np.testing.assert_allclose(final(r)[1], (final(r + 1e-6)[0] - final(r - 1e-6)[0]) / 2e-6, rtol=1e-6)


def _braced_sheet(side=8, a=0.05):
    """A flat `side` x `side` sheet in the z = 0 plane of 3-d space, braced by rods along its
    edges and both diagonals of every cell: its positions `(N, 3)` and rods `(M, 2)`, the
    edge rods first."""
    ij = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 2)
    x = np.concatenate([ij * a, np.zeros((side * side, 1))], axis=1)
    rods = np.array([(i * side + j, (i + di) * side + j + dj) for i in range(side) for j in range(side)
                     for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)) if 0 <= i + di < side and 0 <= j + dj < side])
    edge = np.isclose(np.linalg.norm(x[rods[:, 0]] - x[rods[:, 1]], axis=1), a)
    return x, np.concatenate([rods[edge], rods[~edge]]), int(edge.sum())


def test_a_braced_cloth_swings_as_a_rigid_plate_about_its_pin(x64):
    # An 8 x 8 cloth in the plane held by rigid rods along its edges and both diagonals of every
    # cell: 210 scalar constraints on 128 coordinates, so J W Jᵀ is singular and, beyond the
    # 128 constraints solved densely, the default is matrix-free least squares (LSMR on the
    # factor J W^½). Pinned at one corner, it is a rigid plate: a compound pendulum of moment of
    # inertia I = Σ m r² about the pin, whose angle ψ of the centre of mass from the downward
    # vertical obeys ψ'' = -(M g d / I) sin ψ (solved by scipy). At rest, every particle
    # accelerates as a_i = ψ''(0) ẑ × r_i.
    side, a = 8, 0.05
    x, rods, n_edge = _braced_sheet(side, a)
    x = x[:, :2]
    build = lambda: jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[
        jp.HardConstraint(jp.Distance(a), jnp.asarray(rods[:n_edge])),
        jp.HardConstraint(jp.Distance(a * np.sqrt(2)), jnp.asarray(rods[n_edge:]))])
    m = 0.01
    p = jp.Particles(jnp.asarray(x), m=m, pinned=[0])
    system = build()
    M, I = m * (side**2 - 1), m * np.sum(x**2)
    com = m * x.sum(axis=0) / M
    d, psi0 = np.linalg.norm(com), np.arctan2(com[0], -com[1])
    accel = (system.force(p) + system.constraint_force(p)) / m
    alpha0 = -M * G * d / I * np.sin(psi0)
    np.testing.assert_allclose(accel[1:], alpha0 * np.stack([-x[1:, 1], x[1:, 0]], axis=1), rtol=1e-8, atol=1e-8)
    # The same plate in motion for 0.3 s: rigid, and turned by the pendulum's angle.
    ts = np.linspace(0.0, 0.3, 4)
    ref = solve_ivp(lambda t, y: [y[1], -M * G * d / I * np.sin(y[0])], (0.0, 0.3), [psi0, 0.0], t_eval=ts,
                    method="DOP853", rtol=1e-12, atol=1e-12)
    traj = jp.simulate(system, p, t1=0.3, dt=1e-2, solver=diffrax.Tsit5(), saveat=jnp.asarray(ts))
    turn = ref.y[0] - psi0
    rotation = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
    np.testing.assert_allclose(traj.x, np.einsum("tij,nj->tni", rotation, x), atol=1e-8)
    # In float32 the default is the same least squares, on the factor J W^½ (whose condition
    # number float32 carries): to 1e-3 of the largest.
    with jax.enable_x64(False):
        p32, system32 = jp.Particles(jnp.asarray(x, jnp.float32), m=m, pinned=[0]), build()
        accel32 = (system32.force(p32) + system32.constraint_force(p32)) / m
        assert accel32.dtype == jnp.float32
        expected = alpha0 * np.stack([-x[1:, 1], x[1:, 0]], axis=1)
        assert np.max(np.abs(np.asarray(accel32[1:]) - expected)) < 1e-3 * np.max(np.abs(expected))


def _rod_multipliers(x, v, f, w, rods, lengths, ks, kd):
    """The least-squares, minimum-norm multipliers of rigid rods and their force `(N, d)`,
    assembled in numpy from the rods' closed forms: `J`'s row is `∓û` at the rod's ends,
    `J̇ ẋ = (|v_ij|² - (û · v_ij)²) / |x_ij|`; solved by `numpy.linalg.lstsq`. Also the part
    of the right-hand side that no multipliers can meet, relative to it."""
    d = x[rods[:, 1]] - x[rods[:, 0]]
    dist = np.linalg.norm(d, axis=1)
    u = d / dist[:, None]
    J = np.zeros((len(rods), x.size))
    for k, (i, j) in enumerate(rods):
        J[k, 3 * i:3 * i + 3], J[k, 3 * j:3 * j + 3] = -u[k], u[k]
    vij = v[rods[:, 1]] - v[rods[:, 0]]
    jdot_v = (np.sum(vij**2, 1) - np.sum(vij * u, 1) ** 2) / dist
    W = np.repeat(w, 3)
    b = -jdot_v - J @ (W * f.ravel()) - ks * (dist - lengths) - kd * (J @ v.ravel())
    A = (J * W) @ J.T
    lam = np.linalg.lstsq(A, b, rcond=1e-10)[0]
    return lam, (J.T @ lam).reshape(x.shape), np.linalg.norm(A @ lam - b) / np.linalg.norm(b)


def test_a_flat_braced_sheet_moving_out_of_its_plane_gets_least_squares_multipliers(x64):
    # A flat braced 8 x 8 sheet in 3-d (210 rods on 192 coordinates: beyond the 128 solved
    # densely, the default is LSMR on the factor J W^½), pinned at a corner, bending out of its
    # plane. Every out-of-plane velocity keeps the lengths to first order, so the rods' J̇ ẋ
    # cannot all be met: the right-hand side is outside the range of J W Jᵀ. The multipliers
    # are the least-squares, minimum-norm ones, checked against numpy's lstsq on the rods'
    # closed-form J, in float64 and float32; conjugate gradients fail there (reported as NaN).
    x, rods, n_edge = _braced_sheet()
    a, m = 0.05, 0.01
    v = np.zeros_like(x)
    v[:, 2] = 0.1 + 0.3 * ((x[:, 0] - 0.17) ** 2 + 0.5 * (x[:, 1] - 0.1) ** 2) / a
    f = np.zeros_like(x)
    f[:, 2] = -m * G
    w = np.full(len(x), 1 / m)
    w[0] = 0.0
    lengths = np.linalg.norm(x[rods[:, 1]] - x[rods[:, 0]], axis=1)
    ks, kd = 100.0, 20.0  # HardConstraint's default feedback gains
    lam_ref, force_ref, unmet = _rod_multipliers(x, v, f, w, rods, lengths, ks, kd)
    assert unmet > 0.1  # truly out of range: 16 % of the right-hand side cannot be met

    def build(dtype, solver=None):
        rod = lambda r, rows: jp.HardConstraint(jp.Distance(jnp.asarray(r, dtype)), jnp.asarray(rows))
        system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -G], dtype))], constraint_solver=solver,
                           constraints=[rod(a, rods[:n_edge]), rod(a * np.sqrt(2), rods[n_edge:])])
        return system, jp.Particles(jnp.asarray(x, dtype), v=jnp.asarray(v, dtype), m=m, pinned=[0])

    for dtype, tol in ((jnp.float64, 1e-10), (jnp.float32, 1e-4)):
        with jax.enable_x64(dtype == jnp.float64):
            system, p = build(dtype)
            force, lam = system.constraint_force(p), jnp.concatenate(system.multipliers(p))
            assert force.dtype == dtype
            np.testing.assert_allclose(force, force_ref, atol=tol * np.max(np.abs(force_ref)))
            np.testing.assert_allclose(lam, lam_ref, atol=tol * np.max(np.abs(lam_ref)))
            # The vector field's accelerations take the first solve alone: W (Q + Q̂).
            accel_ref = w[:, None] * (f + force_ref)
            accel = system.acceleration(0.0, p.x, p.v, p.m, p.free)
            np.testing.assert_allclose(accel, accel_ref, atol=tol * np.max(np.abs(accel_ref)))
    system, p = build(jnp.float64, lx.CG(rtol=1e-8, atol=1e-8, max_steps=2000))
    assert not np.any(np.isfinite(system.constraint_force(p)))

    # Differentiable through both solves (lineax's rules for the pseudo-inverse): a weighted sum
    # of the forces against central differences of the numpy reference, in the velocities'
    # amplitude, the edge rods' length and the mass.
    weights = np.random.default_rng(0).normal(size=x.shape)

    def loss(q):
        s, r, mass = q
        system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -G]))], constraints=[
            jp.HardConstraint(jp.Distance(r), jnp.asarray(rods[:n_edge])),
            jp.HardConstraint(jp.Distance(a * np.sqrt(2)), jnp.asarray(rods[n_edge:]))])
        p = jp.Particles(jnp.asarray(x), v=s * jnp.asarray(v), m=mass, pinned=[0])
        return jnp.sum(system.constraint_force(p) * weights)

    def reference(q):
        s, r, mass = q
        ww = np.where(w > 0, 1 / mass, 0.0)
        fz = np.zeros_like(x)
        fz[:, 2] = -mass * G
        return np.sum(_rod_multipliers(x, s * v, fz, ww, rods, np.where(np.arange(len(rods)) < n_edge, r, lengths),
                                       ks, kd)[1] * weights)

    q = (1.0, a, m)
    grads = jax.jit(jax.grad(loss))(tuple(jnp.asarray(c) for c in q))
    for i, h in enumerate((1e-4, 1e-6, 1e-6)):
        at = lambda t: reference(tuple(c + t * h if j == i else c for j, c in enumerate(q)))
        np.testing.assert_allclose(grads[i], (at(1) - at(-1)) / (2 * h), rtol=1e-6)


def _rigid_bounce(r, m, u, e):
    """Newton's impact of a rigid body of point masses `m` at `r` (2-d), all moving at (0, -u),
    whose point 0 hits the floor (normal (0, 1)) with restitution e: an impulse P n at the
    contact with P = (1 + e) u / (1/M + (rho x n)^2 / I), rho the contact point from the centre
    of mass. Returns the centre of mass, its velocity after, the angular velocity, and the
    particles' velocities after."""
    M = m.sum()
    com = m @ r / M
    rho = r - com
    I = np.sum(m * np.sum(rho**2, axis=1))
    arm = rho[0, 0]  # rho x n
    P = (1 + e) * u / (1 / M + arm**2 / I)
    v_com, omega = np.array([0.0, -u + P / M]), arm * P / I
    return com, v_com, omega, v_com + omega * np.stack([-rho[:, 1], rho[:, 0]], axis=1)


@pytest.mark.parametrize("e", [1.0, 0.5])
def test_a_rigid_rod_bounces_off_the_floor_as_a_rigid_body(x64, e):
    # A rod (two masses joined by a HardConstraint) falls tilted at 30 degrees, without rotating
    # and without gravity, onto a floor; its low end hits it with the lecture's hard contact
    # (restitution e). The rod and the contact's impulses are solved together, so it bounces as
    # a rigid body (Newton's impact law): an impulse P n at the contact with
    # P = (1 + e) u / (1/M + (rho x n)^2 / I) (rho the contact point from the centre of mass),
    # the centre of mass leaving at -u + P/M and the rod turning at omega = (rho x n) P / I. With
    # e = 1 its kinetic energy is kept. No external force acts afterwards: the centre of mass
    # moves in a straight line.
    L, u, h, theta = 0.5, 1.0, 1e-3, np.pi / 6
    m = np.array([0.3, 0.1])
    x = np.array([[0.0, 0.4 * u * h], [L * np.cos(theta), 0.4 * u * h + L * np.sin(theta)]])
    p = jp.Particles(jnp.asarray(x), jnp.asarray([[0.0, -u], [0.0, -u]]), m=jnp.asarray(m))
    floor = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=e)
    system = jp.System([], colliders=[floor], constraints=[jp.HardConstraint(jp.Distance(L), jnp.array([0, 1]))])
    ts = jnp.array([h, 0.2])
    traj = jp.simulate(system, p, t1=0.2, dt=h, contact=jp.HardContact(), saveat=ts)
    # Where the impulse acted: after the step, with the low end put back on the floor.
    com, v_com, omega, expected = _rigid_bounce(np.asarray(traj.x[0]), m, u, e)
    np.testing.assert_allclose(traj.v[0], expected, atol=1e-10)
    if e == 1.0:
        np.testing.assert_allclose(0.5 * np.sum(m[:, None] * np.asarray(traj.v[0]) ** 2), 0.5 * m.sum() * u**2, rtol=1e-10)
    np.testing.assert_allclose(m @ np.asarray(traj.x[1]) / m.sum(), com + v_com * (0.2 - h), atol=1e-10)
    if e == 0.5:
        # The derivative through the impulses: the centre of mass's height at 0.2 s grows with
        # the restitution as (0.2 - h) u / (1 + M (rho x n)^2 / I), by the closed form.
        height = lambda e: m @ jp.simulate(eqx.tree_at(lambda s: s.colliders[0].contact.restitution, system, e), p,
                                           t1=0.2, dt=h, contact=jp.HardContact()).x[-1, :, 1] / m.sum()
        rho = np.asarray(traj.x[0]) - com
        inertia = np.sum(m * np.sum(rho**2, axis=1))
        np.testing.assert_allclose(jax.grad(height)(jnp.asarray(e)), (0.2 - h) * u / (1 + m.sum() * rho[0, 0]**2 / inertia),
                                   rtol=1e-9)
    # The length to 1 mm: the first-order step's drift on the turning rod and the low end put
    # back onto the floor at the impact (0.6 mm), pulled back by the feedback gains.
    assert abs(float(jnp.linalg.norm(traj.x[1, 1] - traj.x[1, 0])) - L) < 1e-3


def test_a_braced_plate_bounces_as_a_rigid_body_and_stays_projected(x64):
    # The braced 8 x 8 plate in 2-d (210 rods on 128 coordinates; with the floor's 64 contact
    # rows, the impulses are solved by least squares on the factor, its one solve for the
    # motion): tilted by 30 degrees, falling without rotating onto the floor, its corner 0
    # hits first and it bounces as the rigid body it is (Newton's impact law, `_rigid_bounce`).
    x, rods, n_edge = _braced_sheet()
    a, u, h, e, m, theta = 0.05, 1.0, 1e-3, 0.5, 0.01, np.pi / 6
    turn = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    x = x[:, :2] @ turn.T + np.array([0.0, 0.4 * u * h])
    constraints = [jp.HardConstraint(jp.Distance(a), jnp.asarray(rods[:n_edge])),
                   jp.HardConstraint(jp.Distance(a * np.sqrt(2)), jnp.asarray(rods[n_edge:]))]
    floor = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=e)
    p = jp.Particles(jnp.asarray(x), jnp.broadcast_to(jnp.array([0.0, -u]), x.shape), m=m)
    lengths = np.linalg.norm(x[rods[:, 1]] - x[rods[:, 0]], axis=1)
    bounce = lambda **kw: jp.simulate(jp.System([], colliders=[floor], constraints=constraints), p, t1=h, dt=h,
                                      contact=jp.HardContact(), saveat=jnp.array([h]), **kw)
    traj = bounce(project=False)  # the impulses alone: Newton's law
    expected = _rigid_bounce(np.asarray(traj.x[0]), np.full(len(x), m), u, e)[3]
    np.testing.assert_allclose(traj.v[0], expected, atol=1e-8)
    # The corner put back onto the floor leaves the unprojected step's edge rods stretched; by
    # default the step is projected back onto the rods (positions, then velocities): lengths to
    # the least squares' tolerance (1.8e-12 relative), and a rigid motion, every rod's rate
    # (x_j - x_i).(v_j - v_i) zero.
    xs = lambda t: np.asarray(t.x[0])
    length_error = lambda t: np.max(np.abs(np.linalg.norm(xs(t)[rods[:, 1]] - xs(t)[rods[:, 0]], axis=-1) - lengths))
    projected = bounce()
    assert length_error(projected) < 1e-10 < length_error(traj)
    v1 = np.asarray(projected.v[0])
    rates = np.sum((xs(projected)[rods[:, 1]] - xs(projected)[rods[:, 0]]) * (v1[rods[:, 1]] - v1[rods[:, 0]]), axis=-1)
    assert np.max(np.abs(rates)) < 1e-10
    # Pinned at corner 0 and swinging under gravity with each step projected (Gauss-Newton steps
    # on the factor): every rod keeps its length to 1e-12 m over 0.1 s of symplectic Euler.
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=constraints)
    traj = jp.simulate(system, jp.Particles(jnp.asarray(x), m=m, pinned=[0]), t1=0.1, dt=1e-3,
                       solver=jp.ProjectedSolver(jp.SymplecticEuler()), saveat=jnp.array([0.05, 0.1]))
    drift = np.linalg.norm(np.asarray(traj.x)[:, rods[:, 1]] - np.asarray(traj.x)[:, rods[:, 0]], axis=-1) - lengths
    assert np.max(np.abs(drift)) < 1e-12


def test_a_rigid_rod_bounces_as_a_rigid_body_with_exact_impacts(x64):
    # The same tilted rod with event-located impacts: the impact is found where the low end
    # meets the floor, the rod is exactly rigid there, and afterwards, with no force acting, it
    # flies as a rigid body: its centre of mass in a straight line at the impact's velocity, and
    # the rod turning at the impact's angular velocity, both closed forms.
    L, u, e, theta, y0 = 0.5, 1.0, 0.8, np.pi / 6, 0.05
    m = np.array([0.3, 0.1])
    x = np.array([[0.0, y0], [L * np.cos(theta), y0 + L * np.sin(theta)]])
    p = jp.Particles(jnp.asarray(x), jnp.asarray([[0.0, -u], [0.0, -u]]), m=jnp.asarray(m))
    floor = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=e)
    system = jp.System([], colliders=[floor], constraints=[jp.HardConstraint(jp.Distance(L), jnp.array([0, 1]))])
    t_hit, t = y0 / u, 0.15
    traj = jp.simulate(system, p, t1=t, dt=1e-3, contact=jp.ExactImpacts(max_impacts=2), saveat=jnp.array([t]))
    com, v_com, omega, _ = _rigid_bounce(x - np.array([0.0, y0]), m, u, e)
    np.testing.assert_allclose(float(traj.impacts[0]), t_hit, rtol=1e-9)
    xs = np.asarray(traj.x[0])
    np.testing.assert_allclose(m @ xs / m.sum(), com + v_com * (t - t_hit), atol=1e-7)
    d = xs[1] - xs[0]
    np.testing.assert_allclose(np.arctan2(d[1], d[0]), theta + omega * (t - t_hit), atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(d), L, atol=1e-7)


def test_matrix_free_multipliers_equal_the_dense_solve_on_a_long_rope(x64):
    # 150 rigid links (more than the 128 solved densely by default): conjugate gradients on
    # J W Jᵀ, matrix-free and preconditioned by its band, against the dense SVD solve of the
    # same system; and the derivative of the height of the links near the pin (which swing down
    # about it) with respect to the link length, through the preconditioned solves, against
    # central differences, and for the same loss scaled far down.
    n = 151
    x = jnp.stack([0.02 * jnp.arange(n), jnp.zeros(n)], axis=1)
    p = jp.Particles(x, m=0.01, pinned=[0])
    forces = [jp.Gravity(jnp.array([0.0, -G]))]
    pairs = jnp.stack([jnp.arange(n - 1), jnp.arange(1, n)], axis=1)

    def run(link, solver=None):
        system = jp.System(forces, constraints=[jp.HardConstraint(jp.Distance(link), pairs)], constraint_solver=solver)
        return jp.simulate(system, eqx.tree_at(lambda q: q.x, p, p.x * link / 0.02), t1=0.1, dt=1e-3,
                           solver=jp.VelocityVerlet()).x[-1]

    def height(link, scale):  # (the motion as auxiliary output; the loss's scale an argument)
        x = run(link)
        return scale * jnp.sum(x[:20, 1]), x

    # One program for the motion, the gradient and the differences' values.
    both = jax.jit(jax.value_and_grad(height, has_aux=True))
    (_, free), grad = both(0.02, 1.0)
    np.testing.assert_allclose(free, run(0.02, lx.SVD()), atol=1e-9)
    assert float(jnp.min(free[1:, 1])) < -1e-3  # it fell
    e = 1e-6
    value = lambda link: both(link, 1.0)[0][0]
    assert abs(float(grad)) > 1.0
    np.testing.assert_allclose(grad, (value(0.02 + e) - value(0.02 - e)) / (2 * e), rtol=1e-6)
    # The derivative is linear in the loss, and the reverse pass's solves, whose right-hand
    # sides are its cotangents, stop relative to those: a loss 2^-40 times smaller (far below
    # the solves' atol) has its gradient scaled by 2^-40, not truncated to 0.
    tiny = both(0.02, 2.0**-40)[1]
    np.testing.assert_allclose(tiny * 2.0**40, grad, rtol=1e-12)


def _thousand_link_rope(hanging: bool):
    """1001 particles of 10 g on 1000 rigid links of 1 cm, pinned at the first: hanging straight
    down at rest, or lying horizontal and swinging with velocities sin(0.1 k) across it."""
    n, link = 1001, 0.01
    k = jnp.arange(n)
    if hanging:
        x, v = jnp.stack([jnp.zeros(n), -link * k], axis=1), jnp.zeros((n, 2))
    else:
        x, v = jnp.stack([link * k, jnp.zeros(n)], axis=1), jnp.stack([jnp.zeros(n), jnp.sin(0.1 * k)], axis=1)
    links = jp.HardConstraint(jp.Distance(link), jnp.stack([k[:-1], k[1:]], axis=1))
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[links])
    return system, jp.Particles(x, v, m=0.01, pinned=[0])


def _rope_multipliers(hanging):
    system, p = _thousand_link_rope(hanging)
    return np.asarray(jax.jit(lambda p: system.multipliers(p)[0])(p), dtype=np.float64), system, p


def test_a_thousand_link_rope_holds_in_float32_and_float64():
    # A chain's J W Jᵀ is tridiagonal, its condition number of order n² (1e6 here): conjugate
    # gradients preconditioned by its own band factorisation. Hanging at rest, every link
    # carries the weight of the 1000 - k particles below it, T_k = m g (1000 - k), and λ = -T;
    # swinging, the float32 multipliers match float64's, and the accelerations they give keep
    # every link's length (C̈ = 0) to float32's rounding.
    tension = 0.01 * G * (1000 - np.arange(1000))
    lam32, _, _ = _rope_multipliers(hanging=True)
    np.testing.assert_allclose(-lam32, tension, rtol=0, atol=1e-4 * tension.max())
    swing32, system, p = _rope_multipliers(hanging=False)
    with jax.enable_x64(True):
        lam64, _, _ = _rope_multipliers(hanging=True)
        np.testing.assert_allclose(-lam64, tension, rtol=1e-10, atol=1e-10 * tension.max())
        swing64, _, _ = _rope_multipliers(hanging=False)
    assert np.all(np.isfinite(swing32))
    np.testing.assert_allclose(swing32, swing64, rtol=0, atol=1e-3 * np.abs(swing64).max())
    # C̈ = J a + J̇ ẋ for the float32 accelerations: zero to float32's rounding of the largest
    # term of an acceleration, a link's pull |λ|/m (tensions reach 2.5 kN on 10 g particles:
    # 2.5e5 m/s², where neighbouring pulls nearly cancel).
    a = jax.jit(lambda p: system.acceleration(0.0, p.x, p.v, p.m, p.free))(p)
    values = lambda x: system.constraints[0].values(x)
    c_ddot = jax.jvp(lambda x: jax.jvp(values, (x,), (p.v,))[1], (p.x,), (p.v,))[1] + jax.jvp(values, (p.x,), (a,))[1]
    assert float(jnp.max(jnp.abs(c_ddot))) < 1e-5 * np.abs(swing32).max() / 0.01


def test_stiff_springs_converge_to_rigid_rods(x64):
    # A three-link chain hung from a pin and swinging: springs of stiffness k in place of the
    # rods approach the rigid chain as k grows, the gap falling about as 1/k (the stretch m g / k).
    n, link = 4, 0.25
    x = jnp.stack([link * jnp.arange(n), jnp.zeros(n)], axis=1)
    pairs = jnp.stack([jnp.arange(n - 1), jnp.arange(1, n)], axis=1)
    p = jp.Particles(x, m=0.1, pinned=[0])
    gravity = jp.Gravity(jnp.array([0.0, -G]))
    ts = jnp.linspace(0.0, 0.5, 11)
    rigid = jp.simulate(jp.System([gravity], constraints=[jp.HardConstraint(jp.Distance(link), pairs)]), p, t1=0.5, dt=1e-4,
                        solver=diffrax.Tsit5(), saveat=ts)
    gaps = []
    for k in (1e3, 1e4, 1e5):
        springy = jp.simulate(jp.System([gravity, jp.Springs(pairs, k, 0.0, link)]), p, t1=0.5, dt=1e-4,
                              solver=diffrax.Tsit5(), saveat=ts)
        gaps.append(float(jnp.max(jnp.abs(springy.x - rigid.x))))
    assert gaps[0] > 5 * gaps[1] > 25 * gaps[2], gaps


def _swing_loss(params):
    length, mass, v0 = params
    p = jp.Particles(jnp.stack([jnp.zeros(2), jnp.array([length * 0.6, -length * 0.8])]),
                     jnp.stack([jnp.zeros(2), v0]), m=jnp.stack([jnp.array(1.0), mass]), pinned=[0])
    system = jp.System([jp.Gravity(jnp.array([0.0, -G])), jp.Drag(0.05)],
                       constraints=[jp.HardConstraint(jp.Distance(length), jnp.array([0, 1]))])
    traj = jp.simulate(system, p, t1=0.6, dt=0.01, solver=diffrax.Tsit5(), saveat=jnp.array([0.3, 0.6]))
    return jnp.sum(traj.x[:, 1] * jnp.array([1.0, 0.5])) + jnp.sum(traj.v[-1, 1] ** 2)


def test_gradients_match_central_differences(x64):
    # Rod length, bob mass (drag makes the motion depend on it) and initial velocity, through
    # the multipliers' dense solve (lineax's implicit rule), with the system built inside jit.
    params = (jnp.array(0.9), jnp.array(0.3), jnp.array([0.4, 0.3]))
    both = value_and_derivative(_swing_loss)
    grads = both(params)[1]
    # Batched over two initial velocities with vmap: the first equals the unbatched gradient.
    batched = jax.jit(jax.vmap(jax.grad(_swing_loss), in_axes=((None, None, 0),)))(
        (params[0], params[1], jnp.stack([params[2], -params[2]])))
    for a, b in zip(batched, grads):
        np.testing.assert_allclose(a[0], b, rtol=1e-12)
    f = lambda params: both(params)[0]
    for i, e in ((0, 1e-3), (1, 1e-3)):
        at = lambda s: float(f(tuple(q + s * e if j == i else q for j, q in enumerate(params))))
        np.testing.assert_allclose(grads[i], (-at(2) + 8 * at(1) - 8 * at(-1) + at(-2)) / (12 * e), rtol=1e-6)
    for a in range(2):
        e = 1e-3 * jnp.eye(2)[a]
        at = lambda s: float(f((params[0], params[1], params[2] + s * e)))
        np.testing.assert_allclose(grads[2][a], (-at(2) + 8 * at(1) - 8 * at(-1) + at(-2)) / 12e-3, rtol=1e-6)


def test_bad_constraints_raise_value_errors_naming_the_field():
    x = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    gravity = jp.Gravity(jnp.array([0.0, -G]))
    cases = [
        (lambda: jp.HardConstraint(jp.Distance(1.0), jnp.array([0, 3])), jp.Particles(x), "HardConstraint.indices"),
        (lambda: jp.HardConstraint(jp.Distance(1.0), jnp.array([[0, 1, 2]]).reshape(1, 1, 3)), None, "HardConstraint.indices"),
        (lambda: jp.HardConstraint(jp.Distance(1.0), jnp.array([0, 1]), stiffness=-1.0), None, "HardConstraint.stiffness"),
        (lambda: jp.HardConstraint(jp.Distance(1.0), jnp.array([[0, 1], [1, 2]]), damping=jnp.ones(3)), None, "HardConstraint.damping"),
        (lambda: jp.HardConstraint("not a function", jnp.array([0, 1])), None, "HardConstraint.fn"),
        # a c of the wrong kind: written for 3-d positions, integer output
        (lambda: jp.HardConstraint(lambda xs: xs[0] @ jnp.ones(3) - 1.0, jnp.array([0, 1])), jp.Particles(x), "HardConstraint.fn"),
        (lambda: jp.HardConstraint(lambda xs: jnp.int32(1), jnp.array([0, 1])), jp.Particles(x), "HardConstraint.fn"),
        # inconsistent: both particles pinned, 1 m apart, told to be 0.5 m apart
        (lambda: jp.HardConstraint(jp.Distance(0.5), jnp.array([0, 1])), jp.Particles(x, pinned=[0, 1]), "only pinned"),
    ]
    for build, particles, message in cases:
        with pytest.raises(ValueError, match=message):
            system = jp.System([gravity], constraints=[build()])
            system.force(particles)
    # A Distance's length is a scalar or one per row; any other shape names the field.
    for indices, r, want in (([[0, 1], [1, 2]], jnp.ones(3), r"a scalar or one per row, \(2,\)"), ([0, 1], jnp.ones(2), "one constraint, so a scalar")):
        for cls, args in ((jp.HardConstraint, ()), (jp.Constraint, (10.0,))):
            with pytest.raises(ValueError, match=f"{cls.__name__}.fn: Distance.r has shape .*expected {want}"):
                cls(jp.Distance(r), indices, *args)
    with pytest.raises(ValueError, match=r"System.constraints\[0\]"):
        jp.System([gravity], constraints=[jp.Constraint(jp.Distance(1.0), jnp.array([0, 1]), 10.0)])
    with pytest.raises(ValueError, match="System.constraint_solver"):
        jp.System([gravity], constraints=[], constraint_solver="svd")
    with pytest.raises(ValueError, match="ProjectedSolver.iterations"):
        jp.ProjectedSolver(jp.SymplecticEuler(), iterations=0)


def test_an_unconverged_multiplier_solve_is_a_failure_raised_or_returned():
    # Conjugate gradients allowed one iteration on a three-link chain: the multipliers are NaN,
    # the state non-finite, reported like every other failure.
    n, link = 4, 0.25
    pairs = jnp.stack([jnp.arange(n - 1), jnp.arange(1, n)], axis=1)
    p = jp.Particles(jnp.stack([link * jnp.arange(n), jnp.zeros(n)], axis=1), m=0.1, pinned=[0])
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[jp.HardConstraint(jp.Distance(link), pairs)],
                       constraint_solver=lx.CG(rtol=1e-9, atol=1e-9, max_steps=1))
    with pytest.raises(Exception, match="non-finite"):
        jax.jit(lambda s: jp.simulate(s, p, t1=0.1, dt=1e-3, solver=jp.VelocityVerlet()).x)(system).block_until_ready()
    traj = jp.simulate(system, p, t1=0.1, dt=1e-3, solver=jp.VelocityVerlet(), throw=False)
    assert traj.result == diffrax.RESULTS.nonfinite


def test_one_length_per_row_holds_each_rod_at_its_own_length():
    # One HardConstraint of two rods of different lengths, Distance(r) with r (2,) like Springs'
    # rest lengths: each rod holds its own length (not their mean), and the penalty Constraint
    # with the same per-row lengths has the energy of the two constraints written separately.
    lengths = jnp.array([0.985, 0.721])
    x = jnp.array([[0.0, 0.0], [0.985, 0.0], [0.985, -0.721]])
    p = jp.Particles(x, m=1.0, pinned=[0])
    rods = jp.HardConstraint(jp.Distance(lengths), [[0, 1], [1, 2]])
    traj = jp.simulate(jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[rods]), p, t1=1.0, dt=1e-3)
    np.testing.assert_allclose(np.linalg.norm(np.diff(np.asarray(traj.x[-1]), axis=0), axis=1), lengths, atol=1e-6)
    moved = x + jnp.array([[0.0, 0.0], [0.1, 0.05], [-0.2, 0.3]])
    q = jp.Particles(moved, m=1.0)
    both = jp.System([jp.Constraint(jp.Distance(lengths), [[0, 1], [1, 2]], 10.0)]).potential_energy(q)
    apart = jp.System([jp.Constraint(jp.Distance(0.985), [0, 1], 10.0),
                       jp.Constraint(jp.Distance(0.721), [1, 2], 10.0)]).potential_energy(q)
    np.testing.assert_allclose(both, apart, rtol=1e-6)


def test_a_start_off_the_constraint_warns_with_how_far():
    # A bead 2 cm off its wire of radius 0.5 m, then moving across it: each warns, naming |c|
    # and |dc/dt|; a start on the wire, moving along it, does not.
    wire = jp.HardConstraint(lambda xs: jnp.sqrt(jnp.sum(xs[0] ** 2)) - 0.5, jnp.array([0]))
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], constraints=[wire])
    off = jp.Particles(jnp.array([[0.52, 0.0]]), jnp.array([[0.0, -1.0]]), m=0.2)
    with pytest.warns(UserWarning, match=r"max \|c\| = 0.02"):
        jp.simulate(system, off, t1=0.01, dt=1e-3)
    across = jp.Particles(jnp.array([[0.5, 0.0]]), jnp.array([[0.3, -1.0]]), m=0.2)
    with pytest.warns(UserWarning, match=r"max \|dc/dt\| = 0.3"):
        jp.simulate(system, across, t1=0.01, dt=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jp.simulate(system, jp.Particles(jnp.array([[0.5, 0.0]]), jnp.array([[0.0, -1.0]]), m=0.2), t1=0.01, dt=1e-3)
