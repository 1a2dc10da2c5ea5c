"""Fit speed on the main job's cloth: L-BFGS alone against L-BFGS then Levenberg–Marquardt.

The main job's problem (a 20 x 20 cloth of three materials, six parameters, 1000 symplectic
Euler steps, 40 frames with 2 mm noise; `experiments/fit_spring_constants.py`) is fitted from
its wrong start three ways:

- L-BFGS alone, 40 iterations (`jp.fit(..., rtol=0)`), the main job's former fit;
- L-BFGS alone until 150 iterations or its loss settles (`rtol=1e-7`);
- L-BFGS until the loss settles (`rtol=1e-3`), then `jp.fit_least_squares` (the main job);
- the first and the third with `optax.lbfgs()` as the optimiser instead of `jp.fit`'s default
  `jp.LBFGS()` (the same directions; a line search whose compiled step holds three copies of
  the loss's gradient against one).

Each row runs in a process of its own, twice: the first run includes all its compilation, the
second reuses the compiled programs. Printed per row: the
iterations, the loss or residual evaluations, the wall time of both runs, XLA's compile time of
`jp.fit`'s step program (from `jax.monitoring`, in the first run), and how far the
result is from the minimum, as the Gauss–Newton step from it in standard errors
(`jp.uncertainty(...).distance`; 0 at the minimum) and the largest |estimate - minimum| /
stderr over the six parameters, the minimum taken from the main job's row.

    python benchmarks/fit_speed.py
"""

import json
import pathlib
import subprocess
import sys
import time

import diffrax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import jaxparticles as jp  # noqa: E402
from _timing import cpu_model  # noqa: E402
from fit_spring_constants import (  # noqa: E402
    START_DAMPING, START_STIFFNESS, TRUE_DAMPING, TRUE_STIFFNESS, make_cloth, spring_params)


def problem():
    import jax

    p, true = make_cloth(20, TRUE_STIFFNESS, TRUE_DAMPING, 1.08)
    _, guess = make_cloth(20, [k * f for k, f in zip(TRUE_STIFFNESS, START_STIFFNESS)],
                          [c * f for c, f in zip(TRUE_DAMPING, START_DAMPING)], 1.08)
    ts = jnp.linspace(0.0, 1.0, 41)[1:]
    sim = dict(dt=1e-3, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=1001))
    clean = jp.simulate(true, p, t1=1.0, saveat=ts, **sim).x
    noisy = clean + 2e-3 * jax.random.normal(jax.random.key(0), clean.shape, clean.dtype)
    free = ~np.asarray(p.pinned)
    observed = jp.Observations(ts, noisy, mask=free)
    scale = float(jnp.mean(jnp.sum(noisy[:, free] ** 2, axis=-1)))
    loss_fn = jp.trajectory_loss(observed, p, scale=scale, **sim)
    residual_fn = jp.trajectory_residuals(observed, p, sigma=2e-3, **sim)
    return guess, loss_fn, residual_fn


# (name, optimizer: None for jp.fit's default jp.LBFGS or "optax" for optax.lbfgs(), steps, rtol,
# then Levenberg-Marquardt)
ROWS = (("L-BFGS, 40 iterations", None, 40, 0.0, False),
        ("L-BFGS to rtol 1e-7 (at most 150)", None, 150, 1e-7, False),
        ("L-BFGS to rtol 1e-3, then LM", None, 40, 1e-3, True),
        ("optax.lbfgs(), 40 iterations", "optax", 40, 0.0, False),
        ("optax.lbfgs() to rtol 1e-3, then LM", "optax", 40, 1e-3, True))


def one_row(index):
    """Run row `index` twice; print its iterations, evaluations, times and the fitted values."""
    import jax

    import optax

    guess, loss_fn, residual_fn = problem()
    _, optimizer, steps, rtol, then_lm = ROWS[index]
    compile_s = []  # XLA's compile time of jp.fit's step program

    def on_duration(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration" and kwargs.get("fun_name") == "jit(_step)":
            compile_s.append(duration)

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    optimizer = optax.lbfgs() if optimizer == "optax" else None

    def run():
        first = jp.fit(loss_fn, guess, spring_params, optimizer, steps=steps, rtol=rtol)
        if not then_lm:
            return first.model, f"{len(first.losses) - 1}", f"{first.evaluations}"
        second = jp.fit_least_squares(residual_fn, first.model, spring_params, steps=30, damping=1e-2)
        return second.model, f"{len(first.losses) - 1} + {len(second.losses) - 1}", f"{first.evaluations} + {second.evaluations}"

    times = []
    for _ in range(2):
        t = time.perf_counter()
        model, iterations, evaluations = run()
        jax.block_until_ready(spring_params(model))
        times.append(time.perf_counter() - t)
    print(json.dumps({"iterations": iterations, "evaluations": evaluations, "times": times, "step_compile": sum(compile_s),
                      "values": [float(a) for a in spring_params(model)]}))


def main():
    import equinox as eqx
    import jax

    results = []
    for index in range(len(ROWS)):
        out = subprocess.run([sys.executable, __file__, "--row", str(index)], capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    guess, _, residual_fn = problem()
    models = [eqx.tree_at(spring_params, guess, tuple(jnp.asarray(v) for v in r["values"])) for r in results]
    reference = jp.uncertainty(residual_fn, models[2], spring_params, discretisation=False)
    se = np.sqrt(np.diag(reference.covariance))
    print(f"CPU: {cpu_model()}; jax {jax.__version__}; float32; the main job's cloth (6 parameters, "
          f"{residual_fn.size} residuals)\n")
    print(f"{'fit':<36}{'iterations':>12}{'evaluations':>13}{'first run (s)':>15}{'second run (s)':>16}"
          f"{'step compile (s)':>18}{'GN step (stderr)':>18}{'max |off| / stderr':>20}")
    for (name, *_), r, model in zip(ROWS, results, models):
        unc = jp.uncertainty(residual_fn, model, spring_params, discretisation=False)
        off = np.max(np.abs(np.array(r["values"]) - reference.estimate) / se)
        print(f"{name:<36}{r['iterations']:>12}{r['evaluations']:>13}{r['times'][0]:>15.1f}{r['times'][1]:>16.1f}"
              f"{r['step_compile']:>18.1f}{unc.distance:>18.3f}{off:>20.3f}")


if __name__ == "__main__":
    import warnings

    warnings.simplefilter("ignore", UserWarning)  # the off-minimum rows warn by design
    if len(sys.argv) == 3 and sys.argv[1] == "--row":
        one_row(int(sys.argv[2]))
    else:
        main()
