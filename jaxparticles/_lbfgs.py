r"""L-BFGS whose compiled step evaluates the loss at one place.

The directions are optax's (`optax.scale_by_lbfgs`: Nocedal, *Updating quasi-Newton matrices
with limited storage*, Math. Comp. 35, 1980; Liu & Nocedal, Math. Prog. 45, 1989). The step
length is found by a strong Wolfe line search (Nocedal & Wright, *Numerical Optimization*, 2nd
ed., 2006, Algorithms 3.5 and 3.6): a trial step $a$ along the direction $d$ is accepted when

$$f(\theta + a d) \le f(\theta) + c_1 a\, \nabla f(\theta)\cdot d, \qquad
|\nabla f(\theta + a d)\cdot d| \le c_2\, |\nabla f(\theta)\cdot d|,$$

starting from $a = 1$ and doubling it until an interval holding such a step is bracketed, then
shrinking the interval by safeguarded cubic interpolation (bisection where the cubic's minimiser
falls outside the middle 80 % of the interval or a bound is outside the loss's domain).

Why not `optax.lbfgs`: its zoom line search evaluates the loss and its gradient in both branches
of a conditional (bracketing and zooming), and `optax.value_and_grad_from_state` in a third (the
first step, before any value is stored). XLA compiles every call site, so a fit's step program
with it holds three copies of the loss's gradient, which for a loss through `jp.simulate` is a
whole simulation and its reverse pass. Here every evaluation, the first step's evaluation at the
start included, is one iteration of one `while_loop` whose body calls the loss once; deciding
the next trial is scalar arithmetic.
"""

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import optax
from jax.flatten_util import ravel_pytree

_START, _BRACKET, _ZOOM, _DONE = 0, 1, 2, 3


class LBFGSState(NamedTuple):
    """[`jaxparticles.LBFGS`][]'s state: the direction's memory (`optax.ScaleByLBFGSState`), the
    loss `value` and its gradient `grad` at the current iterate (`inf` and zeros before the
    first step), and `num_linesearch_steps`, the evaluations the last step took. The memory and
    `grad` hold the parameters raveled into one vector (`jax.flatten_util.ravel_pytree`)."""

    memory: optax.ScaleByLBFGSState
    value: jax.Array
    grad: jax.Array
    num_linesearch_steps: jax.Array


class _Point(NamedTuple):
    a: jax.Array  # step length along the direction
    f: jax.Array  # loss there
    s: jax.Array  # slope: gradient · direction


class _Search(NamedTuple):
    count: jax.Array  # evaluations so far
    phase: jax.Array
    a: jax.Array  # the next trial step length
    direction: jax.Array
    memory: optax.ScaleByLBFGSState
    start: _Point  # a = 0
    lo: _Point  # the best trial meeting the decrease condition (the accepted one when done)
    lo_grad: jax.Array
    hi: _Point  # the interval's other end, once bracketed


class LBFGS(eqx.Module):
    r"""L-BFGS with a strong Wolfe line search, the default optimiser of [`jaxparticles.fit`][].

    **Arguments:**

    - `memory_size`: curvature pairs kept (default 10).
    - `max_linesearch_steps`: loss evaluations a step may take (default 20); a step that
        finds no point meeting both conditions in them moves to its best point with sufficient
        decrease, or stays where it is if it found none.
    - `slope_rtol`: $c_1$, the sufficient-decrease constant (default 1e-4).
    - `curv_rtol`: $c_2$, the curvature constant (default 0.9, as for quasi-Newton methods).
    - `approx_rtol`: $\epsilon$ of the approximate decrease condition (default 1e-6): near a
        minimum, where the loss changes by less than its rounding, a trial whose loss is within
        $\epsilon |f(\theta)|$ of the start's passes for sufficient decrease, and the search
        follows the slope (Hager & Zhang, *A new conjugate gradient method with guaranteed
        descent and an efficient line search*, SIAM J. Optim. 16, 2005, eqs. 23 and 26–27).
        `0` for the exact condition only.

    `0 < slope_rtol < curv_rtol < 1`. The directions and their memory are optax's
    `scale_by_lbfgs` (the first is the gradient scaled to length at most 1); a direction that
    is not a descent direction (a curvature pair of negative curvature) is replaced by the
    negative gradient.
    """

    memory_size: int = eqx.field(static=True, default=10)
    max_linesearch_steps: int = eqx.field(static=True, default=20)
    slope_rtol: float = eqx.field(static=True, default=1e-4)
    curv_rtol: float = eqx.field(static=True, default=0.9)
    approx_rtol: float = eqx.field(static=True, default=1e-6)

    def __check_init__(self):
        for name in ("memory_size", "max_linesearch_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LBFGS: {name} must be a positive integer, got {value!r}")
        if not (isinstance(self.approx_rtol, (int, float)) and 0 <= self.approx_rtol < 1):
            raise ValueError(f"LBFGS: approx_rtol must be a number in [0, 1), got {self.approx_rtol!r}")
        if not (0 < self.slope_rtol < self.curv_rtol < 1):
            raise ValueError(f"LBFGS: need 0 < slope_rtol < curv_rtol < 1, got slope_rtol={self.slope_rtol!r}, "
                             f"curv_rtol={self.curv_rtol!r}")

    def init(self, params) -> LBFGSState:
        flat = ravel_pytree(params)[0]
        return LBFGSState(optax.scale_by_lbfgs(self.memory_size).init(flat), jnp.asarray(jnp.inf, flat.dtype),
                          jnp.zeros_like(flat), jnp.zeros((), jnp.int32))

    def step(self, value_and_grad: Callable, params, state: LBFGSState):
        """One step from `params`: `(params, state, loss at params, evaluations)`.

        `value_and_grad(params) -> (loss, grad)` is called at one place, in the line search's
        loop: an infinite loss (a point outside the domain) shortens the step. Before the first
        step (`state.value` infinite) the loop's first evaluation is at `params` itself. The
        search works on the parameters raveled into one vector (one array operation for all
        of them, not one per leaf).
        """
        params, unravel = ravel_pytree(params)
        dtype = state.value.dtype

        def evaluate(x):
            f, grad = value_and_grad(unravel(x))
            return jnp.asarray(f, dtype), ravel_pytree(grad)[0].astype(params.dtype)

        memory_update = optax.scale_by_lbfgs(self.memory_size).update
        c1, c2 = jnp.asarray(self.slope_rtol, dtype), jnp.asarray(self.curv_rtol, dtype)
        approx = jnp.asarray(self.approx_rtol, dtype)
        zero = jnp.zeros((), dtype)

        def direction(grad):
            """The L-BFGS direction from `grad` at `params`, its memory, and the slope along it."""
            d, memory = memory_update(grad, state.memory, params)
            slope = -_dot(grad, d, dtype)
            descent = slope < 0
            return jnp.where(descent, -d, -grad), memory, jnp.where(descent, slope, -_dot(grad, grad, dtype))

        def begin(f, grad, count):
            """The search from `params`, whose loss `f` and gradient `grad` are known."""
            d, memory, s = direction(grad)
            start = _Point(zero, f, s)
            # A stationary start (no descent along any direction) or one outside the domain
            # takes no step.
            settled = ~jnp.isfinite(f) | (s >= 0)
            return _Search(count, _phase(jnp.where(settled, _DONE, _BRACKET)), jnp.ones((), dtype), d, memory, start,
                           start, grad, start)

        def trial(search: _Search, f, grad, count):
            """The search after evaluating `f` and `grad` at step length `search.a`."""
            s = _dot(grad, search.direction, dtype)
            point = _Point(search.a, f, s)
            start, lo = search.start, search.lo
            # Sufficient decrease, or Hager & Zhang's approximate form of it near a minimum, where
            # the loss's changes fall below its rounding: a value within `approx_rtol` of the
            # start's (the curvature condition then bounds the slope). False for a NaN or inf loss.
            near = f <= start.f + approx * jnp.abs(start.f)
            sufficient = (f <= start.f + c1 * point.a * start.s) | near
            # A better point than `lo`: lower, or as low within rounding and still descending.
            decreases = sufficient & ((f < lo.f) | near & (s < 0))
            flat = jnp.abs(s) <= -c2 * start.s
            bracketing = search.phase == _BRACKET
            done = sufficient & flat
            # Bracketing: an increase, or a rising slope, brackets a step meeting both conditions.
            # Zooming: an increase replaces `hi`; a decrease replaces `lo` (and `hi` by the old
            # `lo` where the slope points back across the interval).
            swap = decreases & ~done & (bracketing & (s >= 0) | ~bracketing & (s * (search.hi.a - lo.a) >= 0))
            new_lo = _choose(decreases | done, point, lo)
            new_lo_grad = _choose(decreases | done, grad, search.lo_grad)
            new_hi = _choose(~decreases, point, _choose(swap, lo, search.hi))
            zooming = ~bracketing | ~decreases | swap
            a_next = jnp.where(zooming, _interpolate(new_lo, new_hi), 2 * point.a)
            width = jnp.abs(new_hi.a - new_lo.a)
            narrow = zooming & (width <= 16 * jnp.finfo(dtype).eps * jnp.maximum(new_lo.a, new_hi.a))
            phase = _phase(jnp.where(done | narrow, _DONE, jnp.where(zooming, _ZOOM, _BRACKET)))
            return search._replace(count=count, phase=phase, a=a_next, lo=new_lo, lo_grad=new_lo_grad,
                                   hi=new_hi)

        # The loop's first iteration finds the direction, from the stored value and gradient, or
        # (before the first step, none stored) from an evaluation at `params` itself.
        known = jnp.isfinite(state.value)
        blank = _Point(zero, state.value, zero)
        before = _Search(jnp.zeros((), jnp.int32), _phase(_START), zero, jnp.zeros_like(params), state.memory, blank,
                         blank, state.grad, blank)
        budget = self.max_linesearch_steps + (~known).astype(jnp.int32)

        def body(search: _Search):
            starting = search.phase == _START
            stored = starting & known
            x = params + search.a.astype(params.dtype) * search.direction
            f, grad = jax.lax.cond(stored, lambda: (state.value, state.grad),
                                   lambda: evaluate(x))  # the one evaluation of the step program
            count = search.count + (~stored).astype(jnp.int32)
            return jax.lax.cond(starting, lambda: begin(f, grad, count), lambda: trial(search, f, grad, count))

        search = jax.lax.while_loop(lambda s: (s.phase != _DONE) & (s.count < budget), body, before)
        lo = search.lo
        new_params = unravel(params + lo.a.astype(params.dtype) * search.direction)
        new_state = LBFGSState(search.memory, lo.f, search.lo_grad, jnp.maximum(search.count, 1))
        return new_params, new_state, search.start.f, jnp.maximum(search.count, 1)


def _dot(a, b, dtype):
    return jnp.vdot(a, b).real.astype(dtype)


def _phase(phase):
    return jnp.asarray(phase, jnp.int32)


def _choose(pred, a, b):
    return jtu.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _interpolate(lo: _Point, hi: _Point):
    """The minimiser of the cubic through both ends' values and slopes (Nocedal & Wright eq.
    3.59), or the midpoint where it is not finite, falls outside the middle 80 % of the
    interval, or an end is outside the domain."""
    mid = 0.5 * (lo.a + hi.a)
    h = hi.a - lo.a
    safe_h = jnp.where(h == 0, 1.0, h)
    d1 = lo.s + hi.s - 3 * (lo.f - hi.f) / (-safe_h)
    disc = d1 * d1 - lo.s * hi.s
    d2 = jnp.sign(safe_h) * jnp.sqrt(jnp.maximum(disc, 0))
    denom = hi.s - lo.s + 2 * d2
    cubic = hi.a - h * (hi.s + d2 - d1) / jnp.where(denom == 0, 1.0, denom)
    low, high = jnp.minimum(lo.a, hi.a), jnp.maximum(lo.a, hi.a)
    inside = (cubic >= low + 0.1 * (high - low)) & (cubic <= high - 0.1 * (high - low))
    usable = jnp.isfinite(cubic) & inside & (disc >= 0) & (denom != 0) & jnp.isfinite(hi.f) & jnp.isfinite(lo.f)
    return jnp.where(usable, cubic, mid)
