"""`jp.simulate`'s speed in this checkout against an earlier commit, both timed in one process.

Timing noise on a small shared machine is larger than the gains a change to the force paths
brings (the same benchmark row moves by up to ~1.7x between runs, and not uniformly across
rows). Compiling both versions of the package in one process and timing them round-robin cancels
the machine's drift, so the ratio of the two is what decides a change. The earlier version is
unpacked from git (`git archive REV jaxparticles`) into a temporary directory and imported as
`jaxparticles_old` (its absolute self-imports renamed).

The workload is the benchmark's (`benchmarks/benchmark.py`): a float32 cloth of `side x side`
particles, ~6 damped springs per particle, gravity, drag and a soft ground, 100 symplectic Euler
steps per call; and the gradient of its 100-step loss with respect to (stiffness, damping), with a
checkpoint at every step. Prints each time (best of `--rounds`) and the ratios old/new (> 1: this
checkout is faster).

    python benchmarks/ab_speed.py HEAD~1                      # 16k cloth, pair path
    python benchmarks/ab_speed.py HEAD~1 --side 512 --layout grid --rounds 5
    python benchmarks/ab_speed.py HEAD~1 --stiff --rounds 3   # the implicit steps' workload
    python benchmarks/ab_speed.py HEAD~1 --stiff --midpoint   # the same with ImplicitMidpoint
    python benchmarks/ab_speed.py HEAD~1 --self-collision     # a folded mesh's self-collision

With `--stiff` the workload is the stiff-cloth benchmark's (`benchmarks/stiff_cloth.py`): a 64 x
64 grid cloth at 1e5 N/m hung from two corners, 1 s of `jp.ImplicitEuler` at 1/60 s, and the
gradient of a loss of its final positions with respect to (stiffness, damping); with
`--midpoint`, `jp.ImplicitMidpoint` instead.

With `--self-collision` the workload is a float32 `jp.scenes.cloth_mesh` of `side x side`
vertices (default 24) with `jp.SelfCollision` (thickness 2 cm), folded flat onto itself with
its layers 1.2 cm apart so that the repulsion acts: its force (`-grad` of the energy) and the
product of its implicit-step Hessian with a vector, each one call.
"""

import argparse
import importlib
import io
import pathlib
import re
import subprocess
import sys
import tarfile
import tempfile

import diffrax
import jax
import jax.numpy as jnp

import jaxparticles as jp
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
from _timing import cpu_model, interleaved_best_times
from benchmark import KD, KS, STEPS, build, final_positions, loss


def old_package(rev, root):
    """The `jaxparticles` package at git revision `rev`, imported as `jaxparticles_old` from a
    copy under `root`."""
    repo = pathlib.Path(__file__).resolve().parent.parent
    archive = subprocess.run(["git", "archive", rev, "jaxparticles"], cwd=repo, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        # The "data" filter (Python >= 3.11.4) refuses absolute paths and links out of `root`.
        tar.extractall(root, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    src = pathlib.Path(root) / "jaxparticles"
    dst = src.rename(pathlib.Path(root) / "jaxparticles_old")
    for path in dst.rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\bimport jaxparticles as\b", "import jaxparticles_old as", text)
        text = re.sub(r"\bfrom jaxparticles([. ])", r"from jaxparticles_old\1", text)
        path.write_text(text)
    sys.path.insert(0, str(root))
    return importlib.import_module("jaxparticles_old")


def calls_for(mod, side, layout):
    """Zero-argument forward and gradient calls of the benchmark's cloth, built with package `mod`."""
    p, system = build(side, layout, jp=mod)
    every_step = diffrax.RecursiveCheckpointAdjoint(checkpoints=STEPS + 1)
    rollout_loss = lambda th: loss(final_positions(system, p, th[0], th[1], every_step, jp=mod), p)
    fwd, grad = jax.jit(rollout_loss), jax.jit(jax.grad(rollout_loss))
    th = jnp.array([KS, KD])
    return {"forward": lambda: fwd(th), "gradient": lambda: grad(th)}


def stiff_calls_for(mod, side, solver="ImplicitEuler"):
    """Zero-argument forward and gradient calls of the stiff-cloth benchmark's `solver` row
    (1 s at 1/60 s, k = 1e5 N/m), built with package `mod`."""
    from stiff_cloth import DAMPING, T1, cloth, make_run

    p, system = cloth(side, 1e5, jp=mod)
    _, _, stiff_loss = make_run(p, getattr(mod, solver)(), 1 / 60, T1, jp=mod)
    fwd, grad = jax.jit(stiff_loss), jax.jit(jax.grad(stiff_loss))
    th = jnp.array([1e5, DAMPING])
    return {"forward": lambda: fwd(th, system), "gradient": lambda: grad(th, system)}


def self_collision_calls_for(mod, side):
    """Zero-argument calls of a folded mesh's self-collision force and Hessian-vector product
    (see the module's docstring), built with package `mod`."""
    import numpy as np

    p, system = mod.scenes.cloth_mesh(side, side, size=1.0, thickness=0.02, self_collision=100.0)
    collision = system.forces[-1]
    x = np.asarray(p.x, np.float64)
    right = x[:, 0] > 0.5  # folded at x = 0.5 m, the right half laid 1.2 cm above the left
    x[:, 0] = np.where(right, 1.0 - x[:, 0], x[:, 0])
    x[:, 2] = np.where(right, 0.012, 0.0)
    x = jnp.asarray(x + 1e-4 * np.random.default_rng(0).standard_normal(x.shape), jnp.float32)
    v = jnp.zeros_like(x)
    force = jax.jit(lambda c, x: -jax.grad(lambda x: c.potential_energy(x, p.m, 0.0))(x))
    product = jax.jit(lambda c, x: c.hessian(x, v, 0.0).stiffness_mv(x))
    return {"force": lambda: force(collision, x), "hessian": lambda: product(collision, x)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="git revision to compare against (e.g. HEAD~1, a commit hash)")
    ap.add_argument("--side", type=int, default=None,
                    help="cloth side: side^2 particles (default 128: 16k; with --stiff, 64)")
    ap.add_argument("--layout", choices=["pairs", "grid"], default="pairs")
    ap.add_argument("--rounds", type=int, default=7, help="round-robin rounds; each time is the best of them")
    ap.add_argument("--stiff", action="store_true", help="the stiff cloth's implicit steps (side 64 unless --side)")
    ap.add_argument("--midpoint", action="store_true", help="with --stiff: jp.ImplicitMidpoint, not jp.ImplicitEuler")
    ap.add_argument("--self-collision", action="store_true",
                    help="a folded mesh's self-collision force and Hessian product (side 24 unless --side)")
    args = ap.parse_args(argv)
    side = args.side or (64 if args.stiff else 24 if args.self_collision else 128)
    solver = "ImplicitMidpoint" if args.midpoint else "ImplicitEuler"
    if args.midpoint and not args.stiff:
        ap.error("--midpoint goes with --stiff")
    with tempfile.TemporaryDirectory() as root:
        old = old_package(args.rev, root)
        calls = {}
        for name, mod in (("old", old), ("new", jp)):
            if args.self_collision:
                made = self_collision_calls_for(mod, side)
            else:
                made = stiff_calls_for(mod, side, solver) if args.stiff else calls_for(mod, side, args.layout)
            for kind, call in made.items():
                calls[f"{name} {kind}"] = call
        t = interleaved_best_times(calls, args.rounds)
    workload = f"stiff cloth, {solver}, 60 steps" if args.stiff else f"{args.layout}, {STEPS} steps"
    workload = "folded mesh, self-collision" if args.self_collision else workload
    print(f"{cpu_model()}; {side * side} particles, {workload} per call, best of {args.rounds} rounds")
    for kind in ("force", "hessian") if args.self_collision else ("forward", "gradient"):
        print(f"{kind:<9} old {t['old ' + kind] * 1e3:9.1f} ms   new {t['new ' + kind] * 1e3:9.1f} ms   old/new {t['old ' + kind] / t['new ' + kind]:.3f}")
    if not args.self_collision:
        print(f"gradient/forward: old {t['old gradient'] / t['old forward']:.2f}x, new {t['new gradient'] / t['new forward']:.2f}x")


if __name__ == "__main__":
    main()
