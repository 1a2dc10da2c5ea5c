"""Memory and time of gradients through long rollouts (10^3 to 10^5 steps), for each adjoint.

A damped rope of 32 particles under gravity (2-D, float32, symplectic Euler, dt = 1e-3 s);
the loss is the squared distance of its free end from a target at t1; its gradient with
respect to the spring stiffness and damping is taken through every step. For each adjoint and
step count: XLA's peak memory of the compiled gradient (its buffer assignment:
temporaries + arguments + outputs from `compiled.memory_analysis()`), compile time, the gradient's run time and
its ratio to a forward solve measured in the same run.

    python experiments/long_rollout_memory.py                      # 1e3, 1e4, 1e5 steps
    python experiments/long_rollout_memory.py --steps 1000 10000
"""

import argparse
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

import jaxparticles as jp
from _timing import best_time, peak_mib

DT = 1e-3


def adjoints(n):
    """(name, simulate keyword arguments, whether reverse mode) for a rollout of n steps."""
    return [
        ("RecursiveCheckpoint() (diffrax's ~sqrt(2n) checkpoints)", dict(adjoint=diffrax.RecursiveCheckpointAdjoint()), True),
        ("RecursiveCheckpoint(checkpoints=100)", dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=100)), True),
        ("RecursiveCheckpoint(checkpoints=n): stores every step", dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=n + 1)), True),
        ("DirectAdjoint", dict(adjoint=diffrax.DirectAdjoint()), True),
        ("BacksolveAdjoint (Tsit5 backwards)", dict(solver=diffrax.Tsit5(), adjoint=diffrax.BacksolveAdjoint(solver=diffrax.Tsit5())), True),
        ("ForwardMode (jax.jacfwd)", dict(adjoint=diffrax.ForwardMode()), False),
    ]


def problem(particles):
    p, system = jp.scenes.rope(n=particles, length=1.0, mass=0.5, stiffness=400.0, damping=0.2)
    target = jnp.array([0.5, -0.8])
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)

    def loss(theta, n, **kw):
        s = eqx.tree_at(where, system, tuple(theta))
        x = jp.simulate(s, p, t1=n * DT, dt=DT, **kw).x[-1]
        return jnp.sum((x[-1] - target) ** 2)

    return loss, jnp.array([400.0, 0.2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--particles", type=int, default=32)
    ap.add_argument("--skip-direct-above", type=int, default=10000,
                    help="DirectAdjoint's nested loops compile slowly; skip it beyond this many steps")
    args = ap.parse_args(argv)
    loss, theta = problem(args.particles)
    state_kb = args.particles * 2 * 2 * 4 / 1024
    print(f"rope of {args.particles} particles (state {state_kb:.2f} KiB), dt = {DT} s, float32, {jax.devices()[0].platform}\n")
    print(f"{'adjoint':<56}{'steps':>8}{'peak MiB':>10}{'compile s':>11}{'grad s':>9}{'grad/fwd':>10}")
    for n in args.steps:
        fwd = jax.jit(lambda th: loss(th, n))
        t_fwd = best_time(fwd, theta)
        c = fwd.lower(theta).compile()
        print(f"{'forward solve only':<56}{n:>8}{peak_mib(c):>10.2f}{'':>11}{t_fwd:>9.3f}{1.0:>10.2f}")
        for name, kw, reverse in adjoints(n):
            if name == "DirectAdjoint" and n > args.skip_direct_above:
                print(f"{name:<56}{n:>8}{'skipped (--skip-direct-above)':>40}")
                continue
            f = jax.jit(jax.grad(lambda th: loss(th, n, **kw)) if reverse else jax.jacfwd(lambda th: loss(th, n, **kw)))
            t = time.perf_counter()
            c = f.lower(theta).compile()
            t_compile = time.perf_counter() - t
            t_grad = best_time(c, theta)
            print(f"{name:<56}{n:>8}{peak_mib(c):>10.2f}{t_compile:>11.2f}{t_grad:>9.3f}{t_grad / t_fwd:>10.2f}", flush=True)
        print()


if __name__ == "__main__":
    main()
