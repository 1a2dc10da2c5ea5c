"""The main job: recover a rope's spring stiffness and damping from its observed motion.

A rope of particles, pinned at one end, is released horizontally under gravity with known
spring stiffness and damping; its simulated positions are the observations. Starting from
wrong guesses, both parameters are fitted by gradient descent (optax) through `jax.grad` of
`jaxparticles.simulate`. Prints true vs fitted values and the loss per iteration, saves a plot,
and exits non-zero if either parameter misses by more than 1%.

    python experiments/fit_spring_constants.py            # the default problem
    python experiments/fit_spring_constants.py --help
"""

import argparse
import pathlib
import sys
import time

import equinox as eqx
import jax.numpy as jnp
import optax

import jaxparticles as jp
from _plotting import save, subplots


def make_problem(n, stiffness, damping):
    p, system = jp.scenes.rope(n=n, length=1.0, mass=0.5, stiffness=stiffness, damping=damping)
    return p, system


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=8)
    ap.add_argument("--true-stiffness", type=float, default=250.0, help="N/m")
    ap.add_argument("--true-damping", type=float, default=0.4, help="N*s/m")
    ap.add_argument("--init-stiffness", type=float, default=120.0)
    ap.add_argument("--init-damping", type=float, default=1.2)
    ap.add_argument("--t1", type=float, default=1.0, help="observed time window, s")
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--optimizer", choices=["lbfgs", "adam"], default="lbfgs")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--lr", type=float, default=0.1, help="Adam's learning rate")
    ap.add_argument("--tolerance", type=float, default=0.01, help="relative error that counts as a miss")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args(argv)

    ts = jnp.linspace(0.0, args.t1, 51)[1:]
    p, true_system = make_problem(args.particles, args.true_stiffness, args.true_damping)
    observed = jp.simulate(true_system, p, t1=args.t1, dt=args.dt, saveat=ts).x

    # The library's fit loop: log-space parameters (positive by construction, steps relative to
    # their size) and L-BFGS with a zoom line search, which resolves the weakly identified
    # damping far sooner than a first-order method.
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
    guess = eqx.tree_at(where, true_system, (jnp.asarray(args.init_stiffness), jnp.asarray(args.init_damping)))
    scale = jnp.mean(jnp.sum(observed**2, axis=-1))

    def loss_fn(system):
        traj = jp.simulate(system, p, t1=args.t1, dt=args.dt, saveat=ts)
        return jp.squared_error(traj.x, observed) / scale

    opt = optax.lbfgs() if args.optimizer == "lbfgs" else optax.adam(args.lr)
    start = time.perf_counter()
    result = jp.fit(loss_fn, guess, where, opt, steps=args.iterations)
    elapsed = time.perf_counter() - start
    ks, cs = (jnp.asarray(a) for a in where(result.history))
    history = list(zip(map(float, result.losses), map(float, ks), map(float, cs)))
    print(f"{'iter':>5} {'loss':>12} {'stiffness':>11} {'damping':>9}")
    for i, (loss, k, c) in enumerate(history):
        if i % max(1, args.iterations // 20) == 0 or i == args.iterations - 1:
            print(f"{i:5d} {loss:12.4e} {k:11.4f} {c:9.5f}")
    k, c = map(float, where(result.model))
    final_loss = float(loss_fn(result.model))
    errors = {"stiffness": abs(k / args.true_stiffness - 1), "damping": abs(c / args.true_damping - 1)}

    print(f"\nfit in {elapsed:.1f} s ({args.iterations} iterations), final loss {final_loss:.3e}")
    print(f"{'parameter':<12}{'true':>10}{'initial':>10}{'fitted':>12}{'rel. error':>12}")
    print(f"{'stiffness':<12}{args.true_stiffness:>10.4g}{args.init_stiffness:>10.4g}{k:>12.6g}{errors['stiffness']:>12.2e}")
    print(f"{'damping':<12}{args.true_damping:>10.4g}{args.init_damping:>10.4g}{c:>12.6g}{errors['damping']:>12.2e}")

    motion = lambda system: jp.simulate(system, p, t1=args.t1, dt=args.dt, saveat=ts).x
    plot(args, history, ts, observed, motion(result.model), motion(guess))

    missed = [name for name, e in errors.items() if e > args.tolerance]
    if missed:
        print(f"FAILED: {', '.join(missed)} missed by more than {args.tolerance:.0%}")
        return 1
    print(f"OK: both parameters within {args.tolerance:.0%}")
    return 0


def plot(args, history, ts, observed, fitted, initial):
    import numpy as np

    h = np.asarray(history)
    fig, ax = subplots(1, 3, figsize=(15, 4))
    ax[0].semilogy(h[:, 0])
    ax[0].set(xlabel="iteration", ylabel="relative squared position error", title="loss")
    ax[1].plot(h[:, 1] / args.true_stiffness, label="stiffness / true")
    ax[1].plot(h[:, 2] / args.true_damping, label="damping / true")
    ax[1].axhline(1.0, color="k", lw=0.5)
    ax[1].set(xlabel="iteration", ylabel="fitted / true", title="parameters")
    ax[1].legend()
    for traj, style, label in ((observed, "k-", "observed"), (initial, "C1:", "initial guess"), (fitted, "C0--", "fitted")):
        ax[2].plot(traj[:, -1, 0], traj[:, -1, 1], style, label=label)
    ax[2].set(xlabel="x (m)", ylabel="y (m)", title="free end of the rope", aspect="equal")
    ax[2].legend()
    save(fig, args.out, "fit_spring_constants.png")


if __name__ == "__main__":
    sys.exit(main())
