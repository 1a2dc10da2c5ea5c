"""Convergence order of every solver on a particle system with every kind of force.

A pinned rope with nonlinear damped springs, gravity and drag is integrated to t = 1 s with
fixed steps dt = dt0 / 2^k; the error against a Dopri8 reference (rtol = atol = 1e-13, float64)
gives the measured order (the least-squares slope of log error against log dt), printed beside
the theoretical one. Saves a log-log plot.

    python experiments/convergence_order.py
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)


from _plotting import save, subplots  # noqa: E402
from problems import CONVERGENCE_SOLVERS, measured_order  # noqa: E402

def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=int, default=5, help="number of step sizes per solver")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args()

    rows = []
    print(f"{'solver':<33}{'theory':>7}{'measured':>10}   errors (max |x|, |v| at t = 1 s) for dt = dt0 / 2^k")
    for name, solver, order, dt0 in CONVERGENCE_SOLVERS:
        slope, dts, errs = measured_order(solver, dt0, levels=args.levels)
        rows.append((name, order, slope, dts, errs))
        print(f"{name:<33}{order:>7}{slope:>10.3f}   " + " ".join(f"{e:.1e}" for e in errs))
    plot(rows, args.out)


def plot(rows, out):
    fig, ax = subplots(figsize=(8, 6))
    for name, order, slope, dts, errs in rows:
        ax.loglog(dts, errs, "o-", label=f"{name} (p={order}, measured {slope:.2f})")
    ax.set(xlabel="dt (s)", ylabel="max error at t = 1 s", title="convergence order, float64")
    ax.legend(fontsize=7)
    save(fig, out, "convergence_order.png")


if __name__ == "__main__":
    main()
