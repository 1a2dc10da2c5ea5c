"""Fitting helpers: choose the trained leaves, keep them positive, take jitted optax steps.

Small and composable, optax-style: `fit` is a Python loop over one jitted optax step, and each
piece can be used on its own (`trainable` with `eqx.partition`, `squared_error` in any loss).
"""

import pathlib
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optax
from jaxtyping import Array, Float

from ._lbfgs import LBFGS
from ._parameters import Parameters, freeze_zeros, thaw_zeros
from ._serialisation import load, save, saved_header



def trainable(model, where: Callable) -> object:
    """A filter spec (a pytree of bools like `model`) that is `True` exactly at the leaves picked
    by `where(model)` (one leaf or a tuple of them, as in `eqx.tree_at`).

    `params, static = eqx.partition(model, trainable(model, where))` splits the model; index
    arrays and every other leaf stay in `static`, untouched by an optimiser.
    """
    spec = jtu.tree_map(lambda _: False, model)
    picked = where(model)
    n = len(picked) if isinstance(picked, tuple) else 1
    return eqx.tree_at(where, spec, (True,) * n if isinstance(picked, tuple) else True)


class FitResult(eqx.Module):
    r"""What [`jaxparticles.fit`][] and [`jaxparticles.fit_least_squares`][] return.

    **Fields:**

    - `model`: the fitted model.
    - `losses`: `(K + 1,)` after `K` steps: the loss at the start and after each step, so
        `losses[-1]` is the returned model's (for `fit_least_squares`, $\chi^2 = \sum r_i^2$).
    - `history`: the trained leaves at the same iterates, stacked along a new first axis
        `(K + 1, ...)`: shaped like the model, with `None` at every leaf that was not trained;
        read it with the same `where` the fit was given: `stiffness, damping =
        where(result.history)` and `stiffness[k]` the stiffness whose loss is `losses[k]`.
    - `converged`: whether the fit stopped on its tolerance before its step budget.
    - `evaluations`: how many times the loss and its gradient (or the residuals and their
        Jacobian) were evaluated.
    - `message`: `""`, or what went wrong (no convergence within the steps, a solver's
        failure, non-finite residuals at a trial point).
    """

    model: object
    losses: Float[Array, " K1"]
    history: object
    converged: bool = eqx.field(static=True, default=False)
    evaluations: int = eqx.field(static=True, default=0)
    message: str = eqx.field(static=True, default="")


def fit(loss_fn: Callable, model, where: Callable, optimizer=None, steps: int = 100, *,
        positive: bool = True, progress=False, checkpoint=None, every: int = 10, rtol: float = 1e-6) -> FitResult:
    r"""Minimise `loss_fn(model)` over the leaves `where(model)` with an optax optimiser.

    **Arguments:**

    - `loss_fn`: `model -> scalar`, e.g. `squared_error` of a `jp.simulate` against observations.
    - `model`: any pytree (a `jp.System`, or a tuple `(system, particles)`).
    - `where`: picks the trained leaves, e.g. `lambda s: (s.forces[1].stiffness, s.forces[1].damping)`.
    - `optimizer`: [`jaxparticles.LBFGS`][] (the default, `LBFGS()`), or any
        `optax.GradientTransformation` (a line search such as `optax.lbfgs()`'s gets the value
        function it needs). `LBFGS` takes optax's L-BFGS directions with a line search whose
        compiled step evaluates the loss at one place, so the step compiles about as fast as
        one gradient of the loss; `optax.lbfgs()`'s step holds three copies of it.
    - `steps`: optimiser steps.
    - `positive`: if `True` (default), every trained leaf is kept positive: the optimiser works
        on `log` of each (stiffness, damping, masses are positive; steps are relative to their
        size), so every trained value must be `> 0` to start with — a leaf with a value `<= 0`
        is a `ValueError` naming it. `False` trains the values themselves.
    - `progress`: `True` for a `tqdm.auto` progress bar (steps done, rate, time left, loss; it
        renders in notebooks too), or a `tqdm` bar of your own. Default `False`.
    - `checkpoint`: a file path, or `None` (default). The fit then saves its trained values,
        the optimiser's state and the losses and history so far to this file (with
        [`jaxparticles.save`][]) every `every` steps and after the last. If the file exists
        when `fit` starts, it resumes from it: the iterates after resuming are those an
        uninterrupted run takes, bit for bit (the optimiser's whole state is in the file).
        A checkpoint of a fit with another starting model, trained leaves or optimiser is a
        `ValueError`; so is one with more steps done than `steps` (a finished fit's checkpoint
        returns its result without a step). The loss function is not recorded: resume with the
        same one.
    - `every`: steps between checkpoints, a positive integer. Default 10.
    - `rtol`: the fit stops (`converged`) when the loss changed by at most `rtol` of its size
        on two consecutive steps, $|L_{k+1} - L_k| \le$ `rtol` $\max(|L_k|, |L_{k+1}|)$; `0`
        runs every step. Default 1e-6 (float32 losses resolve ~1e-7).

    Returns a [`jaxparticles.FitResult`][] whose `losses` and `history` hold the start and every
    step's iterate (the last is the returned model), `converged` and `evaluations` (loss and
    gradient evaluations, a line search's trials included). A fit that spends its `steps`
    without converging says so in `message`; the weakly determined combinations of parameters
    (see [`jaxparticles.uncertainty`][]) are the last to settle.

    The loss may be NaN where a solve fails (see [`jaxparticles.trajectory_loss`][]). With a line
    search (the default L-BFGS), a trial point whose loss *or gradient* is not finite counts as
    outside the domain (an infinite loss), so the search shortens the step and the iterates stay
    finite. A first-order optimiser has no such recourse: its loss turns NaN. The `losses` are
    those of the accepted iterates.
    """
    optimizer = LBFGS() if optimizer is None else optimizer
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"fit: steps must be a positive integer, got {steps!r}")
    if not (isinstance(rtol, (int, float)) and 0 <= rtol < 1):
        raise ValueError(f"fit: rtol must be a number in [0, 1), got {rtol!r}")
    spec = trainable(model, where)
    params, static = eqx.partition(model, spec)
    Parameters(model, where, bool(positive), "fit")  # floating, finite, and > 0 where trained in log space
    positive = bool(positive)
    to_model = lambda th: _to_model(th, static, positive)
    theta = jtu.tree_map(jnp.log, params) if positive else params
    state = optimizer.init(theta)
    losses, history, start, theta0 = [], [], 0, theta
    if checkpoint is not None:
        checkpoint = pathlib.Path(checkpoint)
        if not isinstance(every, int) or isinstance(every, bool) or every < 1:
            raise ValueError(f"fit: every must be a positive integer, got {every!r}")
        if checkpoint.exists():
            theta, state, losses, history = _resume(checkpoint, theta, state, spec, to_model, steps)
            start = len(losses)
    # Strongly typed iterates: optax's initial state holds weakly typed scalars that its updates
    # return strongly typed, which would make the step compile three times (once per new type).
    theta, state = _like(theta, theta), _like(state, state)
    frozen = freeze_zeros(static)  # its concrete zeros stay constants of the program
    step = lambda th, state: _step(loss_fn, optimizer, positive, frozen, th, state)

    bar = progress_bar(progress, steps)
    if bar is not None and start:
        bar.update(start)
    evaluations, converged = 0, False
    for k in range(start, steps):
        history.append(eqx.filter(to_model(theta), spec))
        theta, state, value, count = step(theta, state)
        evaluations += int(count)
        losses.append(value)
        if checkpoint is not None and ((k + 1) % every == 0 or k + 1 == steps):
            _save_checkpoint(checkpoint, theta0, theta, state, losses, history)
        if bar is not None:
            bar.set_postfix(loss=f"{float(value):.3e}", refresh=False)
            bar.update(1)
        if rtol > 0 and _settled(losses, rtol):
            converged = True
            break
    if bar is not None and bar is not progress:
        bar.close()
    # The returned model's loss: a line search holds it in its state; otherwise one more step
    # is evaluated (the same compiled program) and its update dropped.
    final = optax.tree.get(state, "value") if _stores_value(state) else step(theta, state)[2]
    history.append(eqx.filter(to_model(theta), spec))
    losses.append(jnp.asarray(final, losses[-1].dtype) if losses else final)
    if not converged and rtol > 0 and _settled(losses, rtol):
        converged = True
    message = "" if converged or rtol == 0 else (
        f"fit: no convergence within steps={steps}: the last step changed the loss by "
        f"{_relative_change(losses[-2], losses[-1]):.2e} of its size, more than rtol={rtol:g}; pass more steps")
    stacked = jtu.tree_map(lambda *a: jnp.stack(a), *history)
    return FitResult(model=to_model(theta), losses=jnp.stack(losses), history=stacked, converged=converged,
                     evaluations=evaluations + (0 if _stores_value(state) else 1), message=message)


def _relative_change(a, b) -> float:
    a, b = float(a), float(b)
    scale = max(abs(a), abs(b))
    return abs(b - a) / scale if scale > 0 else 0.0


def _settled(losses, rtol) -> bool:
    """Whether the loss changed by at most `rtol` of its size on each of the last two steps."""
    return len(losses) >= 3 and all(_relative_change(losses[i - 1], losses[i]) <= rtol for i in (-2, -1))


def _evaluations(state):
    """Loss-and-gradient evaluations of one step: a line search's trials, or one."""
    try:
        count = optax.tree.get(state, "num_linesearch_steps")
    except (KeyError, ValueError):
        count = None
    return jnp.ones((), jnp.int32) if count is None else jnp.maximum(count, 1)


def _like(tree, like):
    """`tree`'s array leaves cast to the dtypes of `like`'s, strongly typed (`_like(t, t)`
    drops `t`'s weak types)."""
    return jtu.tree_map(lambda a, b: jax.lax.convert_element_type(a, b.dtype) if eqx.is_array(b) else a, tree, like)


def _save_checkpoint(path, theta0, theta, state, losses, history) -> None:
    tree = {"start": theta0, "theta": theta, "state": state, "losses": jnp.stack(losses),
            "history": jtu.tree_map(lambda *a: jnp.stack(a), *history)}
    save(path, tree, metadata={"fit_checkpoint": {"steps_done": len(losses)}})


def _resume(path, theta, state, spec, to_model, steps):
    """The trained values, optimiser state, losses and history saved at `path` by a fit that
    started from `theta` with optimiser state `state`."""
    header = saved_header(path)
    meta = header.get("metadata", {}).get("fit_checkpoint")
    if meta is None:
        raise ValueError(f"fit: checkpoint {path} is not a fit checkpoint (it was written by jaxparticles.save)")
    done = int(meta["steps_done"])
    if done > steps:
        raise ValueError(f"fit: checkpoint {path} holds {done} steps, more than steps={steps}; pass steps >= {done} or another path")
    loss_dtype = next(r["dtype"] for r in header["leaves"] if r["path"] == "['losses']")
    shape = lambda a: jax.ShapeDtypeStruct((done, *np.shape(a)), a.dtype)
    like = {"start": theta, "theta": theta, "state": state,
            "losses": jax.ShapeDtypeStruct((done,), np.dtype(loss_dtype)),
            "history": jtu.tree_map(shape, eqx.filter(to_model(theta), spec))}
    try:
        saved = load(path, like)
    except ValueError as e:
        raise ValueError(f"fit: checkpoint {path} was written by a fit of other trained leaves or another optimiser ({e})") from None
    same_start = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
                     zip(jtu.tree_leaves(saved["start"]), jtu.tree_leaves(theta)))
    if not same_start:
        raise ValueError(f"fit: checkpoint {path} was written by a fit from another starting model; pass another path to start afresh")
    losses = list(saved["losses"])
    history = [jtu.tree_map(lambda a, k=k: a[k], saved["history"]) for k in range(done)]
    return saved["theta"], saved["state"], losses, history


def _to_model(theta, static, positive: bool):
    return eqx.combine(jtu.tree_map(jnp.exp, theta) if positive else theta, static)


@eqx.filter_jit
def _step(loss_fn, optimizer, positive, static, th, state):
    """One optimiser step from `th`: `(th, state, loss at th, evaluations)`. Compiled once per
    loss function, optimizer and model structure (the functions are static, the model's
    untrained arrays and the iterate are arguments, but for their concrete zeros:
    `freeze_zeros`), so fits that repeat them (another start, a refit) reuse the program."""
    static = thaw_zeros(static)
    objective = lambda t: loss_fn(_to_model(t, static, positive))
    if isinstance(optimizer, LBFGS):  # the loss evaluated at one place in the program
        new_th, new_state, value, count = optimizer.step(_finite_value_and_grad(objective), th, state)
        return _like(new_th, th), _like(new_state, state), value, count
    if _stores_value(state):  # an optax line search: reuse the value and gradient it found
        objective = _outside_where_not_finite(objective)
        value, grad = optax.value_and_grad_from_state(objective)(th, state=state)
    else:  # a first-order optimiser (Adam, SGD, ...)
        value, grad = jax.value_and_grad(objective)(th)
    updates, new_state = optimizer.update(grad, state, th, value=value, grad=grad, value_fn=objective)
    # The same types out as in, so that every step runs the one compiled program.
    return _like(optax.apply_updates(th, updates), th), _like(new_state, state), value, _evaluations(new_state)


def _finite_value_and_grad(objective: Callable) -> Callable:
    """`jax.value_and_grad(objective)`, with an infinite value and a zero gradient wherever its
    value or any entry of its gradient is not finite.

    A line search treats an infinite value as a point outside the domain and shortens its step;
    a finite value with an infinite or NaN gradient (a trajectory on the edge of blowing up)
    would otherwise be accepted and turn the next search direction into NaN.
    """

    def value_and_grad(th):
        value, grad = jax.value_and_grad(objective)(th)
        finite = jnp.isfinite(value)
        for g in jtu.tree_leaves(grad):
            finite = finite & jnp.all(jnp.isfinite(g))
        value = jnp.where(finite, value, jnp.inf)
        return value, jtu.tree_map(lambda g: jnp.where(finite, g, jnp.zeros_like(g)), grad)

    return value_and_grad


def _outside_where_not_finite(objective: Callable) -> Callable:
    """`objective` with `_finite_value_and_grad`'s guard, for an optax line search that
    differentiates the value function it is given: differentiating it evaluates `objective`'s
    value and gradient once, as `jax.value_and_grad` would."""
    value_and_grad = _finite_value_and_grad(objective)

    @jax.custom_vjp
    def guarded(th):
        return value_and_grad(th)[0]

    def forward(th):
        return value_and_grad(th)

    def backward(grad, cotangent):
        return (jtu.tree_map(lambda g: cotangent * g, grad),)

    guarded.defvjp(forward, backward)
    return guarded


def _stores_value(state) -> bool:
    try:
        return optax.tree.get(state, "value") is not None
    except (KeyError, ValueError):
        return False


def progress_bar(progress, steps, desc="fit"):
    if progress is False or progress is None:
        return None
    if progress is True:
        from tqdm.auto import tqdm

        return tqdm(total=steps, desc=desc)
    return progress  # a tqdm bar of the caller's
