"""Convergence order of every solver on a particle system with every kind of force.

A pinned rope with nonlinear damped springs, gravity and drag is integrated to t = 1 s with
fixed steps dt = dt0 / 2^k; the error against a Dopri8 reference (rtol = atol = 1e-13, float64)
gives the measured order (the least-squares slope of log error against log dt), printed beside
the theoretical one. Saves a log-log plot.

    python experiments/convergence_order.py
"""

import argparse
import pathlib

import diffrax
import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import jaxparticles as jp  # noqa: E402
from _plotting import save, subplots  # noqa: E402

NEWTON = dict(root_finder=optx.Newton(rtol=1e-13, atol=1e-13))
SOLVERS = [  # name, solver, theoretical order, coarsest dt
    ("diffrax.Euler", diffrax.Euler(), 1, 1 / 200),
    ("jp.SymplecticEuler", jp.SymplecticEuler(), 1, 1 / 200),
    ("diffrax.ImplicitEuler", diffrax.ImplicitEuler(**NEWTON), 1, 1 / 200),
    ("diffrax.Heun", diffrax.Heun(), 2, 1 / 100),
    ("diffrax.Midpoint", diffrax.Midpoint(), 2, 1 / 100),
    ("diffrax.Ralston", diffrax.Ralston(), 2, 1 / 100),
    ("jp.VelocityVerlet", jp.VelocityVerlet(), 2, 1 / 100),
    ("diffrax.Bosh3", diffrax.Bosh3(), 3, 1 / 50),
    ("diffrax.Kvaerno3", diffrax.Kvaerno3(**NEWTON), 3, 1 / 50),
    ("diffrax.Kvaerno4", diffrax.Kvaerno4(**NEWTON), 4, 1 / 25),
    ("diffrax.Tsit5", diffrax.Tsit5(), 5, 1 / 20),
    ("diffrax.Dopri5", diffrax.Dopri5(), 5, 1 / 20),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=int, default=5, help="number of step sizes per solver")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args()

    p, system = jp.scenes.rope(n=4, length=0.6, mass=4.0, stiffness=40.0, damping=0.5, drag=0.5)
    ref = jp.simulate(system, p, t1=1.0, dt=1e-3, solver=diffrax.Dopri8(),
                      stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13))
    rows = []
    print(f"{'solver':<24}{'theory':>7}{'measured':>10}   errors (max |x|, |v| at t = 1 s) for dt = dt0 / 2^k")
    for name, solver, order, dt0 in SOLVERS:
        dts = dt0 / 2.0 ** np.arange(args.levels)
        errs = []
        for dt in dts:
            traj = jp.simulate(system, p, t1=1.0, dt=float(dt), solver=solver)
            errs.append(float(max(np.abs(traj.x[-1] - ref.x[-1]).max(), np.abs(traj.v[-1] - ref.v[-1]).max())))
        errs = np.asarray(errs)
        keep = errs > 1e-12  # leave out errors at round-off, which carry no order
        slope = np.polyfit(np.log(dts[keep]), np.log(errs[keep]), 1)[0]
        rows.append((name, order, slope, dts, errs))
        print(f"{name:<24}{order:>7}{slope:>10.3f}   " + " ".join(f"{e:.1e}" for e in errs))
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
