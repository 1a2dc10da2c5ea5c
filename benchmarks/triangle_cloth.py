"""Triangle cloth with bending and self-collision: time per second of simulated motion,
implicit at 1/60 s against the spring cloth and against explicit steps at their stable step.

The workload: a float32 64 x 64 cloth of 1 m and 0.3 kg dropped from 2 cm above a ball of
radius 0.25 m (soft contact), 1 s of motion. Cloths:

- `spring cloth`: `jp.scenes.cloth(..., layout="grid", bend=True)`, structural, shear and
  bend springs (1e3 N/m, damping 1 N s/m), laid flat;
- `triangle cloth`: `jp.scenes.cloth_mesh` with Baraff–Witkin stretch (500 N/m warp and
  weft) and shear (50 N/m), discrete-shell bending (2e-3 J, damping 1e-4 J s);
- `+ self-collision`: the same with `jp.SelfCollision` (thickness 5 mm, 200 N/m), its
  neighbour list covering the whole drape and rebuilt every 1/60 s of motion (every step of
  the implicit rows).

Rows: `jp.ImplicitEuler` at 1/60 s (the whole second); `jp.SymplecticEuler` at 0.9 of its
stable step on the linearised system (`stable_step`: the stiffness, the damping and the ball's
contact), timed over a window of `--window` steps and scaled to one second (its cost per step
is steady). Each time is the best of `--rounds` calls
after a warm-up call (compilation), compiled once; a row that fails (the solve's result, or
non-finite positions) says so.

    python benchmarks/triangle_cloth.py                 # 64 x 64
    python benchmarks/triangle_cloth.py --side 32       # a quicker run
"""

import argparse
import pathlib
import sys
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
from _timing import cpu_model  # noqa: E402

MASS, T1, DT, THICKNESS = 0.3, 1.0, 1 / 60, 0.005
BALL = jp.Sphere(jnp.zeros(3), 0.25)
HEIGHT = 0.27


def spring_cloth(side):
    p, s = jp.scenes.cloth(side, side, size=1.0, mass=MASS, stiffness=1e3, damping=1.0, bend=True, layout="grid")
    x = np.asarray(p.x)
    x = np.stack([x[:, 0] - 0.5, -x[:, 2] - 0.5, np.full(len(x), HEIGHT)], axis=1)
    p = jp.Particles(jnp.asarray(x, p.x.dtype), p.v, p.m)
    return p, jp.System(s.forces, colliders=[BALL])


def triangle_cloth(side, collide):
    p, s = jp.scenes.cloth_mesh(side, side, size=1.0, mass=MASS, height=HEIGHT, stretch=(500.0, 500.0),
                                shear=50.0, bend=2e-3, bend_damping=1e-4)
    x = np.array(p.x)
    x[:, :2] -= 0.5
    p = jp.Particles(jnp.asarray(x, p.x.dtype), p.v, p.m)
    forces = list(s.forces)
    if collide:
        tri = np.asarray(forces[1].indices)
        # The grid covers everywhere the drape goes; its capacities are twice those of the flat
        # cloth (a fold doubles the vertices near each vertex).
        flat = jp.self_collision_neighbors(x, tri, THICKNESS, skin=0.02)
        nl = jp.self_collision_neighbors(x, tri, THICKNESS, skin=0.02, capacity=2 * flat.pairs.shape[0],
                                         cell_capacity=2 * flat.cell_capacity,
                                         lower=np.array([-0.7, -0.7, -0.7]), upper=np.array([0.7, 0.7, 0.4]))
        forces.append(jp.SelfCollision(tri, nl, THICKNESS, 200.0))
    return p, jp.System(forces, colliders=[BALL])


def stable_step(p, system, iterations=60):
    """0.9 x the largest step that keeps symplectic Euler stable on the linearised system,
    `h^2 w^2 + 2 h g < 4` (the scalar test equation x'' = -w^2 x - g x'), with w^2 and g the
    largest eigenvalues of M^-1 K and M^-1 D (power iteration) at the cloth lowered 3 cm, its
    middle pressed 1 cm into the ball: K then holds the contact's stiffness too, the stiffest
    term once the cloth lands."""
    x = p.x - jnp.array([0.0, 0.0, HEIGHT - 0.24], p.x.dtype)
    lin = system.prepare(jp.ImplicitEuler()).linearise(x, p.v, p.m, 0.0)

    def largest(product):
        mv = jax.jit(lambda z: product(z) / p.m[:, None])
        z = jax.random.normal(jax.random.key(0), p.x.shape, p.x.dtype)
        lam = 0.0
        for _ in range(iterations):
            w = mv(z)
            lam = float(jnp.vdot(z, w) / jnp.vdot(z, z))
            z = w / jnp.linalg.norm(w)
        return lam

    w2, g = largest(lin.step_mv(0.0, 1.0)), largest(lin.step_mv(1.0, 0.0))
    return 0.9 * (np.sqrt(g * g + 4 * w2) - g) / w2


def row(p, system, solver, dt, window, rebuild, rounds):
    steps = int(round(window / dt))
    kwargs = dict(solver=solver, t1=steps * dt, dt=dt, throw=False, max_steps=steps + 1)
    if rebuild:  # every 1/60 s of motion (every step at 1/60 s), at least once a window
        every = min(max(1, int(DT / dt)), steps)
        kwargs["rebuild_every"] = every
        kwargs["t1"] = (steps // every) * every * dt

    @jax.jit
    def run(system):
        traj = jp.simulate(system, p, **kwargs)
        return traj.x[-1], traj.result == diffrax.RESULTS.successful

    compiled = run.lower(system).compile()  # (ahead of time: no call below compiles)
    try:
        seconds = np.inf
        for _ in range(rounds):
            start = time.perf_counter()
            x, ok = jax.block_until_ready(compiled(system))
            seconds = min(seconds, time.perf_counter() - start)
        seconds *= T1 / kwargs["t1"]
    except jax.errors.JaxRuntimeError as error:  # a run-time check that raises (e.g. a stale list)
        lines = [line for line in str(error).splitlines() if "Error:" in line]
        print(f"  (failed: {(lines or [str(error)])[-1].strip()[:200]})", file=sys.stderr)
        return float("nan"), False
    return seconds, bool(ok) and bool(jnp.all(jnp.isfinite(x)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=64)
    ap.add_argument("--window", type=int, default=200, help="explicit rows: steps timed (then scaled to 1 s)")
    ap.add_argument("--rounds", type=int, default=2, help="timed calls of each row (the best is kept)")
    args = ap.parse_args(argv)
    side = args.side
    print(f"jax {jax.__version__} on {jax.default_backend()} ({cpu_model()}); float32; {side}x{side} cloth, "
          f"{MASS} kg, dropped onto a ball; wall time per second of motion")
    cloths = {"spring cloth": spring_cloth(side), "triangle cloth": triangle_cloth(side, False),
              "triangle cloth + self-collision": triangle_cloth(side, True)}
    rows = []
    for name, (p, system) in cloths.items():
        rebuild = "self" in name
        rows.append((name, "jp.ImplicitEuler", DT, T1, p, system, jp.ImplicitEuler(), rebuild))
    for name, (p, system) in cloths.items():
        rebuild = "self" in name
        dt = stable_step(p, system)
        rows.append((name, "jp.SymplecticEuler (0.9 x stable)", dt, min(T1, args.window * dt), p, system,
                     jp.SymplecticEuler(), rebuild))
    print(f"{'cloth':<32} {'solver':<34} {'dt (s)':>9} {'steps/s':>8} {'s per s of motion':>18} {'vs spring implicit':>19}")
    base = None
    for name, solver_name, dt, window, p, system, solver, rebuild in rows:
        t = time.perf_counter()
        seconds, ok = row(p, system, solver, dt, window, rebuild, args.rounds)
        base = seconds if base is None else base
        status = "" if ok else "   FAILED (unsuccessful or non-finite)"
        print(f"{name:<32} {solver_name:<34} {dt:9.2e} {1 / dt:8.0f} {seconds:18.2f} {seconds / base:19.2f}{status}",
              flush=True)
        print(f"  ({name}, {solver_name} at dt={dt:.3g}: measured in {time.perf_counter() - t:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
