"""A gradient through 10^5 steps of a 16k-particle cloth, within memory (issue "Speed and scale").

A 128 x 128 cloth (16,384 particles, structural + shear + bend springs, damped, gravity, drag,
pinned corners; float32, symplectic Euler, dt = 1e-3 s, so 10^5 steps are 100 s of motion);
the loss is the mean squared distance of the final positions from a target; its gradient with
respect to (stiffness, damping) is taken through every step,

- in forward mode (`diffrax.ForwardMode()` under `jax.jacfwd`: one tangent per parameter,
  memory independent of the number of steps) — the default, and the right mode for a few
  parameters;
- with `--reverse`, also in reverse mode with diffrax's `RecursiveCheckpointAdjoint(checkpoints=c)`
  (c states stored, the rest recomputed).

Prints the forward and gradient wall times, XLA's planned peak memory of the compiled gradient
(temporaries + arguments + outputs) and the process's peak resident memory (`ru_maxrss`), and
whether the gradient is finite. (Found with this script: over more than ~3 s of motion the
reverse-mode adjoint of this hanging cloth grows like e^(33 t) — the linearised transverse modes
of compressed springs are unstable — and overflows float32 to NaN, while the forward-mode
tangents along the two parameters stay finite; float64 keeps the reverse gradient finite for
1e4 steps.)

    python experiments/long_cloth_gradient.py                          # 1e5 steps, grid layout
    python experiments/long_cloth_gradient.py --steps 1000 --layout pairs --reverse
"""

import argparse
import resource
import time

import diffrax
import jax
import jax.numpy as jnp

import jaxparticles as jp
from _timing import peak_mib


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--side", type=int, default=128)
    ap.add_argument("--checkpoints", type=int, default=1000)
    ap.add_argument("--layout", choices=["grid", "pairs"], default="grid")
    ap.add_argument("--reverse", action="store_true", help="also take the gradient in reverse mode (checkpointed)")
    args = ap.parse_args(argv)
    dt = 1e-3
    p, system = jp.scenes.cloth(nx=args.side, ny=args.side, mass=1e-3 * args.side**2, stiffness=50.0, damping=0.05,
                                shear=True, bend=True, drag=0.001, layout=args.layout)
    target = p.x + 0.01
    springs = system.forces[1]
    rebuild = (lambda ks, kd: jp.GridSprings(springs.shape, springs.offsets, ks, kd, springs.rest_length)) if args.layout == "grid" \
        else (lambda ks, kd: jp.Springs(springs.pairs, ks, kd, springs.rest_length))
    def loss(theta, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=args.checkpoints)):
        s = jp.System([system.forces[0], rebuild(theta[0], theta[1]), system.forces[2]])
        x = jp.simulate(s, p, t1=args.steps * dt, dt=dt, adjoint=adjoint, max_steps=args.steps + 1).x[-1]
        return jnp.mean((x - target) ** 2)

    theta = jnp.array([50.0, 0.05])
    print(f"{p.n} particles, {args.steps} steps, layout={args.layout}, checkpoints={args.checkpoints}, float32", flush=True)
    f = jax.jit(loss)
    jax.block_until_ready(f(theta))
    t = time.perf_counter()
    value = jax.block_until_ready(f(theta))
    t_fwd = time.perf_counter() - t
    print(f"forward: loss {float(value):.6e}   {t_fwd:8.1f} s   {p.n * args.steps / t_fwd / 1e6:6.2f} M particle-steps/s", flush=True)
    modes = [("forward mode (jacfwd)", jax.jacfwd(lambda th: loss(th, diffrax.ForwardMode())))]
    if args.reverse:
        modes.append((f"reverse mode (checkpoints={args.checkpoints})", jax.grad(loss)))
    for name, grad_fn in modes:
        t = time.perf_counter()
        compiled = jax.jit(grad_fn).lower(theta).compile()
        t_compile = time.perf_counter() - t
        t = time.perf_counter()
        grad = jax.block_until_ready(compiled(theta))
        t_grad = time.perf_counter() - t
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
        print(f"{name}: d loss/d (stiffness, damping) = ({float(grad[0]):.6e}, {float(grad[1]):.6e})   finite: {bool(jnp.all(jnp.isfinite(grad)))}")
        print(f"{name}: {t_grad:8.1f} s ({t_grad / t_fwd:.2f}x forward; compile {t_compile:.1f} s)   "
              f"XLA peak {peak_mib(compiled) / 1024:.2f} GiB   process peak RSS so far {rss:.2f} GiB", flush=True)


if __name__ == "__main__":
    main()
