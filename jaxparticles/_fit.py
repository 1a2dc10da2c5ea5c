"""Fitting helpers: choose the trained leaves, keep them positive, take jitted optax steps.

Small and composable, optax-style: `fit` is a loop over `make_step`, and each piece can be used
on its own (`trainable` with `eqx.partition`, `squared_error` in any loss).
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import optax
from jaxtyping import Array, Float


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


def squared_error(predicted: Float[Array, "T N d"], observed: Float[Array, "T N d"], mask=None):
    r"""Mean squared distance $\frac{1}{T N_\text{obs}} \sum_{t, i \in \text{obs}} |x_{ti} - y_{ti}|^2$
    (m²) between predicted and observed positions (or velocities), over the particles with
    `mask` `(N,)` true (default: all)."""
    err = jnp.sum((predicted - observed) ** 2, axis=-1)  # (T, N)
    if mask is None:
        return jnp.mean(err)
    w = jnp.asarray(mask, err.dtype)
    return jnp.sum(err * w) / (err.shape[0] * jnp.sum(w))


class FitResult(eqx.Module):
    """What `fit` returns: the fitted `model`, the `losses` `(steps,)` (the loss before each
    step), and `history`: the trained leaves before each step, stacked along a new first axis."""

    model: object
    losses: Float[Array, " steps"]
    history: object


def fit(loss_fn: Callable, model, where: Callable, optimizer=None, steps: int = 100, *,
        positive: bool = True, progress: bool = False) -> FitResult:
    r"""Minimise `loss_fn(model)` over the leaves `where(model)` with an optax optimiser.

    **Arguments:**

    - `loss_fn`: `model -> scalar`, e.g. `squared_error` of a `jp.simulate` against observations.
    - `model`: any pytree (a `jp.System`, or a tuple `(system, particles)`).
    - `where`: picks the trained leaves, e.g. `lambda s: (s.forces[1].stiffness, s.forces[1].damping)`.
    - `optimizer`: any `optax.GradientTransformation`; default `optax.lbfgs()` (its line search
        gets the value function it needs).
    - `steps`: optimiser steps.
    - `positive`: train `log` of the leaves (stiffness, damping, masses are positive; steps are
        relative to their size). Default `True`.
    - `progress`: print the loss every `steps // 10` steps.
    """
    optimizer = optax.lbfgs() if optimizer is None else optimizer
    params, static = eqx.partition(model, trainable(model, where))
    to_model = (lambda th: eqx.combine(jtu.tree_map(jnp.exp, th), static)) if positive else (lambda th: eqx.combine(th, static))
    theta = jtu.tree_map(jnp.log, params) if positive else params
    objective = lambda th: loss_fn(to_model(th))
    value_and_grad = optax.value_and_grad_from_state(objective)

    @jax.jit
    def step(th, state):
        value, grad = value_and_grad(th, state=state)
        updates, state = optimizer.update(grad, state, th, value=value, grad=grad, value_fn=objective)
        return optax.apply_updates(th, updates), state, value

    state = optimizer.init(theta)
    losses, history = [], []
    for i in range(steps):
        history.append(eqx.partition(to_model(theta), trainable(model, where))[0])
        theta, state, value = step(theta, state)
        losses.append(value)
        if progress and (i % max(1, steps // 10) == 0 or i == steps - 1):
            print(f"step {i:5d}  loss {float(value):.4e}")
    stacked = jtu.tree_map(lambda *a: jnp.stack(a), *history)
    return FitResult(model=to_model(theta), losses=jnp.stack(losses), history=stacked)
