"""Energy behaviour of the solvers over long runs: explicit Euler's growth against the bounded,
drift-free error of the symplectic solvers.

An undamped nonlinear chain (4 particles, rest-length springs, gravity, one pin) runs 10^4
fixed steps with each solver in float64. Prints, per solver, the largest energy error, the
drift (mean error over the last tenth minus over the first tenth) and the final error, all
relative to the largest kinetic energy, and saves a plot of energy error against time.

    python experiments/energy_behaviour.py [--steps 10000] [--dt 0.002]
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxparticles as jp  # noqa: E402
from _plotting import save, subplots  # noqa: E402
from problems import ENERGY_SOLVERS, energy_chain  # noqa: E402

def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args()

    p, system = energy_chain()
    ts = jnp.arange(args.steps + 1) * args.dt
    energy = jax.jit(jax.vmap(lambda x, v: system.energy(jp.Particles(x, v, p.m))))
    kinetic = jax.jit(jax.vmap(lambda v: jp.kinetic_energy(jp.Particles(p.x, v, p.m))))

    print(f"{args.steps} steps of dt = {args.dt} s (t = {args.steps * args.dt:g} s); errors relative to max kinetic energy")
    print(f"{'solver':<22}{'kind':<22}{'max |dE|':>11}{'drift':>11}{'final dE':>11}")
    curves = []
    for name, solver, kind in ENERGY_SOLVERS:
        traj = jp.simulate(system, p, t1=args.steps * args.dt, dt=args.dt, solver=solver, saveat=ts, throw=False)
        e = np.asarray(energy(traj.x, traj.v))
        scale = float(np.nanmax(np.asarray(kinetic(traj.v))))
        err = (e - e[0]) / scale
        tenth = args.steps // 10
        drift = err[-tenth:].mean() - err[:tenth].mean()
        curves.append((name, err))
        print(f"{name:<22}{kind:<22}{np.nanmax(np.abs(err)):>11.2e}{drift:>11.2e}{err[-1]:>11.2e}")
    plot(ts, curves, args.out)


def plot(ts, curves, out):
    fig, ax = subplots(1, 2, figsize=(13, 4.5))
    for name, err in curves:
        ax[0].plot(ts, err, label=name, lw=0.8)
        ax[1].semilogy(ts, np.abs(err) + 1e-17, label=name, lw=0.8)
    ax[0].set(xlabel="t (s)", ylabel="(E - E0) / max KE", title="energy error", ylim=(-0.2, 0.5))
    ax[1].set(xlabel="t (s)", ylabel="|E - E0| / max KE", title="energy error (log)")
    ax[0].legend(fontsize=8)
    save(fig, out, "energy_behaviour.png")


if __name__ == "__main__":
    main()
