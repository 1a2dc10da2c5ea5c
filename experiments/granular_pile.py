"""Particle–particle contact at scale: neighbour list against all pairs, and a 10k-particle pile.

1. The soft-sphere contact force of a particle cloud, from a cell-list `jp.neighbor_list` and
   from all N(N-1)/2 pairs, timed (best of 3, float32) for growing N: the list is O(N), all
   pairs O(N^2). Both give the same forces (checked here; `tests/test_contact.py` checks
   against brute force).
2. A granular pile: 10 000 soft spheres (radius 1 cm, 4 g) dropped as a cube into a box, with contact damping, simulated with
   `jp.simulate_rebuilding` (the list, with a 3 cm skin, brought up to date every 8 steps; overflow and a too
   long chunk are errors). Prints the time, the kinetic energy, the deepest overlap and the
   pile's height; saves experiments/out/granular_pile.png.

    python experiments/granular_pile.py
"""

import argparse
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
from _plotting import save, subplots
from jaxparticles import viz
from _timing import best_time

R, K = 0.01, 1000.0  # sphere radius (m), contact stiffness (N/m)


def all_pairs_force(x):
    l = x[:, None, :] - x[None, :, :]
    d = jnp.sqrt(jnp.sum(l * l, -1) + jnp.eye(x.shape[0]))  # the diagonal's 1 keeps sqrt finite
    overlap = jnp.where(jnp.eye(x.shape[0], dtype=bool), 0.0, jnp.maximum(2 * R - d, 0.0))
    return jnp.sum((K * overlap / d)[..., None] * l, axis=1)


def scaling(ns):
    print(f"{'N':>7}{'pairs found':>13}{'list build (ms)':>17}{'list force (ms)':>17}{'all pairs (ms)':>16}{'max |diff| (N)':>16}")
    for n in ns:
        side = (n * (2.2 * R) ** 3) ** (1 / 3)  # a random packing, ~half the density of touching
        x = jnp.asarray(np.random.default_rng(0).random((n, 3)) * side, jnp.float32)
        nl = jp.neighbor_list(x, 2 * R, skin=0.5 * R)
        build = best_time(jax.jit(lambda nl, x: nl.rebuild(x)), nl, x)
        contact = jp.System([jp.SoftSpheres(nl, R, K)])
        p = jp.Particles(x)
        t_list = best_time(jax.jit(lambda p: contact.force(p)), p)
        if n <= 4000:
            t_all = best_time(jax.jit(all_pairs_force), x)
            diff = float(jnp.max(jnp.abs(contact.force(p) - all_pairs_force(x))))
            print(f"{n:>7}{int(nl.count):>13}{build * 1e3:>17.2f}{t_list * 1e3:>17.2f}{t_all * 1e3:>16.2f}{diff:>16.2e}", flush=True)
        else:
            print(f"{n:>7}{int(nl.count):>13}{build * 1e3:>17.2f}{t_list * 1e3:>17.2f}{'(memory: N^2)':>16}{'':>16}", flush=True)


def pile(n, t1, out):
    # n spheres on a jittered lattice 2.5 R apart in a cube, dropped into a box
    side = int(np.ceil(n ** (1 / 3)))  # a cube of side^3 >= n lattice sites
    k = np.arange(n)
    grid = np.stack([k % side, (k // side) % side, k // (side * side)], 1)
    rng = np.random.default_rng(1)
    x = (grid - np.array([side / 2 - 0.5, side / 2 - 0.5, 0.0])) * 2.5 * R + 0.2 * R * rng.normal(size=(n, 3))
    x[:, 2] += 0.1
    half = 0.5 * side * 2.5 * R + R
    top = float(x[:, 2].max()) + 2 * R
    p = jp.Particles(jnp.asarray(x, jnp.float32), jnp.asarray(0.1 * rng.normal(size=(n, 3)), jnp.float32), m=4e-3)
    box = jp.Box(jnp.array([0.0, 0.0, top / 2]), jnp.array([half, half, top / 2]), inside=True, stiffness=1e3)
    drag = jp.Drag(2e-3)  # a little air drag settles the pile
    nl = jp.neighbor_list(p.x, 2 * R, skin=3 * R, capacity=40 * n, cell_capacity=96,
                          lower=[-half, -half, 0.0], upper=[half, half, top])
    system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -9.81])), drag, jp.SoftSpheres(nl, R, K, damping=0.05)], colliders=[box])
    run = jax.jit(lambda s, q: jp.simulate_rebuilding(s, q, t1=t1, dt=2e-4, chunk=8))
    start = time.perf_counter()
    traj = jax.block_until_ready(run(system, p))
    elapsed = time.perf_counter() - start
    x, v = np.asarray(traj.x[-1]), np.asarray(traj.v[-1])
    final_nl = jp.neighbor_list(traj.x[-1], 2 * R)
    i, j = np.asarray(final_nl.pairs[final_nl.mask]).T
    overlap = np.max(2 * R - np.linalg.norm(x[i] - x[j], axis=1)) if len(i) else 0.0
    ke = 0.5 * np.sum(np.asarray(p.m)[:, None] * v**2)
    print(f"\npile: {n} spheres of radius {R} m, {int(round(t1 / 2e-4))} steps of 2e-4 s in {elapsed:.1f} s "
          f"(compilation included), {n * t1 / 2e-4 / elapsed / 1e6:.2f} M particle-steps/s")
    print(f"  kinetic energy {ke:.3e} J, deepest overlap {overlap / R:.2f} R, contacts {len(i)}, "
          f"pile top z = {x[:, 2].max():.3f} m (floor at 0)")
    fig, ax = subplots(1, 2, figsize=(10, 4.5))
    viz.plot_trajectory(x[:, [0, 2]], ax=ax[0], title=f"pile at t = {t1} s (side view)")
    ax[0].set_ylabel("z (m)")
    ke_t = 0.5 * np.sum(np.asarray(p.m)[None, :, None] * np.asarray(traj.v) ** 2, axis=(1, 2))
    ax[1].semilogy(np.asarray(traj.ts), ke_t)
    ax[1].set(xlabel="t (s)", ylabel="kinetic energy (J)", title="settling")
    save(fig, out, "granular_pile.png")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 4000, 10000, 40000])
    ap.add_argument("--pile", type=int, default=10000)
    ap.add_argument("--t1", type=float, default=1.0)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args(argv)
    scaling(args.sizes)
    pile(args.pile, args.t1, args.out)


if __name__ == "__main__":
    main()
