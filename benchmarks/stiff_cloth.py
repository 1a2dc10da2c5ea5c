"""Stiff cloth: implicit steps against explicit ones, per second of simulated motion.

The workload: a float32 64 x 64 cloth of 0.5 kg (structural, shear and bend springs on the grid
path, `GridSprings`), hung from two corners under gravity, falling from rest for 1 s, at
spring stiffness k = 1e3 ... 1e6 N/m. Rows:

- `jp.ImplicitEuler` and `jp.ImplicitMidpoint` at dt = 1/60 s and 1/240 s (the whole second);
- `jp.SymplecticEuler` at 0.9 of its largest stable step, found by bisection (a step is stable
  when 0.05 s of motion stay finite and within 10 m);
- `diffrax.Tsit5` with a PID controller (rtol 1e-3, atol 1e-6).

Explicit rows take thousands of steps per second of motion: they are timed over a window of at
most 2000 steps (Tsit5: 300 stable steps, at most 0.02 s) and scaled to one second (their cost
per step is steady).
Each forward time is the best of 3 calls; then the gradient of a loss of the final positions
with respect to (stiffness, damping), its time (scaled the same way for explicit rows) and
XLA's peak memory of the compiled gradient of the whole second.

`diffrax.Kvaerno5` (PID rtol 1e-3, atol 1e-6, from dt = 1/240 s; timed over 0.1 s and scaled)
runs on cloths of side at most 16 only (`--side 8`, `--side 16`), and in float64: in float32
its chord iterations do not converge at large steps on this cloth, and its steps fall to about
1e-6 s. It forms the dense Jacobian of all `n = 6 side^2` unknowns and LU-factorises it: `n^2`
floats and about `n^3 / 3` operations per factorisation. At side 64 that is 4.8 GB in float64
and about 5 10^12 operations per factorisation.

    python benchmarks/stiff_cloth.py                      # k = 1e3 1e4 1e5 1e6, side 64
    python benchmarks/stiff_cloth.py --side 32 --ks 1e5   # a smaller, quicker run
    python benchmarks/stiff_cloth.py --side 8             # with diffrax.Kvaerno5 rows
    python benchmarks/stiff_cloth.py --ks 1e5 --implicit-only   # the implicit rows alone
"""

import argparse
import pathlib
import sys
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))
from _timing import best_time, cpu_model, peak_mib

MASS, DAMPING, T1 = 0.5, 0.01, 1.0
# diffrax.Kvaerno5's dense Jacobian: run on cloths up to this side.
KVAERNO_MAX_SIDE = 16


def cloth(side, k, jp=jp):
    """The workload's cloth at stiffness `k`, built with the package `jp` (`benchmarks/ab_speed.py`
    passes an earlier version of it)."""
    return jp.scenes.cloth(side, side, mass=MASS, stiffness=k, damping=DAMPING, bend=True, layout="grid")


def make_run(p, solver, dt, t1, controller=None, jp=jp):
    kwargs = dict(solver=solver, t1=t1, dt=dt, throw=False)
    if controller is not None:
        kwargs.update(stepsize_controller=controller, max_steps=200_000)

    def run(system):
        traj = jp.simulate(system, p, **kwargs)
        return traj.x[-1], traj.result == diffrax.RESULTS.successful

    def loss(params, system):
        system = eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), system,
                             ((params[0],) * len(system.forces[1].offsets), (params[1],) * len(system.forces[1].offsets)))
        x, _ = run(system)
        return jnp.mean((x - p.x) ** 2)

    return jax.jit(run), jax.jit(jax.grad(loss)), loss


def stable(p, system, dt, window=0.05):
    x, ok = make_run(p, jp.SymplecticEuler(), dt, window)[0](system)
    return bool(ok) and bool(jnp.all(jnp.isfinite(x))) and float(jnp.max(jnp.abs(x))) < 10.0


def largest_stable_step(p, system, k, side):
    """Bisection between a step that is stable and one that is not, from the estimate
    2 / omega_max with omega_max^2 ~ 24 k / m (six springs a particle, each pulling both ways)."""
    m = MASS / side**2
    guess = 2.0 / np.sqrt(24 * k / m)
    lo, hi = guess / 4, guess * 4
    while not stable(p, system, lo):
        lo /= 2
    while stable(p, system, hi):
        hi *= 2
    for _ in range(8):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(p, system, mid) else (lo, mid)
    return lo


def measure(p, system, solver, dt, window, controller=None):
    """(forward s per second of motion, gradient s per second, gradient peak MiB, ok, gradient
    ok). A gradient whose reverse pass raises (a transposed solve that did not converge) is
    reported as failed, with the forward pass's row kept."""
    run, grad, loss = make_run(p, solver, dt, window, controller)
    params = jnp.array([system.forces[1].stiffness[0], system.forces[1].damping[0]])
    run, grad = run.lower(system).compile(), grad.lower(params, system).compile()  # compiled once each
    scale = T1 / window
    forward = best_time(run, system) * scale
    x, ok = run(system)
    ok = bool(ok) and bool(jnp.all(jnp.isfinite(x)))
    try:
        g_time = best_time(grad, params, system, repeats=2) * scale
        grad_ok = bool(jnp.all(jnp.isfinite(grad(params, system))))
    except jax.errors.JaxRuntimeError as error:
        print(f"  (gradient failed: {str(error).strip().splitlines()[-1][:160]})", file=sys.stderr)
        g_time, grad_ok = float("nan"), False
    full_grad = grad if window == T1 else make_run(p, solver, dt, T1, controller)[1].lower(params, system).compile()
    return forward, g_time, peak_mib(full_grad), ok, grad_ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=64)
    ap.add_argument("--ks", type=float, nargs="+", default=[1e3, 1e4, 1e5, 1e6])
    ap.add_argument("--implicit-only", action="store_true",
                    help="only the implicit rows (no explicit rows, no search for the stable step)")
    args = ap.parse_args(argv)
    print(f"jax {jax.__version__} on {jax.default_backend()} ({cpu_model()}); float32; {args.side}x{args.side} cloth, "
          f"{MASS} kg, damping {DAMPING} N s/m; times per second of motion")
    print(f"{'k (N/m)':>8}  {'solver':<34} {'dt (s)':>9} {'forward (s)':>12} {'gradient (s)':>13} "
          f"{'grad/fwd':>9} {'grad MiB':>9}  vs best explicit")
    for k in args.ks:
        p, system = cloth(args.side, k)
        rows = []
        if not args.implicit_only:
            dt_max = largest_stable_step(p, system, k, args.side)
            dt_se = 0.9 * dt_max
            rows = [
                ("jp.SymplecticEuler (0.9 x stable)", jp.SymplecticEuler(), dt_se, min(T1, 2000 * dt_se), None),
                ("diffrax.Tsit5, PID 1e-3/1e-6", diffrax.Tsit5(), dt_se, min(T1, 0.02, 300 * dt_se),
                 diffrax.PIDController(rtol=1e-3, atol=1e-6)),
            ]
        rows += [
            ("jp.ImplicitEuler", jp.ImplicitEuler(), 1 / 60, T1, None),
            ("jp.ImplicitEuler", jp.ImplicitEuler(), 1 / 240, T1, None),
            ("jp.ImplicitMidpoint", jp.ImplicitMidpoint(), 1 / 60, T1, None),
            ("jp.ImplicitMidpoint", jp.ImplicitMidpoint(), 1 / 240, T1, None),
        ]
        if args.side <= KVAERNO_MAX_SIDE and not args.implicit_only:
            rows.append(("diffrax.Kvaerno5 (float64), PID", diffrax.Kvaerno5(), 1 / 240, min(T1, 0.1),
                         diffrax.PIDController(rtol=1e-3, atol=1e-6)))
        results, best_explicit = [], np.inf
        for name, solver, dt, window, controller in rows:
            t = time.perf_counter()
            if "float64" in name:
                with jax.enable_x64(True):
                    fwd, g, mib, ok, grad_ok = measure(*cloth(args.side, k), solver, dt, window, controller)
            else:
                fwd, g, mib, ok, grad_ok = measure(p, system, solver, dt, window, controller)
            results.append((name, dt, fwd, g, mib, ok, grad_ok))
            if "Implicit" not in name and "Kvaerno" not in name and ok:
                best_explicit = min(best_explicit, fwd)
            print(f"  ({name} at dt={dt:.3g}: measured in {time.perf_counter() - t:.0f} s)", file=sys.stderr)
        for name, dt, fwd, g, mib, ok, grad_ok in results:
            implicit = "Implicit" in name or "Kvaerno" in name
            speedup = f"{best_explicit / fwd:8.1f}x faster" if implicit and ok and np.isfinite(best_explicit) else ""
            status = "" if ok else "   FAILED (non-finite or unconverged)"
            status += "" if grad_ok else "   gradient FAILED (non-finite, or a reverse-pass solve did not converge)"
            print(f"{k:8.0e}  {name:<34} {dt:9.2e} {fwd:12.3f} {g:13.3f} {g / fwd:9.2f} {mib:9.1f}  {speedup}{status}")
        if not args.implicit_only:
            print(f"{'':8}  (symplectic Euler's largest stable step: {dt_max:.3e} s)")


if __name__ == "__main__":
    main()
