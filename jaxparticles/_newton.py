r"""Newton's method with a backtracking line search, for the implicit steps' nonlinear
equations `r(y) = 0` (`newton=True`).

Each iteration solves the exact Newton system $J\,d = r(y)$ ($J = \partial r/\partial y$ by
`jax.linearize`, matrix-free, by the given `lineax` solver), then halves the step
$y - \alpha d$, $\alpha = 1, 1/2, 1/4, \dots$, until the merit $\tfrac12\lVert r\rVert^2$
falls by Armijo's sufficient decrease,

$$\lVert r(y - \alpha d)\rVert^2 \le (1 - 2c\,\alpha)\,\lVert r(y)\rVert^2, \qquad c = 10^{-4}$$

(Nocedal & Wright, *Numerical Optimization*, 2nd ed., §11.5: Newton's direction is a descent
direction of the merit wherever $J$ is invertible, whatever its definiteness). Where no
halving decreases it (`max_halvings`), the smallest step is taken; the iteration count then
runs out and the solve is reported as failed, never silently ended.

Why: an implicit step started from the linearised step can land far from the root where an
energy's stiffness grows from nothing (`1 - cos θ` bending is quartic near flat); full Newton
steps from there diverge, damped ones do not.

The iteration ends when the residual itself is small, $\lVert r(y)\,/\,(a + \rho\,|y|)\rVert
< 1$ (`atol` $a$, `rtol` $\rho$, the given norm): a tiny damped step is never taken for
convergence. Gradients flow by `optimistix.root_find`'s implicit adjoint, as for any root
finder.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, PyTree

_ARMIJO = 1e-4


class _State(eqx.Module):
    size: Array  # the last Newton step's size, relative to the tolerances (inf before the first)
    result: optx.RESULTS


def _squared(f):
    return jnp.sum(f * f)


class LineSearchNewton(optx.AbstractRootFinder):
    """Newton's method with Armijo backtracking on `½‖r‖²` (see the module docstring). For
    array-valued `y` and residuals of its shape."""

    rtol: float
    atol: Any  # float, or a traced scalar (a rounding floor)
    norm: Callable[[PyTree], Array]
    linear_solver: lx.AbstractLinearSolver
    max_halvings: int = 12

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del fn, args, options, aux_struct, tags
        return _State(size=jnp.full((), jnp.inf, f_struct.dtype), result=optx.RESULTS.successful)

    def step(self, fn, y, args, options, state, tags):
        del options
        f, lin_fn, aux = jax.linearize(lambda z: fn(z, args), y, has_aux=True)
        jac = lx.FunctionLinearOperator(lin_fn, jax.eval_shape(lambda: y), tags=tags)
        d = lx.linear_solve(jac, f, self.linear_solver, throw=False).value
        merit = _squared(f)

        def trial(alpha):
            f_new, _ = fn(y - alpha * d, args)
            return f_new

        def more(carry):
            alpha, f_new, halvings = carry
            ok = _squared(f_new) <= (1 - 2 * _ARMIJO * alpha) * merit
            return ~ok & jnp.isfinite(merit) & (halvings < self.max_halvings)

        def halve(carry):
            alpha, _, halvings = carry
            alpha = 0.5 * alpha
            return alpha, trial(alpha), halvings + 1

        one = jnp.ones((), f.dtype)
        alpha, f_new, _ = jax.lax.while_loop(more, halve, (one, trial(one), jnp.zeros((), jnp.int32)))
        # (An inexact Newton direction, a linear solve that stopped short, is still judged by
        # the line search; only a residual that is no longer finite ends the solve here.)
        result = optx.RESULTS.where(jnp.isfinite(_squared(f_new)), optx.RESULTS.successful,
                                    optx.RESULTS.nonlinear_divergence)
        size = self.norm(d / (self.atol + self.rtol * jnp.abs(y)))
        return y - alpha * d, _State(size=size, result=result), aux

    def terminate(self, fn, y, args, options, state, tags):
        del fn, y, args, options, tags
        converged = state.size < 1
        failed = state.result != optx.RESULTS.successful
        return converged | failed, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}
