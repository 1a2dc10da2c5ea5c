"""The main job: recover a cloth's per-material spring stiffness and damping from noisy motion.

A square cloth of 20 x 20 particles (400) hangs from its two top corners. It is sewn from three
fabrics in vertical stripes, each with its own spring stiffness and damping (structural and
shear springs). Released at rest length, it stretches under gravity, its free top edge sags
between the pins, and its lower edge hits a soft ground. Its simulated positions plus Gaussian
noise (2 mm) are the observations. From a wrong start (stiffness off by -40%/+50%, damping by
+50%/-40%) the six parameters are fitted in two stages: L-BFGS through `jax.grad` of
`jp.simulate` (`jp.trajectory_loss`, `jp.fit`) until its loss settles near the noise floor, then
Levenberg–Marquardt on the residuals divided by the noise (`jp.trajectory_residuals`,
`jp.fit_least_squares`) to the minimum; `jp.uncertainty` then gives every parameter's standard
error and interval. With `--per-spring` every spring gets its own stiffness (about 1500
parameters, L-BFGS only).

The two stages because the start lies near the edge of symplectic Euler's stability (the
denim's damping of 0.3 N s/m at 1 ms): Gauss–Newton's linear model of the residuals is good
near the minimum, where they are noise, but from the start its steps lead into motion that
blows up, and its trust region shrinks to nothing before it arrives; a line search on the loss
gets there, and the least-squares steps then converge in a few iterations.

Prints the loss curve, a table of true vs fitted values with standard errors and 95% intervals,
the uncertainty report, and the wall time; saves plots (loss, parameters over iterations,
observed vs fitted motion) to experiments/out/. Exits non-zero if a material's stiffness misses
by more than 2%, or if a true value lies outside its 99.9% interval.

    python experiments/fit_spring_constants.py            # the default problem
    python experiments/fit_spring_constants.py --per-spring
    python experiments/fit_spring_constants.py --help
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
from _plotting import save, subplots
from jaxparticles import viz

MATERIALS = ("silk", "cotton", "denim")
TRUE_STIFFNESS = (20.0, 40.0, 80.0)  # N/m
TRUE_DAMPING = (0.05, 0.1, 0.2)  # N*s/m
START_STIFFNESS = (0.6, 1.5, 0.6)  # factors of the truth: the wrong start
START_DAMPING = (1.5, 0.6, 1.5)


def make_cloth(n, stiffness, damping, ground):
    """The particles and a system whose forces are `(Gravity, Springs[silk], Springs[cotton],
    Springs[denim])`: a spring belongs to the stripe (thirds along x) holding its midpoint."""
    p, base = jp.scenes.cloth(nx=n, ny=n, size=1.0, mass=0.5, shear=True)
    springs = base.forces[1]
    pairs, rest = np.asarray(springs.pairs), np.asarray(springs.rest_length)
    x = np.asarray(p.x)
    mid = 0.5 * (x[pairs[:, 0], 0] + x[pairs[:, 1], 0])
    material = np.digitize(mid, [1 / 3 + 1e-6, 2 / 3 + 1e-6])
    forces = [base.forces[0]]
    for k in range(len(MATERIALS)):
        sel = material == k
        forces.append(jp.Springs(pairs[sel], stiffness[k], damping[k], rest[sel]))
    floor = jp.Plane(jnp.array([0.0, 0.0, -ground]), jnp.array([0.0, 0.0, 1.0]), stiffness=200.0, damping=0.02)
    return p, jp.System(forces, colliders=[floor])


def spring_params(system):
    """The trained leaves: every material's stiffness, then every material's damping."""
    springs = system.forces[1:]
    return tuple(s.stiffness for s in springs) + tuple(s.damping for s in springs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20, help="particles per side (n*n in all)")
    ap.add_argument("--noise", type=float, default=2e-3, help="observation noise, standard deviation (m)")
    ap.add_argument("--t1", type=float, default=1.0, help="observed time window (s)")
    ap.add_argument("--dt", type=float, default=1e-3, help="time step (s)")
    ap.add_argument("--frames", type=int, default=40, help="observed frames in the window")
    ap.add_argument("--ground", type=float, default=1.08, help="depth of the ground below the pins (m)")
    ap.add_argument("--iterations", type=int, default=40, help="most L-BFGS iterations of the first stage")
    ap.add_argument("--settle", type=float, default=1e-3,
                    help="the first stage stops when the loss changes by less than this fraction over two steps")
    ap.add_argument("--lm-steps", type=int, default=30, help="most Levenberg-Marquardt steps of the second stage")
    ap.add_argument("--per-spring", action="store_true", help="then fit one stiffness per spring (runs in float64)")
    ap.add_argument("--spring-iterations", type=int, default=20, help="L-BFGS iterations of the per-spring stage")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tolerance", type=float, default=0.02, help="relative stiffness error that counts as a miss")
    ap.add_argument("--animate", action="store_true", help="also save the fitted motion as an animated GIF (jaxparticles.viz)")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args(argv)
    if args.per_spring:
        # Per-spring refinements change a float32 loss near the noise floor by less than its
        # resolution (~1e-7 relative): L-BFGS's line search then sees no decrease and stalls.
        jax.config.update("jax_enable_x64", True)
    wall = time.perf_counter()

    p, true = make_cloth(args.n, TRUE_STIFFNESS, TRUE_DAMPING, args.ground)
    start_k = [k * f for k, f in zip(TRUE_STIFFNESS, START_STIFFNESS)]
    start_c = [c * f for c, f in zip(TRUE_DAMPING, START_DAMPING)]
    _, guess = make_cloth(args.n, start_k, start_c, args.ground)
    n_springs = sum(f.pairs.shape[0] for f in true.forces[1:])

    n_steps = int(round(args.t1 / args.dt))
    ts = jnp.linspace(0.0, args.t1, args.frames + 1)[1:]
    # Every step a checkpoint: the state is small (n*n*6 floats), so the backward pass
    # re-runs nothing (diffrax's default keeps O(sqrt(steps)) checkpoints and recomputes).
    sim = dict(dt=args.dt, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=n_steps + 1))
    clean = jp.simulate(true, p, t1=args.t1, saveat=ts, **sim).x
    noisy = clean + args.noise * jax.random.normal(jax.random.key(args.seed), clean.shape, clean.dtype)
    free = ~np.asarray(p.pinned)
    observed = jp.Observations(ts, noisy, mask=free)
    scale = float(jnp.mean(jnp.sum(noisy[:, free] ** 2, axis=-1)))
    loss_fn = jp.trajectory_loss(observed, p, scale=scale, **sim)
    floor = 3 * args.noise**2 / scale  # the loss of the true parameters, in expectation

    print(f"cloth: {p.n} particles ({int(free.sum())} free), {n_springs} springs in {len(MATERIALS)} materials, "
          f"{n_steps} steps of {args.dt:g} s, {args.frames} frames observed with {args.noise * 1e3:g} mm noise")
    fit_start = time.perf_counter()
    result = jp.fit(loss_fn, guess, spring_params, steps=args.iterations, progress=True,
                    rtol=0.0 if args.per_spring else args.settle)
    lbfgs_time = time.perf_counter() - fit_start
    histories, losses1 = [], result.losses
    unc = None
    if not args.per_spring:
        residual_fn = jp.trajectory_residuals(observed, p, sigma=args.noise, **sim)
        lm = jp.fit_least_squares(residual_fn, result.model, spring_params, steps=args.lm_steps, progress=True,
                                  damping=1e-2)
        lm_time = time.perf_counter() - fit_start - lbfgs_time
        print(f"L-BFGS: {len(result.losses) - 1} iterations ({result.evaluations} evaluations), {lbfgs_time:.1f} s; "
              f"Levenberg-Marquardt: {lm.evaluations} evaluations, {lm_time:.1f} s, converged: {lm.converged}")
        histories.append(result.history)
        # chi2 / n per iteration, in the units of the L-BFGS loss (mean squared error / scale)
        result = jp.FitResult(model=lm.model, losses=jnp.concatenate([losses1, lm.losses[1:] * args.noise**2 / (residual_fn.samples * scale)]),
                              history=lm.history, converged=lm.converged, evaluations=lm.evaluations, message=lm.message)
        unc = jp.uncertainty(residual_fn, result.model, spring_params)
    if args.per_spring:
        # Second stage: one stiffness leaf per spring, each starting from its material's fit
        # (from the wrong start directly, ~1500 weakly coupled parameters stall L-BFGS).
        per_spring = eqx.tree_at(lambda s: tuple(f.stiffness for f in s.forces[1:]), result.model,
                                 tuple(jnp.full(f.pairs.shape[0], f.stiffness) for f in result.model.forces[1:]))
        histories.append(result.history)
        result = jp.fit(loss_fn, per_spring, spring_params, steps=args.spring_iterations, progress=True)
        result = eqx.tree_at(lambda r: r.losses, result, jnp.concatenate([losses1, result.losses]))
    fit_time = time.perf_counter() - fit_start
    histories.append(result.history)

    losses = np.asarray(result.losses)
    print(f"\n{'iter':>5} {'loss':>12}   (noise floor {floor:.3e})")
    for i in sorted(set(range(0, len(losses), max(1, len(losses) // 10))) | {len(losses) - 1}):
        print(f"{i:5d} {losses[i]:12.4e}")
    final_loss = float(loss_fn(result.model))

    fitted = spring_params(result.model)
    nm = len(MATERIALS)
    truths = TRUE_STIFFNESS + TRUE_DAMPING
    starts = tuple(start_k) + tuple(start_c)
    stiffness_errors, outside = [], []
    if unc is not None:
        se = unc.stderr
        (lo95, hi95), (lo999, hi999) = unc.interval(0.95), unc.interval(0.999)
        print(f"\n{'material':<9}{'parameter':<17}{'true':>8}{'initial':>9}{'fitted':>10}{'± stderr':>10}{'rel. error':>11}"
              f"   95% interval        {'(truth - fit)/stderr':>20}")
        for k in range(2 * nm):
            name, what = (MATERIALS[k % nm], "stiffness (N/m)" if k < nm else "damping (N s/m)")
            value, error = float(fitted[k]), abs(float(fitted[k]) / truths[k] - 1)
            if k < nm:
                stiffness_errors.append(error)
            if not float(lo999[k]) <= truths[k] <= float(hi999[k]):
                outside.append(f"{name} {what.split()[0]}")
            print(f"{name if k < nm else '':<9}{what:<17}{truths[k]:>8.4g}{starts[k]:>9.4g}{value:>10.5g}"
                  f"{float(se[k]):>10.2g}{error:>11.2e}   [{float(lo95[k]):.5g}, {float(hi95[k]):.5g}]"
                  f"{(truths[k] - value) / float(se[k]):>+14.2f}")
        print("\n" + unc.report())
    else:
        print(f"\n{'material':<9}{'parameter':<17}{'true':>9}{'initial':>10}{'fitted':>11}{'rel. error':>12}")
        for k, name in enumerate(MATERIALS):
            ks = np.asarray(fitted[k])  # per spring: the mean, and the spread of the per-spring errors
            err = ks / TRUE_STIFFNESS[k] - 1
            stiffness_errors.append(abs(float(np.mean(ks)) / TRUE_STIFFNESS[k] - 1))
            print(f"{name:<9}{'stiffness (mean)':<17}{TRUE_STIFFNESS[k]:>9.4g}{start_k[k]:>10.4g}{np.mean(ks):>11.5g}"
                  f"{stiffness_errors[-1]:>12.2e}   per spring: rms {np.sqrt(np.mean(err**2)):.2e}, max {np.max(np.abs(err)):.2e}")
            c = float(fitted[nm + k])
            print(f"{'':<9}{'damping (N s/m)':<17}{TRUE_DAMPING[k]:>9.4g}{start_c[k]:>10.4g}{c:>11.5g}{abs(c / TRUE_DAMPING[k] - 1):>12.2e}")
    wall = time.perf_counter() - wall
    print(f"\nfit: {len(losses) - 1} iterations in {fit_time:.1f} s (compilation included); "
          f"final loss {final_loss:.4e} (noise floor {floor:.4e}); wall time {wall:.1f} s")

    motion = lambda system: jp.simulate(system, p, t1=args.t1, saveat=ts, **sim).x
    plot(args, p, result.losses, histories, np.asarray(ts), np.asarray(noisy), np.asarray(motion(result.model)), np.asarray(motion(guess)))
    fitted_traj = jp.simulate(result.model, p, t1=args.t1, saveat=ts, **sim)
    fig, _ = viz.plot_trajectory(fitted_traj, result.model, frame=len(ts) // 2, title="fitted cloth, t = %.2f s" % float(ts[len(ts) // 2]))
    save(fig, args.out, "fit_spring_constants_cloth.png")
    if args.animate:
        viz.animate(fitted_traj, result.model, args.out / "fit_spring_constants.gif", fps=20)
        print(f"animation saved to {args.out / 'fit_spring_constants.gif'}")

    missed = [name for name, e in zip(MATERIALS, stiffness_errors) if e > args.tolerance]
    if missed:
        print(f"FAILED: the stiffness of {', '.join(missed)} missed by more than {args.tolerance:.0%}")
    if outside:
        print(f"FAILED: the true {', '.join(outside)} lies outside its 99.9% interval")
    if missed or outside:
        return 1
    print(f"OK: every material's stiffness within {args.tolerance:.0%}"
          + (", every true value inside its 99.9% interval" if unc is not None else ""))
    return 0


def plot(args, p, losses, histories, ts, observed, fitted, initial):
    nm = len(MATERIALS)
    fig, ax = subplots(1, 4, figsize=(20, 4.2))
    ax[0].semilogy(np.asarray(losses))
    ax[0].axhline(3 * args.noise**2 / np.mean(np.sum(observed[:, ~np.asarray(p.pinned)] ** 2, -1)), color="k", lw=0.5, ls="--", label="noise floor")
    ax[0].set(xlabel="iteration", ylabel="relative squared position error", title="loss")
    ax[0].legend()
    for k, name in enumerate(MATERIALS):  # a per-spring stage shows its mean stiffness
        ks = [np.asarray(spring_params(h)[k]) for h in histories]
        ks = np.concatenate([a.mean(axis=1) if a.ndim > 1 else a for a in ks])
        cs = np.concatenate([np.asarray(spring_params(h)[nm + k]) for h in histories])
        ax[1].plot(ks / TRUE_STIFFNESS[k], f"C{k}-", label=f"{name} stiffness")
        ax[1].plot(cs / TRUE_DAMPING[k], f"C{k}:", label=f"{name} damping")
    ax[1].axhline(1.0, color="k", lw=0.5)
    ax[1].set(xlabel="iteration", ylabel="fitted / true", title="parameters")
    ax[1].legend(fontsize=7)
    n = args.n
    bottom_mid = (n - 1) * n + n // 2
    for traj, style, label in ((observed, "k.", "observed (noisy)"), (initial, "C1:", "initial guess"), (fitted, "C0-", "fitted")):
        ax[2].plot(ts, traj[:, bottom_mid, 2], style, ms=3, label=label)
    ax[2].axhline(-args.ground, color="0.5", lw=2, label="ground")
    ax[2].set(xlabel="t (s)", ylabel="z (m)", title="bottom-centre particle")
    ax[2].legend(fontsize=7)
    for frame, color in ((len(ts) // 4, "C2"), (len(ts) - 1, "C3")):
        ax[3].plot(observed[frame, :, 0], observed[frame, :, 2], ".", color=color, ms=2, label=f"observed t={ts[frame]:.2f} s")
        ax[3].plot(fitted[frame, :, 0], fitted[frame, :, 2], "x", color="k", ms=2)
    ax[3].plot([], [], "kx", ms=3, label="fitted")
    ax[3].axhline(-args.ground, color="0.5", lw=2)
    ax[3].set(xlabel="x (m)", ylabel="z (m)", title="cloth, front view", aspect="equal")
    ax[3].legend(fontsize=7)
    save(fig, args.out, "fit_spring_constants.png")


if __name__ == "__main__":
    sys.exit(main())
