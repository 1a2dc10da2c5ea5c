"""How much data a fit needs: fitted-parameter error against observation noise and window length.

A rope of 6 particles (stiffness 300 N/m, damping 0.5 N*s/m, 0.5 kg, pinned at one end) is
released with its free end moving; its positions are observed at 50 frames/s with Gaussian
noise. Stiffness and damping are fitted (L-BFGS, 40 iterations, log space) from a start 40% off,
for 8 noise draws per setting; all draws of one window are fitted at once (`jax.vmap` over the
whole optimisation, compiled once). Prints the median and the 90th percentile of the relative
errors, once against the noise (window 1 s) and once against the window (noise 3 mm), and saves
`experiments/out/identifiability.png`.

    python experiments/identifiability.py
"""

import argparse
import pathlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxparticles as jp
from _plotting import save, subplots

TRUE = (300.0, 0.5)
START = (180.0, 0.7)
WHERE = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
FPS, DT, ITERS = 50, 2e-3, 40


def setup():
    p, system = jp.scenes.rope(n=6, length=1.0, mass=0.5, stiffness=TRUE[0], damping=TRUE[1])
    p = jp.Particles(p.x, p.v.at[-1, 1].set(2.0), p.m, p.pinned)
    return p, system


def fit_batch(p, system, window, noisy):
    """Fit every trajectory of `noisy` `(K, T, N, d)`; returns the fitted (stiffness, damping) `(K, 2)`."""
    ts = jnp.arange(1, noisy.shape[1] + 1) / FPS
    start = eqx.tree_at(WHERE, system, tuple(jnp.asarray(a) for a in START))
    params, static = eqx.partition(start, jp.trainable(start, WHERE))
    theta0 = jax.tree_util.tree_map(jnp.log, params)
    opt = optax.lbfgs()

    def one(y):
        loss = jp.trajectory_loss(jp.Observations(ts, y), p, dt=DT)
        objective = lambda th: loss(eqx.combine(jax.tree_util.tree_map(jnp.exp, th), static))
        value_and_grad = optax.value_and_grad_from_state(objective)

        def step(carry, _):
            th, state = carry
            value, grad = value_and_grad(th, state=state)
            updates, state = opt.update(grad, state, th, value=value, grad=grad, value_fn=objective)
            return (optax.apply_updates(th, updates), state), value

        (theta, _), _ = jax.lax.scan(step, (theta0, opt.init(theta0)), None, length=ITERS)
        return jnp.stack([jnp.exp(a) for a in WHERE(eqx.combine(theta, static))])

    return np.asarray(jax.jit(jax.vmap(one))(noisy))


def errors(p, system, window, noise, seeds):
    """Relative errors `(seeds, 2)` of fits to `seeds` noisy observations of `window` seconds."""
    frames = int(round(window * FPS))
    ts = jnp.arange(1, frames + 1) / FPS
    clean = jp.simulate(system, p, t1=float(ts[-1]), dt=DT, saveat=ts).x
    keys = jax.random.split(jax.random.key(0), seeds)
    noisy = clean + noise * jax.vmap(lambda k: jax.random.normal(k, clean.shape))(keys)
    fitted = fit_batch(p, system, window, noisy)
    return np.abs(fitted / np.asarray(TRUE) - 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--noises", type=float, nargs="+", default=[1e-4, 1e-3, 3e-3, 1e-2, 3e-2], help="m")
    ap.add_argument("--windows", type=float, nargs="+", default=[0.1, 0.2, 0.5, 1.0, 2.0], help="s")
    ap.add_argument("--noise", type=float, default=3e-3, help="noise of the window sweep (m)")
    ap.add_argument("--window", type=float, default=1.0, help="window of the noise sweep (s)")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args(argv)
    p, system = setup()
    start = time.perf_counter()

    def row(label, e):
        med, p90 = np.median(e, axis=0), np.percentile(e, 90, axis=0)
        print(f"{label:>12}{med[0]:>14.2e}{p90[0]:>12.2e}{med[1]:>16.2e}{p90[1]:>12.2e}", flush=True)
        return med, p90

    head = f"{'stiffness: median':>26}{'p90':>12}{'damping: median':>16}{'p90':>12}"
    print(f"window {args.window:g} s at {FPS} frames/s, {args.seeds} noise draws per row; relative errors\n")
    print(f"{'noise (m)':>12}{head}")
    # one batch: every noise level and draw of the same window is one vmapped fit
    frames = int(round(args.window * FPS))
    ts = jnp.arange(1, frames + 1) / FPS
    clean = jp.simulate(system, p, t1=float(ts[-1]), dt=DT, saveat=ts).x
    keys = jax.random.split(jax.random.key(0), args.seeds)
    unit = jax.vmap(lambda k: jax.random.normal(k, clean.shape))(keys)
    noisy = jnp.concatenate([clean + s * unit for s in args.noises])
    fitted = fit_batch(p, system, args.window, noisy).reshape(len(args.noises), args.seeds, 2)
    by_noise = [row(f"{s:g}", np.abs(f / np.asarray(TRUE) - 1)) for s, f in zip(args.noises, fitted)]

    print(f"\nnoise {args.noise:g} m; relative errors\n\n{'window (s)':>12}{head}")
    by_window = [row(f"{w:g}", errors(p, system, w, args.noise, args.seeds)) for w in args.windows]
    print(f"\n{len(args.noises) + len(args.windows)} settings x {args.seeds} fits in {time.perf_counter() - start:.0f} s")

    fig, ax = subplots(1, 2, figsize=(11, 4))
    for k, name in enumerate(("stiffness", "damping")):
        ax[0].loglog(args.noises, [m[k] for m, _ in by_noise], f"C{k}o-", label=f"{name} (median)")
        ax[0].fill_between(args.noises, 1e-9, [q[k] for _, q in by_noise], color=f"C{k}", alpha=0.15)
        ax[1].loglog(args.windows, [m[k] for m, _ in by_window], f"C{k}o-", label=f"{name} (median)")
        ax[1].fill_between(args.windows, 1e-9, [q[k] for _, q in by_window], color=f"C{k}", alpha=0.15)
    lo = min(min(m.min() for m, _ in by_noise + by_window), 1e-4) / 3
    for a in ax:
        a.set_ylim(lo, 2.0)
        a.axhline(0.01, color="k", lw=0.5, ls="--")
        a.legend(title="shaded: up to the 90th percentile", fontsize=8)
    ax[0].set(xlabel="observation noise (m)", ylabel="relative error", title=f"against noise (window {args.window:g} s)")
    ax[1].set(xlabel="observed window (s)", ylabel="relative error", title=f"against window (noise {args.noise:g} m)")
    save(fig, args.out, "identifiability.png")


if __name__ == "__main__":
    main()
