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
import jax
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

    # Train log-parameters: positivity by construction, and steps relative to the size.
    def with_params(log_params):
        k, c = jnp.exp(log_params)
        return eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), true_system, (k, c))

    @jax.jit
    def loss_fn(log_params):
        traj = jp.simulate(with_params(log_params), p, t1=args.t1, dt=args.dt, saveat=ts)
        return jnp.mean(jnp.sum((traj.x - observed) ** 2, axis=-1)) / jnp.mean(jnp.sum(observed**2, axis=-1))

    # L-BFGS with a zoom line search: the loss is smooth and deterministic, and a quasi-Newton
    # step resolves the weakly identified damping far sooner than a first-order method.
    opt = optax.lbfgs() if args.optimizer == "lbfgs" else optax.adam(args.lr)
    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    @jax.jit
    def step(log_params, state):
        loss, grad = value_and_grad(log_params, state=state)
        updates, state = opt.update(grad, state, log_params, value=loss, grad=grad, value_fn=loss_fn)
        return optax.apply_updates(log_params, updates), state, loss

    log_params = jnp.log(jnp.array([args.init_stiffness, args.init_damping]))
    state = opt.init(log_params)
    history = []
    start = time.perf_counter()
    print(f"{'iter':>5} {'loss':>12} {'stiffness':>11} {'damping':>9}")
    for i in range(args.iterations):
        k, c = map(float, jnp.exp(log_params))
        log_params, state, loss = step(log_params, state)
        history.append((float(loss), k, c))
        if i % max(1, args.iterations // 20) == 0 or i == args.iterations - 1:
            print(f"{i:5d} {float(loss):12.4e} {k:11.4f} {c:9.5f}")
    elapsed = time.perf_counter() - start
    k, c = map(float, jnp.exp(log_params))
    final_loss = float(loss_fn(log_params))
    errors = {"stiffness": abs(k / args.true_stiffness - 1), "damping": abs(c / args.true_damping - 1)}

    print(f"\nfit in {elapsed:.1f} s ({args.iterations} iterations), final loss {final_loss:.3e}")
    print(f"{'parameter':<12}{'true':>10}{'initial':>10}{'fitted':>12}{'rel. error':>12}")
    print(f"{'stiffness':<12}{args.true_stiffness:>10.4g}{args.init_stiffness:>10.4g}{k:>12.6g}{errors['stiffness']:>12.2e}")
    print(f"{'damping':<12}{args.true_damping:>10.4g}{args.init_damping:>10.4g}{c:>12.6g}{errors['damping']:>12.2e}")

    plot(args, history, ts, observed, jp.simulate(with_params(log_params), p, t1=args.t1, dt=args.dt, saveat=ts).x,
         jp.simulate(with_params(jnp.log(jnp.array([args.init_stiffness, args.init_damping]))), p, t1=args.t1, dt=args.dt, saveat=ts).x)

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
