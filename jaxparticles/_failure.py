"""Failures of a solve, reported the same way on every path: a run-time error that survives
`jax.jit`, `jax.vmap`, `jax.grad` and `jax.jacfwd`, or a value (`throw=False`).

Two mechanisms, each used by every way of simulating:

- `checked(arrays, conditions)` raises the first failed condition's message (an
  `eqx.branched_error_if`) in a way no derivative can drop;
- `cotangents_checked(tree)` raises when a reverse-mode gradient flowing back into the solve
  becomes non-finite.
"""

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

# diffrax's failure codes (diffrax 0.7), each with the change that most often fixes it; a
# code missing from the installed diffrax is skipped, one not named here gets diffrax's text.
_HINTS = {
    "max_steps_reached": "the solver used its whole step budget (max_steps={max_steps}) before "
    "reaching t1. Pass a larger max_steps=, a larger dt, or looser tolerances for an adaptive solver.",
    "dt_min_reached": "the adaptive step size fell below the controller's dtmin: the system is too "
    "stiff for this solver here. Use an implicit solver (jaxparticles.ImplicitEuler(), diffrax.Kvaerno5()), a smaller stiffness, "
    "or a lower dtmin.",
    "nonlinear_max_steps_reached": "an implicit solver's root finder did not converge. "
    "Use a smaller dt, or looser tolerances or a larger budget: for jaxparticles.ImplicitEuler/ImplicitMidpoint "
    "(newton=True) newton_rtol=, newton_atol=, max_newton_steps=; for diffrax's "
    "implicit solvers a root_finder with looser rtol/atol (e.g. diffrax.VeryChord(rtol=1e-8, atol=1e-8)).",
    "nonlinear_divergence": "an implicit step diverged: in jaxparticles.ImplicitMidpoint a step raised the "
    "energy beyond what the forces can supply (energy_rtol=), in jaxparticles.ImplicitEuler(iterations > 1) its "
    "corrections raised the residual, as simplified-Newton corrections do where stiff contact starts within a "
    "step (use jaxparticles.ImplicitEuler(), one solve a step, or a smaller dt); in jaxparticles.ImplicitEuler "
    "the particles moved faster than any energy they had allows (energy_rtol=): a stiff energy whose "
    "linearisation does not hold it, e.g. a behaviour function whose Hessian vanishes at rest such as "
    "1 - cos(theta) (iterate each step to the exact one, jaxparticles.ImplicitEuler(newton=True), use an energy quadratic in its angle, e.g. jaxparticles.BendCondition, or a smaller dt). "
    "For diffrax's implicit "
    "solvers: a smaller dt, a Newton root finder (root_finder=optimistix.Newton(rtol=1e-8, atol=1e-8)), or an "
    "adaptive stepsize_controller so that diverging steps are retried smaller.",
    "breakdown": "a linear solve broke down or did not converge: in jaxparticles.ImplicitEuler/ImplicitMidpoint, "
    "the conjugate gradients on the step's matrix M + theta h D + theta^2 h^2 K (max_cg_steps= iterations). "
    "Use a smaller dt, or a larger max_cg_steps= or looser rtol=/atol=. (They also stop at a NaN or inf in "
    "that matrix or the step's right-hand side: a force whose Hessian is not finite at the state.)",
}
# Added to the breakdown hint for a system whose linearisation takes an energy's Hessian as it is.
INDEFINITE = (" The likely cause: conjugate gradients need a positive definite matrix, and the Hessians of "
              "this system's multi-particle energies ({names}) are taken as they are, which can be "
              "indefinite (a bending energy on triples of particles is): lower their stiffness, or use a "
              "smaller dt.")
_DIFFRAX_CODES = ("max_steps_reached", "dt_min_reached", "nonlinear_max_steps_reached", "nonlinear_divergence",
                  "singular", "breakdown", "stagnation", "conlim", "nonfinite_input", "nonfinite",
                  "max_steps_rejected", "internal_error")

NONFINITE_STATE = (  # (also diffrax's `nonfinite`)
    "the state became non-finite (NaN or inf) during the solve. The step is most likely too large "
    "for the stiffest spring or contact: explicit solvers need roughly dt < 2*sqrt(m/k) (and "
    "dt < m/k_d for damping). Reduce dt, or use an implicit solver: jaxparticles.ImplicitEuler() (large "
    "fixed steps, matrix-free) or diffrax.Kvaerno5() with an adaptive stepsize_controller (small systems). "
    "With hard constraints, a multiplier solve that did not converge also gives a non-finite state: "
    "give System(constraint_solver=...) more steps, or lineax.SVD() or lineax.LSMR() for redundant constraints."
)
LOST_PAIRS = (
    "contact pairs may have been lost: a neighbour list overflowed its capacities, or a particle "
    "moved more than skin/2 from where its list was built. Build the list with "
    "jaxparticles.neighbor_list(..., skin=, capacity=, cell_capacity=) larger, or simulate with "
    "rebuild_every= (fewer steps between rebuilds)."
)
NONFINITE_GRADIENT = (
    "jaxparticles.simulate: the reverse-mode gradient became non-finite (NaN or inf) inside the "
    "solve, while the motion itself is finite. Most often the sensitivities grow exponentially "
    "over the horizon (chaotic or unstable linearised dynamics, e.g. compressed springs' "
    "transverse modes) and overflow: use a shorter time window, float64 "
    "(jax.config.update('jax_enable_x64', True)), or forward mode for a few parameters "
    "(adjoint=diffrax.ForwardMode() with jax.jacfwd)."
)


def _hint(name: str, item, max_steps, indefinite: tuple[str, ...]) -> str:
    """The text for diffrax's failure code `name` (`item`): what happened and what to change."""
    hint = NONFINITE_STATE if name == "nonfinite" else _HINTS.get(name)
    text = hint.format(max_steps=max_steps) if hint else f"the solve failed: {diffrax.RESULTS[item]}"
    if name == "breakdown" and indefinite:
        text += INDEFINITE.format(names=", ".join(indefinite))
    return text


def message(result, max_steps=None, indefinite: tuple[str, ...] = ()) -> str:
    """What a concrete failed `result` (a `diffrax.RESULTS`) means and what to change, or `""`
    for `successful`. `indefinite` names the system's energies whose Hessians an implicit step
    takes as they are (for a conjugate-gradient breakdown)."""
    for name in _DIFFRAX_CODES:
        item = getattr(diffrax.RESULTS, name, None)
        if item is not None and bool(result == item):
            return _hint(name, item, "max_steps" if max_steps is None else max_steps, indefinite)
    if bool(result == diffrax.RESULTS.successful):
        return ""
    return f"the solve failed: {diffrax.RESULTS[result]}"


def diffrax_conditions(result: diffrax.RESULTS, max_steps, indefinite: tuple[str, ...] = ()) -> list:
    """`(failed, message)` for each of diffrax's failure codes, then one for any other code that
    is not `successful`, for `checked`. Uses diffrax's public `RESULTS` only. `indefinite` as
    for `message`."""
    out = []
    for name in _DIFFRAX_CODES:
        item = getattr(diffrax.RESULTS, name, None)
        if item is None:
            continue
        out.append((result == item, _hint(name, item, max_steps, indefinite)))
    out.append((result != diffrax.RESULTS.successful, "the solve failed (diffrax reported an unsuccessful result)"))
    return out


def checked(arrays, conditions, who: str = "jaxparticles.simulate"):
    """`arrays` (a pytree), checked at run time against `conditions`, a list of `(failed,
    message)` with `failed` a boolean scalar: if any failed, raise the first failed one's message,
    prefixed with `who`. Works under `jit`, `vmap` (raises if any element failed), and under
    jitted `grad` and `jacfwd`, where the check would otherwise be removed with a forward value
    the derivative does not need."""
    if not conditions:
        return arrays
    failed = jnp.stack([jnp.asarray(c) for c, _ in conditions])
    index = jnp.argmax(failed)
    messages = tuple(f"{who}: {m}" for _, m in conditions)
    return _error_if_kept(arrays, jnp.any(failed), index, messages)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _error_if_kept(arrays, pred, index, messages):
    return eqx.branched_error_if(arrays, pred, index, messages)


@_error_if_kept.defjvp
def _error_if_kept_jvp(messages, primals, tangents):
    arrays, pred, index = primals
    checked_arrays = eqx.branched_error_if(arrays, pred, index, messages)
    # A factor (1 + 0 * checked) is needed by every tangent and by its transpose, so neither AD
    # mode can drop the check; 0 * c is not folded for floats (it is NaN for an infinite c).
    first = jax.tree.leaves(checked_arrays)[0]
    keep = 1.0 + 0.0 * jax.lax.stop_gradient(first.reshape(-1)[0])
    kept = jax.tree.map(lambda t: t * keep.astype(t.dtype) if jnp.issubdtype(t.dtype, jnp.inexact) else t, tangents[0])
    return checked_arrays, kept


def cotangents_checked(tree):
    """The identity on `tree`, but in reverse mode the cotangent reaching each floating leaf is
    checked to be finite (raising `NONFINITE_GRADIENT`). Forward mode passes through unchanged."""
    dynamic, static = eqx.partition(tree, eqx.is_inexact_array)
    return eqx.combine(jax.tree.map(_cotangent_checked, dynamic), static)


@jax.custom_jvp
def _cotangent_checked(x):
    return x


@_cotangent_checked.defjvp
def _cotangent_checked_jvp(primals, tangents):
    # The tangent map is the identity, written as a linear solve whose *transpose* (what
    # reverse mode runs) checks its input: the only place a cotangent can be inspected without
    # a custom_vjp, which would break jax.jacfwd.
    (x,), (t,) = primals, tangents

    def transpose_solve(_, b):
        return eqx.error_if(b, ~jnp.all(jnp.isfinite(b)), NONFINITE_GRADIENT)

    t = jax.lax.custom_linear_solve(lambda v: v, t, solve=lambda _, b: b, transpose_solve=transpose_solve)
    return x, t
