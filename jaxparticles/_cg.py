r"""Preconditioned conjugate gradients for the implicit steps, as a lineax solver.

The method is Hestenes & Stiefel's (*Methods of conjugate gradients for solving linear
systems*, J. Res. NBS 49, 1952) with a symmetric positive definite preconditioner $P$:

$$\alpha_k = \frac{r_k \cdot z_k}{p_k \cdot A p_k},\quad y_{k+1} = y_k + \alpha_k p_k,\quad
r_{k+1} = r_k - \alpha_k A p_k,\quad z_{k+1} = P r_{k+1},\quad
p_{k+1} = z_{k+1} + \frac{r_{k+1} \cdot z_{k+1}}{r_k \cdot z_k}\, p_k.$$

The recurrence for $r$ drifts from the true residual $b - A y$ in rounding, so every
`stabilise_every` steps the residual is recomputed from $y$ (one more product with $A$).
`lineax.CG` does the same with a `lax.cond` in every iteration of its loop, and on XLA:CPU a
conditional in a loop's body costs about as much as the vector work of the iteration around
it. Here the iterations between two recomputations run in an inner loop of their own, and only
the recomputation is conditional (once per `stabilise_every` steps).

The iterations start from zero, or from the `y0` option (a guess of the solution, as lineax's
`CG` takes it) where its residual is smaller than zero's: a guess near the solution starts with
a small residual, and needs fewer iterations to the same tolerances.

The stopping test is lineax's, on the system scaled to a right-hand side whose largest entry
is 1 ($A y = b / \max|b|$, the solution scaled back): the residual within `atol + rtol |b|`
and the last update within `atol + rtol |y|`, both in `norm`, elementwise. So `atol` is
relative too, and a solve stops at the same accuracy whatever the scale of its right-hand
side. That matters for the solves of lineax's derivative rules: a transposed or tangent solve's
right-hand side is a cotangent or tangent, of any magnitude, and against an absolute `atol` one
far below it would stop at once with the answer 0.

With the `operator_norm` option (an estimate of $\|A\|_2$, a scalar), a solve also stops, and
succeeds, once its residual is within the rounding of its own arithmetic:

$$\|r\| \le c\,\varepsilon\,\big(\|b\| + \|A\|\,\|y\|\big)$$

in `norm`, with $c$ = `rounding` (default 10). Then $y$ solves exactly a system within a
relative $c\,\varepsilon$ of $A$ and $b$ (its normwise backward error; Rigal & Gaches, *On the
compatibility of a given solution with the data of a linear system*, J. ACM 14, 1967; Arioli,
Duff & Ruiz, *Stopping criteria for iterative solvers*, SIAM J. Matrix Anal. Appl. 13, 1992),
which is as much as the precision can give: a residual computed in it carries errors of about
$\varepsilon\,|A|\,|y|$ itself. Where $\kappa(A)\,\varepsilon$ exceeds `rtol`, as for stiff
float32 cloth whose solution is large on soft modes, the relative test above cannot be met at
all and the iterations would stagnate at that floor until `max_steps`. An underestimate of
$\|A\|$ (the largest diagonal entry) only lowers the floor. A breakdown ($p \cdot A p \le
100\,\varepsilon\,|p|\,|A p|$, not positive beyond rounding, so $A$ or $P$ is not positive
definite: a test independent of the preconditioner's scale, or $r \cdot P r = 0$ at a
residual that is not small) stops the iterations and is reported (`lineax.RESULTS.breakdown`),
as is running out of steps
(`lineax.RESULTS.max_steps_reached`).

As a `lineax.AbstractLinearSolver` it is used through `lineax.linear_solve`, whose implicit
rules differentiate the solution $A^{-1} b$ (the iterations are never differentiated).
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import PyTree

from ._relative import largest_entry


def _dot(a, b):
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _axpy(alpha, x, y):
    """`alpha x + y` on pytrees."""
    return jax.tree.map(lambda x, y: alpha * x + y, x, y)


def _scale(atol, rtol, ref):
    """`atol + rtol |ref|`, elementwise: the stopping test's unit."""
    return jax.tree.map(lambda r: atol + rtol * jnp.abs(r), ref)


def _scaled_norm(norm, a, scale):
    return norm(jax.tree.map(lambda a, s: a / s, a, scale))


def _norm_option(options):
    """The `operator_norm` option, if given: the transposed and conjugate operators have the
    same norm."""
    return {"operator_norm": options["operator_norm"]} if "operator_norm" in options else {}


class ConjugateGradient(lx.AbstractLinearSolver):
    """Preconditioned conjugate gradients for symmetric positive (semi-)definite operators,
    with the `preconditioner` option (a positive semi-definite `lineax.AbstractLinearOperator`;
    default the identity) and the `operator_norm` option (an estimate of the operator's norm,
    for the rounding-floor test; default none). See `jaxparticles._cg`.

    - `rtol`, `atol`: the stopping tolerances (see the module).
    - `norm`: the norm of the stopping test, e.g. `optimistix.rms_norm`.
    - `max_steps`: iterations before the solve fails.
    - `stabilise_every`: steps between recomputations of the true residual, or `None`.
    - `rounding`: the factor $c$ of the rounding floor (with the `operator_norm` option).
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Any]
    max_steps: int
    stabilise_every: int | None = 10
    rounding: float = 10.0

    def __check_init__(self):
        if self.stabilise_every is not None and self.stabilise_every < 1:
            raise ValueError(f"ConjugateGradient.stabilise_every: expected >= 1 or None, got {self.stabilise_every!r}")

    def init(self, operator, options):
        del options
        if not eqx.tree_equal(operator.in_structure(), operator.out_structure()):
            raise ValueError("ConjugateGradient: the operator must be square")
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("ConjugateGradient: the operator must be tagged positive semi-definite")
        return lx.linearise(operator)

    # A compiled-program boundary: lineax traces a solver's `compute` at every bind of its solve
    # (for its abstract evaluation too, under each transformation of it); jitted, one trace
    # serves every bind with the same operator and shapes. XLA inlines it, so the program is the
    # same.
    @eqx.filter_jit
    def compute(self, state, vector, options):
        operator = state
        preconditioner = options.get("preconditioner", lx.IdentityLinearOperator(operator.in_structure()))
        if not lx.is_positive_semidefinite(preconditioner):
            raise ValueError("ConjugateGradient: the preconditioner must be tagged positive semi-definite")
        leaves = jax.tree.leaves(vector)
        dtype = jnp.result_type(*leaves)
        # A breakdown is p·Ap not positive beyond its own rounding, |p||Ap| times a multiple of
        # eps: a test on p and Ap alone, which a scaling of the preconditioner (p and Ap both
        # scale with it) leaves unchanged. (lineax compares p·Ap with r·Pr, which scales with
        # the preconditioner once less: a preconditioner scaled down would break down falsely.)
        floor = 100 * float(np.finfo(dtype).eps)
        rtol, atol, norm = self.rtol, self.atol, self.norm
        # The system scaled to a largest right-hand side entry of 1 (see the module).
        scale = largest_entry(vector)
        vector = jax.tree.map(lambda b: b / scale, vector)

        b_scale = _scale(atol, rtol, vector)  # once, not in every iteration
        operator_norm = options.get("operator_norm")
        if operator_norm is not None:
            eps_scale = self.rounding * float(np.finfo(dtype).eps)
            b_floor, y_floor = eps_scale * norm(vector), eps_scale * jax.lax.stop_gradient(operator_norm)

        def at_floor(s):  # the residual within rounding of b - A y (see the module)
            if operator_norm is None:
                return jnp.asarray(False)
            return norm(s[2]) <= b_floor + y_floor * norm(s[1])

        def residual_large(s):
            return (_scaled_norm(norm, s[2], b_scale) > 1) & ~at_floor(s)

        def unconverged(s):
            diff, y = s[:2]
            return residual_large(s) | ((_scaled_norm(norm, diff, _scale(atol, rtol, y)) > 1) & ~at_floor(s))

        def running(s):
            gamma, steps, broke = s[4:]
            return (gamma > 0) & (steps < self.max_steps) & ~broke & unconverged(s)

        def iterate(s, exact: bool):
            _, y, r, p, gamma, steps, broke = s
            Ap = operator.mv(p)
            pAp = _dot(p, Ap)
            ok = pAp > floor * jnp.sqrt(_dot(p, p) * _dot(Ap, Ap))
            alpha = jnp.where(ok, gamma / jnp.where(ok, pAp, 1.0), 0.0)
            diff = jax.tree.map(lambda p: alpha * p, p)
            y = _axpy(1.0, diff, y)
            if exact:  # the true residual, against the recurrence's drift
                r = _axpy(-1.0, operator.mv(y), vector)
            else:
                r = _axpy(-alpha, Ap, r)
            z = preconditioner.mv(r)
            gamma_next = _dot(z, r)
            beta = gamma_next / jnp.where(gamma != 0, gamma, 1.0)
            return diff, y, r, _axpy(beta, p, z), gamma_next, steps + 1, broke | ~ok

        every = self.stabilise_every

        def cheap_steps(s):  # up to the next step that recomputes the residual
            if every is None:
                return jax.lax.while_loop(running, lambda s: iterate(s, False), s)
            return jax.lax.while_loop(lambda s: running(s) & ((s[5] + 1) % every != 0), lambda s: iterate(s, False), s)

        def segment(s):
            s = cheap_steps(s)
            return jax.lax.cond(running(s), lambda s: iterate(s, True), lambda s: s, s)

        # The iterations start from the `y0` option (a guess, scaled like the system) where its
        # residual is smaller than zero's (the right-hand side), else from zero.
        zeros = jax.tree.map(jnp.zeros_like, vector)
        guess = options.get("y0")
        if guess is None:
            y0, r0 = zeros, vector
        else:
            y_guess = jax.tree.map(lambda g: g / scale, guess)
            r_guess = _axpy(-1.0, operator.mv(y_guess), vector)
            better = norm(r_guess) < norm(vector)
            pick = lambda a, b: jax.tree.map(lambda a, b: jnp.where(better, a, b), a, b)
            y0, r0 = pick(y_guess, zeros), pick(r_guess, vector)
        z0 = preconditioner.mv(r0)
        inf = jax.tree.map(lambda a: jnp.full_like(a, jnp.inf), vector)
        s = (inf, y0, r0, z0, _dot(z0, r0), jnp.asarray(0), jnp.asarray(False))
        s = jax.lax.while_loop(running, segment, s)
        y, steps, broke = s[1], s[5], s[6]
        # The loop stops converged, out of steps, broken down, or with r·Pr = 0: at a zero
        # residual (a zero right-hand side) that is convergence; elsewhere the preconditioner
        # is singular on the residual, a breakdown too.
        out_of_steps = (steps >= self.max_steps) & unconverged(s)
        broke = broke | (~out_of_steps & residual_large(s))
        # A NaN or inf in the right-hand side, the operator's products or the preconditioner's
        # stops the loop at once (no comparison with a NaN holds), `y` at its start: it leaves
        # the residual or r·Pr non-finite, and is reported, never returned as a converged zero.
        nonfinite = ~(jnp.isfinite(_dot(s[2], s[2])) & jnp.isfinite(s[4]))
        result = lx.RESULTS.where(broke, lx.RESULTS.breakdown,
                                  lx.RESULTS.where(out_of_steps, lx.RESULTS.max_steps_reached, lx.RESULTS.successful))
        result = lx.RESULTS.where(nonfinite, lx.RESULTS.nonfinite_input, result)
        return jax.tree.map(lambda y: y * scale, y), result, {"num_steps": steps, "max_steps": self.max_steps}

    def transpose(self, state, options):
        transposed = _norm_option(options)
        if "preconditioner" in options:
            transposed["preconditioner"] = options["preconditioner"].transpose()
        return state.transpose(), transposed

    def conj(self, state, options):
        conjugated = _norm_option(options)
        if "preconditioner" in options:
            conjugated["preconditioner"] = lx.conj(options["preconditioner"])
        return lx.conj(state), conjugated

    def assume_full_rank(self):
        return True
