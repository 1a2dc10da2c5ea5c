"""Fit a triangle cloth's material — warp and weft stretch, shear and bending stiffness — to
noisy marker observations of it draping, with standard errors.

An 8 x 8 `jp.scenes.cloth_mesh` of 0.5 m (0.1 kg), held by its two corners on one edge, falls
from flat and drapes down from them: it stretches along the warp (u, x) and weft (v, y) by
different amounts (the weft is softer), shears in the fans below the corners and bends where
it folds. Every free vertex is observed at 15 times over 1 s with 1 mm of Gaussian noise, from
the true material, with backward Euler at 1/60 s (the solver of the fit, at its step).

From a start off by factors 0.5–1.8, the four values are fitted in log space by
Levenberg–Marquardt on the residuals divided by the noise (`jp.fit_least_squares`, its
Jacobian by forward-mode tangents through the implicit steps); `jp.uncertainty` gives each
value's standard error from the Gauss–Newton curvature at the minimum. Prints the table of truth, start, fit, error and
standard error (and the error in standard errors), and the fit's time. float64.

    python experiments/fit_cloth_material.py [--noise 1e-3] [--seed 0]
"""

import argparse
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp

N, SIZE, MASS, T1, DT = 8, 0.5, 0.1, 1.0, 1 / 60
TS = np.linspace(T1 / 15, T1, 15)
NAMES = ("warp (N/m)", "weft (N/m)", "shear (N/m)", "bending (J)")


class Material(eqx.Module):
    """The cloth's four material values, each a differentiable leaf."""

    warp: jax.Array
    weft: jax.Array
    shear: jax.Array
    bend: jax.Array

    def values(self):
        return (self.warp, self.weft, self.shear, self.bend)


TRUE = (40.0, 15.0, 4.0, 2e-4)
START = (72.0, 7.5, 6.0, 1e-4)


def cloth(material: Material):
    """`(particles, system)` of the cloth made of `material` (concrete values), held at its
    corners (0, 0) and (0.5, 0) m."""
    return jp.scenes.cloth_mesh(N, N, size=SIZE, mass=MASS, stretch=(material.warp, material.weft),
                                shear=material.shear, bend=material.bend, stretch_damping=0.02, shear_damping=0.02,
                                bend_damping=1e-5, pinned=np.array([0, N - 1]))


def with_material(system, material: Material):
    """`system` (a `cloth`) made of `material`: the stretch and shear stiffness per unit area
    divided by each triangle's rest area, as `cloth_mesh` makes them, so `material` may be
    traced."""
    area = system.forces[1].fn.area
    where = lambda s: (s.forces[1].stiffness, s.forces[2].stiffness, s.forces[3].stiffness, s.forces[4].stiffness)
    return eqx.tree_at(where, system, (material.warp / area, material.weft / area, material.shear / area,
                                       material.bend))


def simulate(p, system, material: Material):
    # Forward mode: the least-squares steps take the Jacobian of four values by four tangents.
    return jp.simulate(with_material(system, material), p, T1, DT, solver=jp.ImplicitEuler(), saveat=jnp.asarray(TS),
                       adjoint=diffrax.ForwardMode())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--noise", type=float, default=1e-3, help="marker noise (m)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=30, help="Levenberg-Marquardt steps at most")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    true = Material(*(jnp.asarray(v) for v in TRUE))
    start = Material(*(jnp.asarray(v) for v in START))
    p, system = cloth(true)
    free = ~np.asarray(p.pinned)
    clean = simulate(p, system, true).x
    noisy = clean + args.noise * jax.random.normal(jax.random.key(args.seed), clean.shape, clean.dtype)
    moved_mm = 1e3 * float(jnp.max(jnp.abs(clean[-1] - p.x)))
    print(f"{N} x {N} triangle cloth ({int(free.sum())} free vertices), {len(TS)} frames over {T1:g} s, "
          f"{args.noise * 1e3:g} mm noise; its vertices move up to {moved_mm:.0f} mm")

    def residuals(material):  # (n,), in units of the noise
        return ((simulate(p, system, material).x - noisy)[:, free] / args.noise).ravel()

    where = lambda m: m.values()
    t = time.perf_counter()
    lm = jp.fit_least_squares(residuals, start, where, steps=args.steps)
    total = time.perf_counter() - t
    unc = jp.uncertainty(residuals, lm.model, where, sigma2=1.0, discretisation=False)
    chi2 = float(jnp.sum(residuals(lm.model) ** 2))
    n = residuals(lm.model).size
    print(f"Levenberg-Marquardt: {lm.evaluations} evaluations (converged: {lm.converged}), {total:.1f} s, "
          f"compilation included; chi2 / n = {chi2 / n:.3f} ({n} residuals)")
    stderr = np.asarray(jnp.concatenate([jnp.ravel(s) for s in jax.tree.leaves(unc.stderr)]))
    fitted = [float(v) for v in lm.model.values()]
    print(f"\n{'value':<13}{'truth':>10}{'start':>10}{'fitted':>12}{'error':>9}{'stderr':>9}{'error/stderr':>14}")
    for name, truth, s0, fit, se in zip(NAMES, TRUE, START, fitted, stderr):
        print(f"{name:<13}{truth:>10.4g}{s0:>10.4g}{fit:>12.5g}{fit / truth - 1:>+9.2%}{se / fit:>9.2%}"
              f"{(fit - truth) / se:>+14.2f}")


if __name__ == "__main__":
    main()
