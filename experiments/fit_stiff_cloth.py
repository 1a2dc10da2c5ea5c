"""Fit a stiff cloth's stiffness and damping through large implicit steps and through explicit
steps at their stability limit.

A 10 x 10 cloth of 1 g particles with structural and shear springs of k = 2000 N/m and damping
5 N s/m hangs from its top row, with a heavy hem (its bottom row: 10 particles of 0.5 kg).
Released at rest length, the hem drops and bounces at about 3 Hz, stretching the cloth by
centimetres: stiffness shows in the stretch and the bounce's frequency, damping in its decay.
The light particles make it stiff for an explicit solver (its stable step is ~1e-4 s). The
observations are the positions at 20 times over 1 s, made by a fine-step reference (velocity
Verlet at 1/20 of the explicit limit), not by any solver being fitted. From a wrong start
(k x 0.6, damping x 1.5) stiffness and damping are fitted with L-BFGS (`jp.fit`) through:

- `jp.SymplecticEuler` at 0.9 of its largest stable step (found by bisection) for twice the
  true stiffness and damping (the range the line search may try);
- `jp.ImplicitMidpoint` and `jp.ImplicitEuler` at 100 times that limit, and the midpoint rule at
  20 times it.

Prints, for each, the step, the fitted values and their errors, the fit's wall time and XLA's
peak memory of the loss's compiled gradient; `--out DIR` also saves the loss curves.

    python experiments/fit_stiff_cloth.py
    python experiments/fit_stiff_cloth.py --steps 20 --out experiments/out
    python experiments/fit_stiff_cloth.py --rows euler100 midpoint100   # implicit fits only
"""

import argparse
import pathlib
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp
from _plotting import save, subplots
from _timing import peak_mib

K_TRUE, C_TRUE, SIDE, LIGHT, HEM = 2000.0, 5.0, 10, 1e-3, 0.5
TS = np.linspace(0.05, 1.0, 20)


def scene(k=K_TRUE, c=C_TRUE):
    p, system = jp.scenes.cloth(SIDE, SIDE, mass=LIGHT * SIDE**2, stiffness=k, damping=c)
    m = jnp.full(SIDE**2, LIGHT).at[-SIDE:].set(HEM)
    return jp.Particles(p.x, p.v, m, pinned=np.arange(SIDE)), system


def stable(p, system, dt):
    """Whether the whole second of symplectic Euler at `dt` stays finite and within 10 m (a
    slowly growing instability, such as the damping's on the light particles, may take most of
    it to show)."""
    traj = jp.simulate(system, p, t1=1.0, dt=dt, throw=False)
    return bool(traj.result == diffrax.RESULTS.successful) and bool(jnp.all(jnp.isfinite(traj.x))) and float(jnp.max(jnp.abs(traj.x))) < 10.0


def explicit_limit(p, system, k):
    """Symplectic Euler's largest stable step (s) for `system` (stiffness `k`), by bisection
    between 1/100 and 4 times the estimate 2 / omega_max, omega_max^2 ~ 16 k / m (structural and
    shear springs on the light particles; their damping may set a lower limit)."""
    guess = 2.0 / np.sqrt(16 * k / LIGHT)
    lo, hi = guess / 100, guess * 4
    if not stable(p, system, lo):
        raise RuntimeError(f"symplectic Euler is unstable even at {lo:.2e} s")
    for _ in range(14):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(p, system, mid) else (lo, mid)
    return lo


def fit_with(p, truth, observed, solver, dt, steps):
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
    start = eqx.tree_at(where, truth, (jnp.asarray(0.6 * K_TRUE), jnp.asarray(1.5 * C_TRUE)))
    ts = jnp.asarray(TS)

    def loss(system):
        # throw=False: a trial step of the line search beyond the explicit solver's stability
        # limit gives a NaN loss, and L-BFGS's line search shortens the step.
        traj = jp.simulate(system, p, t1=1.0, dt=dt, solver=solver, saveat=ts, throw=False)
        return jp.squared_error(traj.x, observed)

    params, static = eqx.partition(start, jp.trainable(start, where))
    mib = peak_mib(jax.jit(jax.grad(lambda th: loss(eqx.combine(th, static)))).lower(params).compile())
    t = time.perf_counter()
    result = jp.fit(loss, start, where, steps=steps)
    jax.block_until_ready(result.losses)
    seconds = time.perf_counter() - t
    k, c = (float(v) for v in where(result.model))
    return dict(k=k, c=c, seconds=seconds, mib=mib, losses=np.asarray(result.losses))


# The fits: label, solver, and its step as a multiple of symplectic Euler's stable step (for the
# true system, "limit"; for twice its stiffness and damping, "limit_fit").
ROWS = {
    "symplectic": ("jp.SymplecticEuler", jp.SymplecticEuler(), 0.9, "limit_fit"),
    "midpoint100": ("jp.ImplicitMidpoint", jp.ImplicitMidpoint(), 100.0, "limit"),
    "euler100": ("jp.ImplicitEuler", jp.ImplicitEuler(), 100.0, "limit"),
    "midpoint20": ("jp.ImplicitMidpoint", jp.ImplicitMidpoint(), 20.0, "limit"),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="L-BFGS steps per fit (default 30)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="save the loss curves here")
    ap.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS),
                    help="which fits to run (default: all): " + ", ".join(f"{k} ({v[0]})" for k, v in ROWS.items()))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the fits compare small differences of positions

    p, truth = scene()
    limit = explicit_limit(p, truth, K_TRUE)
    steps = {"limit": limit}
    if any(ROWS[key][3] == "limit_fit" for key in args.rows):
        # The explicit fit steps at the limit of the stiffest, most damped system its line search
        # may try (twice the true values): beyond it a trial would diverge.
        steps["limit_fit"] = explicit_limit(p, scene(2 * K_TRUE, 2 * C_TRUE)[1], 2 * K_TRUE)
    reference = jp.simulate(truth, p, t1=1.0, dt=limit / 20, solver=jp.VelocityVerlet(), saveat=jnp.asarray(TS))
    observed = reference.x
    print(f"{SIDE}x{SIDE} cloth with a {HEM * SIDE:g} kg hem, k = {K_TRUE:g} N/m, damping {C_TRUE:g} N s/m; "
          f"symplectic Euler's largest stable "
          f"step {limit:.3e} s; observations by velocity Verlet at {limit / 20:.2e} s", flush=True)
    rows = [(ROWS[key][0], ROWS[key][1], ROWS[key][2] * steps[ROWS[key][3]]) for key in args.rows]
    print(f"{'solver':<22} {'dt (s)':>9} {'dt/limit':>9} {'k (N/m)':>9} {'k err':>8} {'c (N s/m)':>10} {'c err':>8} "
          f"{'fit (s)':>8} {'grad MiB':>9}")
    results = {}
    for name, solver, dt in rows:
        r = fit_with(p, truth, observed, solver, dt, args.steps)
        results[f"{name}, dt = {dt / limit:.3g} x limit"] = r
        print(f"{name:<22} {dt:9.2e} {dt / limit:9.1f} {r['k']:9.1f} {r['k'] / K_TRUE - 1:+8.2%} {r['c']:10.4f} "
              f"{r['c'] / C_TRUE - 1:+8.2%} {r['seconds']:8.1f} {r['mib']:9.1f}", flush=True)
    if args.out is not None:
        fig, ax = subplots(figsize=(6, 3.5))
        for name, r in results.items():
            ax.semilogy(r["losses"], label=name)
        ax.set_xlabel("L-BFGS step")
        ax.set_ylabel("loss (m²)")
        ax.legend()
        save(fig, args.out, "fit_stiff_cloth.png")


if __name__ == "__main__":
    main()
