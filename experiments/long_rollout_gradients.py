"""Memory and time of gradients through long rollouts, for each adjoint: a rope over 10^3 to
10^5 steps, or a 16k-particle cloth over 10^5 steps (100 s of motion) within memory.

- `--scene rope` (default): a damped rope of 32 particles under gravity (2-D). The loss is the
  squared distance of its free end from a target at t1. Every adjoint: diffrax's
  `RecursiveCheckpointAdjoint` with its default ~sqrt(2n) checkpoints, with 100, and with one
  per step; `DirectAdjoint`; `BacksolveAdjoint`; and `ForwardMode` under `jax.jacfwd`.
- `--scene cloth`: a 128 x 128 cloth (structural, shear and bend springs, damped, gravity,
  drag, pinned corners). The loss is the mean squared distance of the final positions from a
  target. Forward mode (one tangent per parameter, memory independent of the number of steps;
  the right mode for a few parameters) and, with `--reverse`, reverse mode with
  `--checkpoints` stored states. Over more than ~3 s of motion the reverse-mode adjoint of this
  hanging cloth grows like e^(33 t) (the linearised transverse modes of compressed springs are
  unstable) and overflows float32, which `simulate` reports as an error; the forward-mode
  tangents stay finite.

Both: float32, symplectic Euler, dt = 1e-3 s; the gradient with respect to the spring stiffness
and damping through every step. Printed per adjoint and step count: XLA's peak memory of the
compiled gradient (temporaries + arguments + outputs, `compiled.memory_analysis()`), compile
time, the gradient's run time, its ratio to a forward solve measured in the same run, and the
process's peak resident memory.

    python experiments/long_rollout_gradients.py                       # rope: 1e3, 1e4, 1e5 steps
    python experiments/long_rollout_gradients.py --steps 1000 10000
    python experiments/long_rollout_gradients.py --scene cloth         # 1e5 steps, grid layout
    python experiments/long_rollout_gradients.py --scene cloth --steps 1000 --layout pairs --reverse
"""

import argparse
import resource
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

import jaxparticles as jp
from _timing import best_time, peak_mib

DT = 1e-3


def rope_problem(args):
    p, system = jp.scenes.rope(n=args.particles, length=1.0, mass=0.5, stiffness=400.0, damping=0.2)
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
    target = jnp.array([0.5, -0.8])
    final = lambda x: jnp.sum((x[-1] - target) ** 2)
    return p, lambda theta: eqx.tree_at(where, system, tuple(theta)), final, jnp.array([400.0, 0.2])


def cloth_problem(args):
    p, system = jp.scenes.cloth(nx=args.side, ny=args.side, mass=1e-3 * args.side**2, stiffness=50.0, damping=0.05,
                                shear=True, bend=True, drag=0.001, layout=args.layout)
    springs = system.forces[1]
    if args.layout == "grid":
        rebuild = lambda ks, kd: jp.GridSprings(springs.shape, springs.offsets, ks, kd, springs.rest_length)
    else:
        rebuild = lambda ks, kd: jp.Springs(springs.pairs, ks, kd, springs.rest_length)
    target = p.x + 0.01
    with_params = lambda theta: jp.System([system.forces[0], rebuild(theta[0], theta[1]), system.forces[2]])
    return p, with_params, lambda x: jnp.mean((x - target) ** 2), jnp.array([50.0, 0.05])


def adjoints(scene, n, args):
    """(name, simulate keyword arguments, whether reverse mode) for a rollout of n steps."""
    if scene == "cloth":
        out = [("ForwardMode (jax.jacfwd)", dict(adjoint=diffrax.ForwardMode()), False)]
        if args.reverse:
            out.append((f"RecursiveCheckpoint(checkpoints={args.checkpoints})",
                        dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=args.checkpoints)), True))
        return out
    out = [
        ("RecursiveCheckpoint() (diffrax's ~sqrt(2n) checkpoints)", dict(adjoint=diffrax.RecursiveCheckpointAdjoint()), True),
        ("RecursiveCheckpoint(checkpoints=100)", dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=100)), True),
        ("RecursiveCheckpoint(checkpoints=n): stores every step", dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=n + 1)), True),
        ("DirectAdjoint", dict(adjoint=diffrax.DirectAdjoint()), True),
        ("BacksolveAdjoint (Tsit5 backwards)", dict(solver=diffrax.Tsit5(), adjoint=diffrax.BacksolveAdjoint(solver=diffrax.Tsit5())), True),
        ("ForwardMode (jax.jacfwd)", dict(adjoint=diffrax.ForwardMode()), False),
    ]
    return [a for a in out if not (a[0] == "DirectAdjoint" and n > args.skip_direct_above)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", choices=["rope", "cloth"], default="rope")
    ap.add_argument("--steps", type=int, nargs="+", default=None, help="default: 1e3 1e4 1e5 (rope), 1e5 (cloth)")
    ap.add_argument("--particles", type=int, default=32, help="rope particles")
    ap.add_argument("--side", type=int, default=128, help="cloth side: side^2 particles")
    ap.add_argument("--layout", choices=["grid", "pairs"], default="grid", help="cloth springs")
    ap.add_argument("--checkpoints", type=int, default=1000, help="cloth: states stored in reverse mode")
    ap.add_argument("--reverse", action="store_true", help="cloth: also take the gradient in reverse mode")
    ap.add_argument("--skip-direct-above", type=int, default=10000,
                    help="DirectAdjoint's nested loops compile slowly; skip it beyond this many steps")
    args = ap.parse_args(argv)
    steps = args.steps or ([1000, 10000, 100000] if args.scene == "rope" else [100000])
    p, with_params, final, theta = (rope_problem if args.scene == "rope" else cloth_problem)(args)

    def loss(theta, n, **kw):
        return final(jp.simulate(with_params(theta), p, t1=n * DT, dt=DT, max_steps=n + 1, **kw).x[-1])

    print(f"{args.scene}: {p.n} particles, dt = {DT} s, float32, {jax.devices()[0].platform}\n")
    print(f"{'adjoint':<56}{'steps':>8}{'peak MiB':>10}{'compile s':>11}{'run s':>9}{'/fwd':>7}{'RSS GiB':>9}  finite")
    for n in steps:
        fwd = jax.jit(lambda th: loss(th, n))
        t_fwd = best_time(fwd, theta, repeats=1 if n * p.n > 1e8 else 3)
        c = fwd.lower(theta).compile()
        print(f"{'forward solve only':<56}{n:>8}{peak_mib(c):>10.2f}{'':>11}{t_fwd:>9.3f}{1.0:>7.2f}")
        for name, kw, reverse in adjoints(args.scene, n, args):
            f = jax.jit(jax.grad(lambda th: loss(th, n, **kw)) if reverse else jax.jacfwd(lambda th: loss(th, n, **kw)))
            t = time.perf_counter()
            c = f.lower(theta).compile()
            t_compile = time.perf_counter() - t
            try:
                t_grad = best_time(c, theta, repeats=1 if n * p.n > 1e8 else 3)
                finite = bool(jnp.all(jnp.isfinite(c(theta))))
            except Exception as e:  # a failure simulate reports (e.g. an overflowing reverse gradient)
                print(f"{name:<56}{n:>8}  failed: {str(e).splitlines()[0][:120]}")
                continue
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
            print(f"{name:<56}{n:>8}{peak_mib(c):>10.2f}{t_compile:>11.2f}{t_grad:>9.3f}{t_grad / t_fwd:>7.2f}{rss:>9.2f}  {finite}", flush=True)
        print()


if __name__ == "__main__":
    main()
