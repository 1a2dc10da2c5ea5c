"""Penalty springs against hard constraints (Lagrange multipliers), and fits of lengths.

In float64 throughout. Part 1: a pendulum (a 0.5 kg bob on a 1 m rod from a pinned pivot,
released at 1 rad) for 10 s, and a rope of 30 rigid 5 cm links (1.5 kg, pinned at one end,
released horizontal) for 2 s, through

- the penalty `jp.Constraint(jp.Distance(r), ..., stiffness=k)` (k = 1e3 and 1e5 N/m for the
  pendulum, 1e4 and 1e6 N/m for the rope), stepped by symplectic Euler;
- `jp.HardConstraint(jp.Distance(r), ...)` stepped by velocity Verlet, by velocity Verlet projected
  back onto the constraints each step (`jp.ProjectedSolver`), and by `diffrax.Tsit5` at fixed steps (the plain Verlet and Tsit5 rows
  with `project=False`: `jp.simulate` projects fixed steps onto hard constraints by default).

For each: the largest good step (by bisection in [1e-4, 0.1] s: a step is good when 1 s stays
finite with every length within 10 % of its rest value, so a soft penalty can fail at any
step); at dt = 1 ms the worst length error max |c| (m) and energy error max |E - E0| (J) over
the run ("diverged" where it blew up), and its wall time (best of 3, compiled). One figure:
|c|(t) and |E - E0|(t) of the pendulum.

Part 2, fits (L-BFGS, `jp.fit`): a pendulum's rod length and a rope's link length from 20
observed positions over 1 s (made with Tsit5 at 0.1 ms from the true lengths 1.2 m and 6 cm),
each from a start 25 % short, through the hard constraints (projected velocity Verlet, 1 ms).

    python experiments/constrained_dynamics.py
    python experiments/constrained_dynamics.py --out experiments/out
"""

import argparse
import pathlib

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
from _plotting import save, subplots
from _timing import best_time

G = 9.81
GRAVITY = jp.Gravity(jnp.array([0.0, -G]))


def pendulum(length=1.0, theta=1.0):
    x = jnp.array([[0.0, 0.0], [length * np.sin(theta), -length * np.cos(theta)]])
    return jp.Particles(x, m=jnp.array([1.0, 0.5]), pinned=[0]), jnp.array([[0, 1]])


def rope(links=30, link=0.05):
    n = links + 1
    x = jnp.stack([link * jnp.arange(n), jnp.zeros(n)], axis=1)
    return jp.Particles(x, m=1.5 / links, pinned=[0]), jnp.stack([jnp.arange(n - 1), jnp.arange(1, n)], axis=1)


def systems(pairs, link, stiffnesses):
    """(label, system, solver) for each method."""
    rows = [(f"penalty k = {k:.0e} N/m", jp.System([GRAVITY, jp.Constraint(jp.Distance(link), pairs, k)]),
             jp.SymplecticEuler(), {}) for k in stiffnesses]
    hard = jp.System([GRAVITY], constraints=[jp.HardConstraint(jp.Distance(link), pairs)])
    # simulate projects fixed steps onto hard constraints by default; the plain rows opt out.
    rows += [("hard, velocity Verlet", hard, jp.VelocityVerlet(), {"project": False}),
             ("hard, projected Verlet", hard, jp.ProjectedSolver(jp.VelocityVerlet()), {}),
             ("hard, Tsit5", hard, diffrax.Tsit5(), {"project": False})]
    return rows


def lengths(x, pairs):
    return jnp.linalg.norm(x[..., pairs[:, 0], :] - x[..., pairs[:, 1], :], axis=-1)


def energy(x, v, m):
    return 0.5 * jnp.einsum("n,tnd->t", m, v * v) + G * jnp.einsum("n,tn->t", m, x[..., 1])


def stable(system, p, pairs, link, solver, dt, options):
    traj = jp.simulate(system, p, t1=1.0, dt=dt, solver=solver, saveat=jnp.linspace(0.0, 1.0, 21), throw=False,
                       **options)
    ok = bool(traj.succeeded) and bool(jnp.all(jnp.isfinite(traj.x)))
    return ok and float(jnp.max(jnp.abs(lengths(traj.x, pairs) - link))) < 0.1 * link


def largest_stable(system, p, pairs, link, solver, options, lo=1e-4, hi=0.1) -> str:
    """The largest stable step (s) in [lo, hi], by bisection to within 3 %, as text."""
    if stable(system, p, pairs, link, solver, hi, options):
        return f">= {hi:.1e}"
    if not stable(system, p, pairs, link, solver, lo, options):
        return f"< {lo:.1e}"
    for _ in range(8):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(system, p, pairs, link, solver, mid, options) else (lo, mid)
    return f"{lo:.2e}"


def compare(name, p, pairs, link, t1, stiffnesses):
    print(f"\n{name}: {pairs.shape[0]} rod(s) of {link:g} m, {t1:g} s at dt = 1 ms")
    print(f"{'method':<26}{'largest good dt (s)':>22}{'max |c| (m)':>13}{'max |E - E0| (J)':>18}{'wall (s)':>10}")
    ts = jnp.linspace(0.0, t1, 501)
    curves = {}
    for label, system, solver, options in systems(pairs, link, stiffnesses):
        run = eqx.filter_jit(lambda s: jp.simulate(s, p, t1=t1, dt=1e-3, solver=solver, saveat=ts, throw=False,
                                                   **options))
        traj = run(system)
        seconds = best_time(lambda: jax.block_until_ready(run(system).x))
        c = jnp.max(jnp.abs(lengths(traj.x, pairs) - link), axis=-1)
        e = jnp.abs(energy(traj.x, traj.v, p.m) - energy(traj.x[:1], traj.v[:1], p.m)[0])
        dt_max = largest_stable(system, p, pairs, link, solver, options)
        if bool(jnp.all(jnp.isfinite(c))):
            errors = f"{float(c.max()):13.2e}{float(e.max()):18.2e}"
        else:
            errors = f"{'diverged':>13}{'diverged':>18}"
        print(f"{label:<26}{dt_max:>22}{errors}{seconds:10.3f}", flush=True)
        curves[label] = (np.asarray(ts), np.asarray(c), np.asarray(e))
    return curves


def fit_length(name, build, true, steps):
    """Fit a rod or link length from observed positions; `build(length) -> (particles, system)`."""
    ts = jnp.linspace(0.05, 1.0, 20)
    p_true, s_true = build(true)
    observed = jp.simulate(s_true, p_true, t1=1.0, dt=1e-4, solver=diffrax.Tsit5(), saveat=ts).x
    solver = jp.ProjectedSolver(jp.VelocityVerlet())

    def loss(length):
        p, system = build(length)
        return jp.squared_error(jp.simulate(system, p, t1=1.0, dt=1e-3, solver=solver, saveat=ts).x, observed)

    result = jp.fit(loss, jnp.asarray(0.75 * true), lambda m: m, steps=steps)
    fitted = float(result.model)
    print(f"{name:<10} true {true:.4f} m, start {0.75 * true:.4f} m, fitted {fitted:.6f} m "
          f"(error {fitted / true - 1:+.2e}), final loss {float(loss(result.model)):.2e} m²")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="L-BFGS steps per fit (default 20)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="save the figure here")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # drift far below float32's resolution of a length

    p, pairs = pendulum()
    curves = compare("pendulum", p, pairs, 1.0, 10.0, (1e3, 1e5))
    p, pairs = rope()
    compare("rope", p, pairs, 0.05, 2.0, (1e4, 1e6))

    print("\nfits through hard constraints (projected velocity Verlet at 1 ms):")

    def pendulum_model(length):
        p, pairs = pendulum(length)
        return p, jp.System([GRAVITY], constraints=[jp.HardConstraint(jp.Distance(length), pairs)])

    def rope_model(link):
        q, pairs = rope(10, 1.0)
        q = jp.Particles(q.x * link, q.v, q.m, q.pinned)  # straight, horizontal, links of `link`
        return q, jp.System([GRAVITY], constraints=[jp.HardConstraint(jp.Distance(link), pairs)])

    fit_length("pendulum", pendulum_model, 1.2, args.steps)
    fit_length("rope", rope_model, 0.06, args.steps)

    if args.out is not None:
        fig, (a, b) = subplots(1, 2, figsize=(10, 3.5))
        for label, (ts, c, e) in curves.items():
            a.semilogy(ts, np.maximum(c, 1e-16), label=label)  # (0 is drawn at 1e-16)
            b.semilogy(ts, np.maximum(e, 1e-16), label=label)
        a.set_xlabel("t (s)")
        a.set_ylabel("|c| = ||x1 - x2| - L| (m)")
        b.set_xlabel("t (s)")
        b.set_ylabel("|E - E0| (J)")
        a.legend(fontsize=7)
        a.set_title("pendulum, dt = 1 ms: length error")
        b.set_title("energy error")
        save(fig, args.out, "constrained_dynamics.png")


if __name__ == "__main__":
    main()
