"""Where the time of a 100-step gradient goes, and what a reverse pass cannot avoid.

How close can the gradient of a 100-step rollout come to its forward pass? On the benchmark's
cloth (`benchmarks/benchmark.py`: float32, ~6 damped springs per
particle, gravity, drag, soft ground, symplectic Euler) this prints, for each size:

- `jp.simulate`'s forward pass (pair path), and its gradient with respect to (stiffness,
  damping) with a checkpoint at every step, split with `jax.vjp` into its two parts: the
  forward part, which also stores every step's state, and the backward part (the pullback
  alone, given the stored states);
- the hand-written JAX rollout and its hand-written adjoint (`benchmark.hand_adjoint`), once
  storing only the states (the backward pass gathers each spring's separation and relative
  velocity again) and once storing each step's per-spring separations and relative velocities
  as well (the backward pass reads them instead of gathering them: 6 floats per spring per
  step, ~6x the memory of the states);
- minor page faults per call (first touches of freshly allocated memory).

On cloths of up to 1024 particles (well conditioned over 100 steps in float32) the two
hand-written adjoints are checked against each other.

Every time is the best of `--rounds` calls taken round-robin over the rows; ratios are to the
forward pass of the same implementation in the same run.

    python benchmarks/gradient_floor.py                 # 1k, 16k, 262k particles
    python benchmarks/gradient_floor.py --sides 128 --rounds 3
"""

import argparse
import pathlib
import resource
import sys

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
from _timing import interleaved_best_times
from benchmark import KD, KS, STEPS, build, final_positions, hand_adjoint, hand_rollout, loss


def page_faults(call):
    """Minor page faults of one call of `call()` (this process, all threads)."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(call())
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sides", type=int, nargs="+", default=[32, 128, 512], help="cloth side: n = side^2 particles")
    ap.add_argument("--rounds", type=int, default=5, help="timed calls of each row (the best is kept)")
    args = ap.parse_args(argv)
    jp.show_config()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; float32, {STEPS} steps per call\n")
    every_step = diffrax.RecursiveCheckpointAdjoint(checkpoints=STEPS + 1)
    for side in args.sides:
        p, system = build(side)
        springs = system.forces[1]
        th = jnp.array([KS, KD], jnp.float32)
        ours = lambda th: loss(final_positions(system, p, th[0], th[1], every_step), p)
        hand = hand_rollout(p, springs)
        vjp_forward = jax.jit(lambda th: jax.vjp(ours, th))
        _, pullback = vjp_forward(th)  # a pytree: the stored states are its leaves
        vjp_backward = jax.jit(lambda pullback: pullback(jnp.ones((), th.dtype)))
        ours_fwd, hand_fwd = "jaxparticles forward (pairs)", "JAX hand-written forward"
        rows = {  # name: (call, the forward pass it is a ratio to)
            ours_fwd: (jax.jit(lambda th: final_positions(system, p, th[0], th[1])), ours_fwd),
            "  gradient, checkpoint every step": (jax.jit(jax.grad(ours)), ours_fwd),
            "    its forward part (jax.vjp: states stored)": (vjp_forward, ours_fwd),
            "    its backward part (the pullback alone)": (lambda th: vjp_backward(pullback), ours_fwd),
            hand_fwd: (jax.jit(lambda th: hand(th[0], th[1])), hand_fwd),
            "  hand-written adjoint, states stored": (jax.jit(hand_adjoint(p, springs)), hand_fwd),
            "  hand-written adjoint, separations stored too": (jax.jit(hand_adjoint(p, springs, store="separations")), hand_fwd),
        }
        if p.n <= 1024:
            # Small cloths stay well conditioned over 100 steps in float32 (see benchmark.py,
            # which checks the first against jax.grad): the two hand-written adjoints must agree.
            g_states = np.asarray(rows["  hand-written adjoint, states stored"][0](th))
            g_separations = np.asarray(rows["  hand-written adjoint, separations stored too"][0](th))
            assert np.allclose(g_separations, g_states, rtol=1e-4, atol=1e-6 * np.abs(g_states).max()), \
                f"hand-written adjoints differ: {g_separations} != {g_states}"
        times = interleaved_best_times({name: (lambda f=f: f(th)) for name, (f, _) in rows.items()}, args.rounds)
        for name, (f, base) in rows.items():
            faults = page_faults(lambda: f(th))
            print(f"{name:<48}{p.n:>8} particles {times[name] * 1e3:>9.1f} ms {times[name] / times[base]:>6.2f}x forward"
                  f" {faults:>8} page faults", flush=True)
        print()


if __name__ == "__main__":
    main()
