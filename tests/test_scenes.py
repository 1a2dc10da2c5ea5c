"""Scene builders: the structures they promise, and physics that holds for them."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp


def test_cloth_has_structural_shear_and_bend_springs_at_rest():
    nx, ny = 5, 4
    p, system = jp.scenes.cloth(nx=nx, ny=ny, shear=True, bend=True)
    springs = system.forces[1]
    expected = (nx - 1) * ny + nx * (ny - 1) + 2 * (nx - 1) * (ny - 1) + (nx - 2) * ny + nx * (ny - 2)
    assert springs.pairs.shape == (expected, 2)
    assert len({tuple(sorted(map(int, s))) for s in springs.pairs}) == expected  # no duplicates
    np.testing.assert_allclose(jp.System([springs]).force(p), 0.0, atol=1e-5)  # at rest length


def test_lattice_springs_join_all_26_neighbours_at_rest():
    nx, ny, nz = 3, 4, 2
    p, system = jp.scenes.lattice(nx, ny, nz, spacing=0.1)
    springs = system.forces[1]
    grid = np.rint(np.asarray(p.x) / 0.1).astype(int)
    # brute force: every pair of lattice points at Chebyshev distance 1
    brute = {(i, j) for i in range(p.n) for j in range(i + 1, p.n) if np.max(np.abs(grid[i] - grid[j])) == 1}
    assert {tuple(sorted(map(int, s))) for s in springs.pairs} == brute
    np.testing.assert_allclose(jp.System([springs]).force(p), 0.0, atol=1e-4)


def test_falling_lattice_centre_of_mass_follows_free_fall(x64):
    # Internal spring forces cancel in pairs: the centre of mass falls as z0 - g t²/2 while the
    # body wobbles (it starts spinning and squashed).
    p, system = jp.scenes.lattice(3, 3, 3, spacing=0.1, stiffness=500.0, damping=0.5)
    key = jax.random.key(0)
    q = jp.Particles(p.x + 0.01 * jax.random.normal(key, p.x.shape), 0.3 * jax.random.normal(key, p.x.shape), p.m)
    traj = jp.simulate(system, q, t1=0.5, dt=1e-4, solver=jp.VelocityVerlet(), saveat=jnp.array([0.5]))
    com0, vcom0 = np.mean(np.asarray(q.x), 0), np.mean(np.asarray(q.v), 0)
    expected = com0 + vcom0 * 0.5 + np.array([0.0, 0.0, -0.5 * 9.81 * 0.25])
    np.testing.assert_allclose(np.mean(np.asarray(traj.x[-1]), 0), expected, atol=1e-10)


def test_cloud_is_inside_its_ball_and_reproducible():
    p1, system = jp.scenes.cloud(n=500, radius=0.3, center=(0.0, 0.0, 1.0), speed=2.0, seed=3)
    p2, _ = jp.scenes.cloud(n=500, radius=0.3, center=(0.0, 0.0, 1.0), speed=2.0, seed=3)
    r = np.linalg.norm(np.asarray(p1.x) - np.array([0.0, 0.0, 1.0]), axis=1)
    assert r.max() <= 0.3 and np.linalg.norm(np.asarray(p1.v), axis=1).max() <= 2.0
    np.testing.assert_array_equal(p1.x, p2.x)
    # uniform in the ball: the fraction inside half the radius is 1/8
    assert abs(np.mean(r < 0.15) - 0.125) < 0.04
    np.testing.assert_allclose(jnp.sum(p1.m), 1.0, rtol=1e-6)
