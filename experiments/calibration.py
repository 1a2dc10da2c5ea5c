"""Are the uncertainties calibrated? Fit many noise draws and count how often the intervals cover.

A hanging chain of four particles (three free, 2-D) with damped springs and drag is observed
for 1 s at 25 frames/s with 1 mm Gaussian noise. Its stiffness, spring damping and drag are
fitted to each of `--draws` noise draws by Levenberg–Marquardt (`jp.fit_least_squares`, from a
start 30% off), and `jp.uncertainty` gives each draw's standard errors and intervals. If they
are right, the 68% and 95% intervals cover the true values in 68% and 95% of the draws (within
the binomial error sqrt(p (1 - p) / draws)), and the mean standard error equals the spread of
the estimates (within that spread's own error, about 1/sqrt(2 draws)).

With `--cloth K` the main job's cloth (six parameters, 47 760 residuals) is fitted to K noise
draws too, each from the true values (the minimum a fit from the main job's wrong start
reaches), the same counts printed.

Prints a table and saves a figure of the normalised errors (estimate - truth) / stderr against
the unit normal.

With `--hosts ADDRESS --num-processes N --process-id I` the draws are split across N
processes (hosts) joined by `jp.initialize_hosts`: each fits every N-th draw, the results are
gathered, and every process prints the same table as one process would (process 0 saves
the figure). Start the same command on each host, its own `--process-id` on each, `ADDRESS` the
`host:port` of process 0.

    python experiments/calibration.py                 # the chain, 200 draws
    python experiments/calibration.py --cloth 20      # and the cloth, 20 draws
    python experiments/calibration.py --hosts 10.0.0.1:4567 --num-processes 2 --process-id 0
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

LEVELS = (0.68, 0.95)


def chain():
    """The chain: stiffness 200 N/m, damping 0.3 N s/m, drag 0.1 N s/m; released from a tilt."""
    p, system = jp.scenes.rope(n=4, length=0.6, mass=0.4, stiffness=200.0, damping=0.3, drag=0.1)
    x = p.x.at[1:, 1].set(-0.05 * jnp.arange(1, 4))
    return jp.Particles(x, p.v, p.m, p.pinned), system


CHAIN_WHERE = lambda m: (m[0].forces[1].stiffness, m[0].forces[1].damping, m[0].forces[2].k)
CHAIN_NAMES = ("stiffness", "damping", "drag")


def fit_draw(residual_fn, where, start_model, y, truth):
    """`(estimate (P,), stderr (P,), inside (levels, P))` of one draw's fit."""
    fit = jp.fit_least_squares(residual_fn, (start_model, y), where)
    unc = jp.uncertainty(residual_fn, fit.model, where, sigma2=1.0)
    inside = []
    for level in LEVELS:
        lo, hi = unc.interval(level)
        inside.append([float(a) <= v <= float(c) for a, v, c in zip(lo, truth, hi)])
    return (np.asarray(unc.estimate, float), np.concatenate([np.ravel(a) for a in unc.stderr]).astype(float),
            np.asarray(inside, float))


def fit_all(residual_fn, where, start_model, draws_y, truth):
    """Every draw's `fit_draw`, stacked: this process fits every `jax.process_count()`-th draw
    from its `jax.process_index()`, and with several processes the results are gathered, so
    each process returns all of them."""
    b, count, index = len(draws_y), jax.process_count(), jax.process_index()
    mine = {k: fit_draw(residual_fn, where, start_model, draws_y[k], truth) for k in range(index, b, count)}
    if count == 1:
        return [np.stack([mine[k][j] for k in range(b)]) for j in range(3)]
    from jax.experimental import multihost_utils

    p = len(truth)
    full = [np.full((b, p), np.nan), np.full((b, p), np.nan), np.full((b, len(LEVELS), p), np.nan)]
    for k, values in mine.items():
        for j in range(3):
            full[j][k] = values[j]
    gathered = [np.asarray(multihost_utils.process_allgather(a)) for a in full]  # (processes, b, ...)
    return [g[np.arange(b) % count, np.arange(b)] for g in gathered]


def run(residual_fn, where, start_model, draws_y, names, truth, label):
    """Fit each draw (data in the model's second slot), and count the coverage."""
    t = time.perf_counter()
    estimates, errors, hits = fit_all(residual_fn, where, start_model, draws_y, truth)
    inside = {level: [row[i] > 0.5 for row in hits] for i, level in enumerate(LEVELS)}
    elapsed = time.perf_counter() - t
    b = len(draws_y)
    print(f"\n{label}: {b} noise draws, fitted in {elapsed:.1f} s")
    print(f"{'parameter':<12}{'true':>9}{'mean fit':>11}" + "".join(f"{f'{lv:.0%} coverage':>22}" for lv in LEVELS)
          + f"{'mean stderr / spread':>26}")
    rows = []
    for k, name in enumerate(names):
        cov = [np.mean([hit[k] for hit in inside[lv]]) for lv in LEVELS]
        spread = np.std(estimates[:, k], ddof=1)
        ratio = np.mean(errors[:, k]) / spread
        ratio_err = ratio / np.sqrt(2 * (b - 1))
        cells = "".join(f"{f'{c:.3f} ± {np.sqrt(lv * (1 - lv) / b):.3f}':>22}" for c, lv in zip(cov, LEVELS))
        print(f"{name:<12}{truth[k]:>9.4g}{np.mean(estimates[:, k]):>11.5g}{cells}{f'{ratio:.3f} ± {ratio_err:.3f}':>26}")
        rows.append((cov, ratio, ratio_err))
    return estimates, errors, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=200, help="noise draws of the chain")
    ap.add_argument("--noise", type=float, default=1e-3, help="observation noise (m)")
    ap.add_argument("--cloth", type=int, default=0, help="noise draws of the main job's cloth (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    ap.add_argument("--hosts", help="host:port of process 0, to split the draws across processes")
    ap.add_argument("--num-processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    args = ap.parse_args(argv)
    if args.hosts:
        jp.initialize_hosts(args.hosts, args.num_processes, args.process_id)
    wall = time.perf_counter()

    p, true = chain()
    ts = jnp.arange(1, 26) * 0.04
    dt = 2e-3
    free = ~np.asarray(p.pinned)
    clean = jp.simulate(true, p, t1=1.0, dt=dt, saveat=ts).x

    def residual(model):
        system, y = model
        traj = jp.simulate(system, p, t1=1.0, dt=dt, saveat=ts, throw=False, adjoint=diffrax.ForwardMode())
        return jp.residuals(traj, jp.Observations(ts, y, mask=free), sigma=args.noise)

    keys = jax.random.split(jax.random.key(args.seed), args.draws)
    draws = [clean + args.noise * jax.random.normal(k, clean.shape, clean.dtype) for k in keys]
    truth = np.array([200.0, 0.3, 0.1])
    start = eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping, s.forces[2].k), true,
                        tuple(jnp.asarray(v) for v in truth * np.array([0.7, 1.3, 0.7])))
    print(f"chain: {int(free.sum())} free particles, {len(ts)} frames over 1 s, {args.noise * 1e3:g} mm noise, "
          f"symplectic Euler at {dt * 1e3:g} ms")
    est, err, rows = run(residual, CHAIN_WHERE, start, draws, CHAIN_NAMES, truth, "chain")
    results = [("chain", est, err, truth, CHAIN_NAMES)]

    if args.cloth:
        sys.path.insert(0, str(pathlib.Path(__file__).parent))
        from fit_spring_constants import MATERIALS, TRUE_DAMPING, TRUE_STIFFNESS, make_cloth

        cp, csys = make_cloth(20, TRUE_STIFFNESS, TRUE_DAMPING, 1.08)
        cts = jnp.linspace(0.0, 1.0, 41)[1:]
        cfree = ~np.asarray(cp.pinned)
        cclean = jp.simulate(csys, cp, t1=1.0, dt=1e-3, saveat=cts).x
        noise = 2e-3

        def cloth_residual(model):
            system, y = model
            traj = jp.simulate(system, cp, t1=1.0, dt=1e-3, saveat=cts, throw=False, adjoint=diffrax.ForwardMode())
            return jp.residuals(traj, jp.Observations(cts, y, mask=cfree), sigma=noise)

        cwhere = lambda m: tuple(f.stiffness for f in m[0].forces[1:]) + tuple(f.damping for f in m[0].forces[1:])
        ckeys = jax.random.split(jax.random.key(args.seed + 1), args.cloth)
        cdraws = [cclean + noise * jax.random.normal(k, cclean.shape, cclean.dtype) for k in ckeys]
        ctruth = np.array(TRUE_STIFFNESS + TRUE_DAMPING)
        names = tuple(f"{m} k" for m in MATERIALS) + tuple(f"{m} c" for m in MATERIALS)
        cest, cerr, _ = run(cloth_residual, cwhere, csys, cdraws, names, ctruth, "cloth (the main job's)")
        results.append(("cloth", cest, cerr, ctruth, names))

    if jax.process_index() == 0:
        plot(args, results)
    print(f"\nwall time {time.perf_counter() - wall:.1f} s")
    ok = all(abs(c - lv) <= 3 * np.sqrt(lv * (1 - lv) / args.draws) for cov, _, _ in rows for c, lv in zip(cov, LEVELS))
    ok &= all(abs(ratio - 1) <= 0.1 for _, ratio, _ in rows)
    print("OK: the chain's coverage within 3 binomial errors of nominal, stderr / spread within 10% of 1" if ok else
          "FAILED: the chain's intervals are not calibrated")
    return 0 if ok else 1


def plot(args, results):
    fig, axes = subplots(1, len(results), figsize=(6.5 * len(results), 4.2), squeeze=False)
    grid = np.linspace(-4, 4, 200)
    for ax, (label, est, err, truth, names) in zip(axes[0], results):
        z = (est - truth) / err
        bins = np.linspace(-4, 4, 17 if len(z) >= 100 else 9)
        for k, name in enumerate(names):
            ax.hist(z[:, k], bins=bins, density=True, histtype="step", lw=1.5, label=name)
        ax.plot(grid, np.exp(-grid**2 / 2) / np.sqrt(2 * np.pi), "k--", lw=1, label="unit normal")
        ax.set(xlabel="(estimate - truth) / stderr", ylabel="density", title=f"{label}: {len(z)} noise draws")
        ax.legend(fontsize=7)
    save(fig, args.out, "calibration.png")


if __name__ == "__main__":
    sys.exit(main())
