"""A triangle cloth with bending and self-collision draped over a ball and over a box's edge.

A square `jp.scenes.cloth_mesh` (Baraff–Witkin stretch and shear, discrete-shell bending,
`jp.SelfCollision` within a thickness) is dropped from just above each obstacle (on the box,
held by its two corners on the far side, half of it over the edge; contact is frictionless)
and stepped
with backward Euler at 1/60 s (`jp.ImplicitEuler`, one linear solve a step), its
self-collision neighbour list rebuilt every step (`rebuild_every=1`). Prints for each scene
the time, the result, the smallest distance from a vertex to a triangle it is not part of over
every saved frame (against the thickness), the deepest point inside the obstacle and the
final speed; saves an animation (GIF) and the final frame (PNG) of each under
experiments/out/.

    python experiments/drape.py [--n 16] [--t1 2.0]
"""

import argparse
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
from _plotting import save, subplots
from problems import nearest_non_adjacent

THICKNESS = 0.01  # m
DT = 1 / 60


def _scene(name, n):
    """`(particles, system, triangles, collider)`: a 1 m cloth 2 cm above the obstacle."""
    if name == "ball":
        collider = jp.Sphere(jnp.array([0.0, 0.0, 0.0]), 0.25)
        shift, height = np.array([-0.5, -0.5]), 0.27
    else:  # the cloth's middle over the box's edge at x = 0
        collider = jp.Box(jnp.array([-0.5, 0.0, -0.25]), jnp.array([0.5, 0.75, 0.25]))
        shift, height = np.array([-0.5, -0.5]), 0.02
    # On the ball the cloth is free; on the box (frictionless contact) its two corners on the
    # box's far side are held, so that the half over the edge hangs from them.
    pinned = None if name == "ball" else np.array([0, (n - 1) * n])
    p, system = jp.scenes.cloth_mesh(n, n, size=1.0, mass=0.3, height=height, stretch=(500.0, 500.0), shear=50.0,
                                     bend=2e-3, bend_damping=1e-4, thickness=THICKNESS, self_collision=200.0,
                                     pinned=pinned)
    x = np.array(p.x)
    x[:, :2] += shift
    p = jp.Particles(jnp.asarray(x, p.x.dtype), p.v, p.m, p.pinned)
    forces = list(system.forces)
    tri = np.asarray(forces[1].indices)
    # The neighbour list for the shifted cloth, its skin wide enough for a step's motion at
    # the speeds a drape reaches (the list is rebuilt whenever a vertex moved a quarter of it).
    # Its capacities are those of every pair (a folding cloth gathers many vertices in a cell).
    nl = jp.self_collision_neighbors(x, tri, THICKNESS, skin=0.2, capacity=len(x) * (len(x) - 1) // 2,
                                     cell_capacity=len(x))
    forces[-1] = jp.SelfCollision(tri, nl, THICKNESS, 200.0)
    return p, jp.System(forces, colliders=[collider]), tri, collider


def _draw(ax, x, tri, collider, title):
    ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=tri, color="C0", edgecolor="0.2", linewidth=0.15, alpha=0.9)
    if isinstance(collider, jp.Sphere):
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
        r, c = float(collider.radius), np.asarray(collider.center)
        ax.plot_surface(c[0] + r * np.cos(u) * np.sin(v), c[1] + r * np.sin(u) * np.sin(v), c[2] + r * np.cos(v),
                        color="0.7", alpha=0.4, linewidth=0)
    else:
        c, h = np.asarray(collider.center), np.asarray(collider.half_extents)
        yy, zz = np.meshgrid([c[1] - h[1], c[1] + h[1]], [c[2] - h[2], c[2] + h[2]])
        ax.plot_surface(np.full_like(yy, c[0] + h[0]), yy, zz, color="0.7", alpha=0.4)
        xx, yy = np.meshgrid([c[0] - h[0], c[0] + h[0]], [c[1] - h[1], c[1] + h[1]])
        ax.plot_surface(xx, yy, np.full_like(xx, c[2] + h[2]), color="0.7", alpha=0.4)
    ax.set(xlim=(-0.75, 0.75), ylim=(-0.75, 0.75), zlim=(-0.8, 0.4), title=title)
    ax.set_box_aspect((1.5, 1.5, 1.2))


def run(name, n, t1, out):
    p, system, tri, collider = _scene(name, n)
    steps = int(round(t1 / DT))
    ts = jnp.asarray(np.arange(2, steps + 1, 2) * DT, p.x.dtype)
    start = time.perf_counter()
    traj = jp.simulate(system, p, t1, DT, solver=jp.ImplicitEuler(), saveat=ts, rebuild_every=1, throw=False)
    jax.block_until_ready(traj.x)
    elapsed = time.perf_counter() - start
    xs = np.asarray(traj.x)
    saved = np.all(np.isfinite(xs), axis=(1, 2))
    nearest = min(nearest_non_adjacent(x, tri) for x in xs[saved][::3])
    depth = float(np.max(-np.asarray(jax.vmap(jax.vmap(collider.signed_distance))(jnp.asarray(xs[saved])))))
    speed = float(np.max(np.linalg.norm(np.asarray(traj.v)[saved][-1], axis=-1)))
    print(f"{name}: {n} x {n} cloth, {steps} steps of 1/60 s in {elapsed:.1f} s (compilation included); "
          f"{'succeeded' if traj.succeeded else 'FAILED: ' + traj.message}")
    print(f"  nearest vertex to a non-adjacent triangle over the frames {nearest * 1e3:.1f} mm "
          f"(thickness {THICKNESS * 1e3:.0f} mm); deepest inside the {name} {max(depth, 0.0) * 1e3:.1f} mm; "
          f"final fastest vertex {speed:.3f} m/s")
    fig = subplots(figsize=(5, 4.5), subplot_kw={"projection": "3d"})[0]
    _draw(fig.axes[0], xs[saved][-1], tri, collider, f"{name}, t = {float(traj.ts[saved][-1]):.2f} s")
    save(fig, out, f"drape_{name}.png")
    from matplotlib import animation

    fig, ax = subplots(figsize=(4.5, 4), subplot_kw={"projection": "3d"})
    frames = np.flatnonzero(saved)[::2]

    def update(k):
        ax.clear()
        _draw(ax, xs[k], tri, collider, f"t = {float(traj.ts[k]):.2f} s")

    anim = animation.FuncAnimation(fig, update, frames=frames)
    anim.save(str(out / f"drape_{name}.gif"), writer=animation.PillowWriter(fps=15), dpi=60)
    print(f"animation saved to {out / f'drape_{name}.gif'}")
    return traj


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=16, help="vertices along each side")
    ap.add_argument("--t1", type=float, default=2.0, help="simulated time (s)")
    ap.add_argument("--scenes", nargs="+", default=["ball", "box"], choices=["ball", "box"])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args(argv)
    for name in args.scenes:
        run(name, args.n, args.t1, args.out)


if __name__ == "__main__":
    main()
