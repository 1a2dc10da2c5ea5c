"""Particle–particle contact: the neighbour list against brute force, soft spheres' physics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp


def _brute_pairs(x, r):
    x = np.asarray(x, float)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    i, j = np.nonzero(np.triu(d < r, 1))
    return set(zip(i.tolist(), j.tolist()))


def _pairs(nl):
    return {tuple(r) for r, m in zip(np.asarray(nl.pairs).tolist(), np.asarray(nl.mask)) if m}


@pytest.mark.parametrize("dim", [2, 3])
def test_neighbor_list_finds_exactly_the_brute_force_pairs(dim):
    p, _ = jp.scenes.cloud(n=1500, radius=0.5, dim=dim, center=(0.0,) * dim, seed=dim)
    nl = jp.neighbor_list(p.x, 0.04, skin=0.01)
    assert not bool(nl.overflow)
    assert _pairs(nl) == _brute_pairs(p.x, 0.05)
    # moved by more than skin/2: update rebuilds, under jit, to the brute-force set at the new positions
    x2 = p.x + 0.2 * jnp.asarray(np.random.default_rng(0).normal(size=p.x.shape), p.x.dtype) * 0.05
    nl2 = jax.jit(lambda nl, x: nl.update(x))(nl, x2)
    assert bool(nl.needs_rebuild(x2)) and _pairs(nl2) == _brute_pairs(x2, 0.05)


def test_overflow_is_flagged_and_raises():
    p, _ = jp.scenes.cloud(n=400, radius=0.2, seed=0)
    nl = jp.neighbor_list(p.x, 0.05, capacity=10)
    assert bool(nl.overflow) and int(nl.count) > 10
    with pytest.raises(Exception, match="pairs were lost"):
        jax.block_until_ready(nl.check().mask)
    assert bool(jp.neighbor_list(p.x, 0.05, cell_capacity=1).overflow)
    with pytest.raises(ValueError, match="cutoff"):
        jp.SoftSpheres(jp.neighbor_list(p.x, 0.05), radius=0.05, stiffness=1.0)


def test_soft_sphere_forces_match_all_pairs_and_are_minus_grad_of_the_energy(x64):
    p, _ = jp.scenes.cloud(n=300, radius=0.2, seed=4)
    r, k = 0.03, 1e3
    contact = jp.SoftSpheres(jp.neighbor_list(p.x, 2 * r, skin=0.01), r, k)
    f = jp.System([contact]).force(p)
    x = np.asarray(p.x)
    ref = np.zeros_like(x)
    for i, j in _brute_pairs(x, 2 * r):
        l = x[i] - x[j]
        d = np.linalg.norm(l)
        ref[i] += k * (2 * r - d) * l / d
        ref[j] -= k * (2 * r - d) * l / d
    np.testing.assert_allclose(f, ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(f, -jax.grad(lambda x: contact.potential_energy(x, p.m, 0.0))(p.x), rtol=1e-10, atol=1e-10)


def test_head_on_collision_conserves_momentum_and_energy(x64):
    # Two soft spheres meet head-on; once apart their velocities are the elastic closed form.
    m1, m2, v1, v2 = 1.0, 2.0, 1.0, -0.5
    p = jp.Particles(jnp.array([[0.0, 0.0], [0.5, 0.0]]), jnp.array([[v1, 0.0], [v2, 0.0]]), m=jnp.array([m1, m2]))
    nl = jp.neighbor_list(p.x, 0.2, skin=0.2, lower=[-2.0, -2.0], upper=[2.0, 2.0])
    system = jp.System([jp.SoftSpheres(nl, 0.1, 1e4)])
    traj = jp.simulate_rebuilding(system, p, t1=1.0, dt=1e-4, chunk=100, solver=jp.VelocityVerlet())
    expected = [((m1 - m2) * v1 + 2 * m2 * v2) / (m1 + m2), ((m2 - m1) * v2 + 2 * m1 * v1) / (m1 + m2)]
    np.testing.assert_allclose(traj.v[-1, :, 0], expected, atol=1e-4)
    np.testing.assert_allclose(jnp.sum(p.m[:, None] * traj.v, axis=1), np.broadcast_to([m1 * v1 + m2 * v2, 0.0], (100, 2)), atol=1e-12)


def test_rebuilding_simulation_matches_a_fixed_all_pairs_list(x64):
    # A cloud falling into a box: chunked simulation with rebuilds equals one solve whose
    # "neighbour list" holds every pair (never stale).
    p, system = jp.scenes.cloud(n=60, radius=0.15, center=(0.0, 0.0, 0.2), speed=0.5, seed=2)
    box = jp.Box(jnp.array([0.0, 0.0, 0.2]), jnp.array([0.2, 0.2, 0.3]), inside=True, stiffness=1e4)
    r = 0.012
    nl = jp.neighbor_list(p.x, 2 * r, skin=0.06, capacity=1000, cell_capacity=60, lower=[-0.3, -0.3, -0.2], upper=[0.3, 0.3, 0.6])
    fast = jp.System(system.forces + (jp.SoftSpheres(nl, r, 500.0),), colliders=[box])
    everything = jp.neighbor_list(p.x, 10.0, capacity=60 * 59 // 2)
    slow = jp.System(system.forces + (jp.SoftSpheres(everything, r, 500.0),), colliders=[box])
    a = jp.simulate_rebuilding(fast, p, t1=0.3, dt=5e-4, chunk=5)  # speeds reach 4 m/s: 1 cm a chunk
    b = jp.simulate(slow, p, t1=0.3, dt=5e-4, saveat=a.ts)
    np.testing.assert_allclose(a.x, b.x, atol=1e-8)  # many-body contact amplifies round-off
    # A chunk too long for the skin is an error, not silently missed pairs.
    with pytest.raises(Exception, match="moved more than skin/2"):
        jax.block_until_ready(jp.simulate_rebuilding(fast, p, t1=0.3, dt=5e-4, chunk=300).x)


def test_contact_damping_takes_energy_only_during_contact(x64):
    # With damping the head-on collision loses kinetic energy (restitution < 1) but keeps
    # momentum; before contact nothing is dissipated.
    p = jp.Particles(jnp.array([[0.0, 0.0], [0.5, 0.0]]), jnp.array([[1.0, 0.0], [-0.5, 0.0]]), m=jnp.array([1.0, 2.0]))
    nl = jp.neighbor_list(p.x, 0.2, skin=0.2, lower=[-2.0, -2.0], upper=[2.0, 2.0])
    system = jp.System([jp.SoftSpheres(nl, 0.1, 1e4, damping=5.0)])
    traj = jp.simulate_rebuilding(system, p, t1=1.0, dt=1e-4, chunk=100, solver=jp.VelocityVerlet())
    ke = 0.5 * jnp.sum(p.m[:, None] * traj.v**2, axis=(1, 2))
    np.testing.assert_allclose(ke[0], 0.75, rtol=1e-12)  # t = 0.01 s: not yet touching
    assert float(ke[-1]) < 0.7
    np.testing.assert_allclose(jnp.sum(p.m[:, None] * traj.v[-1], axis=0), [0.0, 0.0], atol=1e-12)
