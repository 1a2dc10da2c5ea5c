r"""Implicit steps for stiff particle systems: backward Euler and the implicit midpoint rule,
matrix-free, with exact gradients.

Both are the θ-method on $y = (x, v)$: with $\Delta v = v_{n+1} - v_n$,
$v_\theta = v_n + \theta\,\Delta v$ and $x_\theta = x_n + \theta h\, v_\theta$,

$$M\,\Delta v = h\, f(x_\theta, v_\theta, t_n + \theta h), \qquad x_{n+1} = x_n + h\, v_\theta,$$

$\theta = 1$ backward Euler, $\theta = 1/2$ the implicit midpoint rule. Linearising $f$ at
$(x_n, v_n)$ gives one linear solve (Baraff & Witkin, *Large Steps in Cloth Simulation*, 1998,
eq. 16 for $\theta = 1$):

$$\big(M + \theta h\, \tilde D + \theta^2 h^2\, \tilde K\big)\,\Delta v
    = h\, f_n - \theta h^2\, \tilde K\, v_n,$$

with $\tilde K \approx \partial^2 U/\partial x^2$ and $\tilde D \approx \partial^2 D/\partial v^2$
the system's linearisation (`System.prepare(...).linearise`: Hessian-vector products of the
declared energies, each pair's block projected to positive semi-definite). The matrix is then
symmetric positive definite and is solved by conjugate gradients (`jaxparticles._cg.ConjugateGradient`) with a Jacobi
preconditioner, never formed; where a grid interaction lays out every particle (by default
from `MIN_TWO_LEVEL` particles), the preconditioner is two-level, with a coarse correction on
blocks of the grid (`jaxparticles._preconditioner`). Pinned particles get $\Delta v = 0$
exactly: the system is solved on the free particles only (the identity on the pinned ones —
Baraff–Witkin's filter).

With `newton=True` the nonlinear equations are solved instead, by Newton's method with a
backtracking line search on the residual's norm (`jaxparticles._newton.LineSearchNewton`, exact
Jacobian by `jax.linearize`, `lineax.GMRES`), started from the linearised step: the exact
θ-method. The line search matters where the linearised step lands far from the root (an
energy whose stiffness grows from nothing within the step, such as `1 - cos θ` bending).

Gradients flow through both solves by implicit differentiation (lineax's and optimistix's
rules; for the linearised steps with reverse-only forces, `_one_step`'s rule, the same
implicit function theorem with one pullback a solve, which takes each step's iterates from the
forward pass instead of solving for them again), never through the iterations. The conjugate
gradients' tolerances are relative to each right-hand side, so the derivative rules' solves,
whose right-hand sides are cotangents or tangents of any size, are as accurate as the step's.
A step that fails is reported, raised or returned by `simulate` like every failure, never
silently taken: a conjugate-gradient solve that breaks down or does not converge is
`diffrax.RESULTS.breakdown`; a step of the midpoint rule after which the energy exceeds what the
solve started with plus what its forces can supply (`energy_rtol`, both methods), or a backward-Euler step
whose corrections (`iterations > 1`) left a larger residual than its linearised step, is
`diffrax.RESULTS.nonlinear_divergence` (corrections diverge where stiff contact starts within a
step); Newton's method that does not converge (`newton=True`) is
`diffrax.RESULTS.nonlinear_max_steps_reached`.
"""

import functools
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .._cg import ConjugateGradient
from .._newton import LineSearchNewton
from .._preconditioner import Aggregation, CoarseCorrection, coarse_correction, grid_layout
from .._relative import Relative
from .._vector_field import field_of
from .base import AbstractPartitionedSolver

# Particles from which a grid cloth's steps use the two-level preconditioner by default (about
# 32 particles an aggregate). Below, Jacobi needs few iterations and the coarse matrix's
# assembly and factorisation each step cost more than they save; about a 32 x 32 cloth the
# two balance (see the solvers guide).
MIN_TWO_LEVEL = 2048
# Particles from which the transposed solves of a reverse pass (`_one_step`'s rule) use it by
# default. Their right-hand sides are cotangents of losses, smooth across the cloth, which is
# what Jacobi alone is slowest on; the coarse correction pays for itself there from smaller
# grids than in the forward solves (see the solvers guide).
MIN_TWO_LEVEL_REVERSE = 1024
# Steps of a reverse pass that share one factorisation of the coarse matrix on linear modes
# (`_reverse_coarse`): it is built at the latest of them and reused at the earlier ones, whose
# step matrices differ little from it.
REVERSE_COARSE_STEPS = 10
# Newton iterations a step before it fails (`newton=True`), the default of `max_newton_steps`.
_MAX_NEWTON_STEPS = 16


class AbstractImplicitSolver(AbstractPartitionedSolver):
    r"""The θ-method for particle systems: one linearised solve a step (default), or Newton's
    method to a tolerance (`newton=True`). See `jaxparticles._solver.implicit`.

    Needs a jaxparticles vector field: use it through [`jaxparticles.simulate`][], or in
    `diffrax.diffeqsolve` with `diffrax.ODETerm(system.prepare(solver))` and
    `args=(p.m, p.free)`.
    """

    theta: ClassVar[float]
    default_iterations: ClassVar[int]
    implicit: ClassVar[bool] = True
    # Whether simplified-Newton corrections (iterations > 1) must reduce the step's residual
    # (backward Euler; the midpoint rule is checked against the energy instead).
    checks_corrections: ClassVar[bool] = False

    rtol: float | None = None
    atol: float | None = None
    max_cg_steps: int = 1000
    two_level: bool | None = None  # None: from MIN_TWO_LEVEL (reverse solves: MIN_TWO_LEVEL_REVERSE)
    iterations: int | None = None  # None: the method's own default (`default_iterations`)
    newton: bool = False
    newton_rtol: float | None = None
    newton_atol: float | None = None
    max_newton_steps: int = _MAX_NEWTON_STEPS
    energy_rtol: float = 0.5

    def __check_init__(self):
        for name in ("rtol", "atol", "newton_rtol", "newton_atol", "energy_rtol"):
            value = getattr(self, name)
            if value is not None and isinstance(value, (int, float)) and not value > 0:
                raise ValueError(f"{type(self).__name__}.{name}: expected a tolerance > 0, got {value!r}")
        if self.two_level is not None and not isinstance(self.two_level, bool):
            raise ValueError(f"{type(self).__name__}.two_level: expected True, False or None, got {self.two_level!r}")
        for name in ("max_cg_steps", "max_newton_steps", "iterations"):
            value = getattr(self, name)
            if name == "iterations" and value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{type(self).__name__}.{name}: expected a positive integer, got {value!r}")
        if not self.newton:
            # Newton's settings act in Newton's method alone: given without it, they would
            # change nothing (the steps are the linearised ones).
            given = [name for name in ("newton_rtol", "newton_atol") if getattr(self, name) is not None]
            given += ["max_newton_steps"] if self.max_newton_steps != _MAX_NEWTON_STEPS else []
            if given:
                raise ValueError(f"{type(self).__name__}.{given[0]}: Newton's settings apply with newton=True only "
                                 f"(without it each step is the linearised solve); set newton=True or leave "
                                 f"{', '.join(given)} out")

    @property
    def differentiates_field(self) -> bool:
        # Newton's method differentiates the forces (`jax.linearize` of its residual); the
        # linearised step only evaluates them and their linearisation (whose blocks come from
        # the energies, not from the forces) and solves with it.
        return self.newton

    def _iterations(self) -> int:
        """Linear solves a step: the linearised step and its corrections."""
        return self.default_iterations if self.iterations is None else self.iterations

    def _own_rule_applies(self, field) -> bool:
        """Whether each step is `_one_step`'s: the linearised solves (no Newton), with
        reverse-only forces."""
        return field.reverse_mode and not self.newton

    def init(self, terms, t0, t1, y0, args):
        # The energy budget (both methods; see their docstrings): the initial energy (J) and its
        # size, the energy supplied so far, and the lowest potential energy so far. Then, for
        # `_one_step`'s steps, its channel (Δvs, λs, flags, coarse), all zeros here (see there).
        field = field_of(terms, self)
        x0, v0 = y0
        m, free = args
        own_rule = self._own_rule_applies(field)
        layout = None  # the grid laying out every particle, where the set-up needs it
        if self.two_level is True or (own_rule and self._uses_two_level(m.shape[0], reverse=True)):
            layout = grid_layout(jax.eval_shape(lambda: field.linearise(x0, v0, m, t0)), m.shape[0])
        if self.two_level is True and layout is None:
            # (The solves would take Jacobi's preconditioner alone.)
            raise ValueError(
                f"{type(self).__name__}.two_level=True: the two-level preconditioner coarsens the blocks of a grid "
                f"interaction that lays out every particle (jaxparticles.GridSprings, e.g. layout='grid'), and "
                f"this system of {m.shape[0]} particles has none; use two_level=None or False (Jacobi's alone)")
        u0 = field.potential_energy(x0, m, t0)
        k0 = _kinetic(v0, m, free)
        zero = jnp.zeros((), x0.dtype)
        channel = None
        if own_rule:
            n = self._reverse_coarse_size(layout, m, x0.shape[1])
            coarse = None if n is None else (jnp.zeros((n, n), v0.dtype), jnp.zeros(2, v0.dtype))
            solves = jnp.zeros((self._iterations(),) + v0.shape, v0.dtype)
            channel = (solves, solves, jnp.zeros(2, v0.dtype), coarse)
        return jax.lax.stop_gradient(((k0 + u0, k0 + jnp.abs(u0)), zero, u0, channel))

    def _gained(self, e_start, size_start, supplied, u_low, k1, u1):
        """Whether the state after a step `(k1, u1)` (kinetic, potential energy, J) holds more
        energy than the budget allows: here the total energy (the midpoint rule's check)."""
        size = size_start + k1 + jnp.abs(u1)
        floor = 1e3 * jnp.finfo(k1.dtype).eps * size
        return (k1 + u1) - e_start - supplied > self.energy_rtol * size + floor

    def _budget(self, field, t0, t1, y0, y1, args, budget, ok):
        """`(gained, budget)`: whether the step from `y0` to `y1` (taken where `ok`) gained more
        energy than the budget `((e_start, size_start), supplied, u_low)` allows, and the budget
        after it. No derivative flows through either."""
        (e_start, size_start), supplied, u_low = budget
        (x0, v0), (x1, v1) = jax.lax.stop_gradient((y0, y1))
        m, free = args
        h = t1 - t0
        xm, vm = 0.5 * (x0 + x1), 0.5 * (v0 + v1)
        u_then, u1 = field.potential_energy(x1, m, t0), field.potential_energy(x1, m, t1)
        supplied = supplied + h * jnp.abs(field.direct_power(xm, vm, m, t0 + 0.5 * h)) + jnp.abs(u1 - u_then)
        k1 = _kinetic(v1, m, free)
        gained = self._gained(e_start, size_start, supplied, u_low, k1, u1)
        u_low = jnp.where(ok & ~gained, jnp.minimum(u_low, u1), u_low)
        return gained, ((e_start, size_start), jax.lax.stop_gradient(supplied), jax.lax.stop_gradient(u_low))

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del made_jump
        field = field_of(terms, self)
        if self._own_rule_applies(field):
            y1, result, solver_state = _one_step_jit(self, field, t0, t1, y0, args, solver_state)
            return y1, None, dict(y0=y0, y1=y1), solver_state, result
        y1, result = _step(self, field, t0, t1, y0, args)
        ok = result == diffrax.RESULTS.successful
        gained, budget = self._budget(field, t0, t1, y0, y1, args, solver_state[:3], ok)
        result = diffrax.RESULTS.where(ok & gained, diffrax.RESULTS.nonlinear_divergence, result)
        solver_state = (*budget, solver_state[3])
        # A failed step is not taken: the solve stops at the last good state, reported.
        ok = result == diffrax.RESULTS.successful
        y1 = jax.tree.map(lambda new, old: jnp.where(ok, new, old), y1, y0)
        return y1, None, dict(y0=y0, y1=y1), solver_state, result

    def _tolerances(self, dtype):
        """`(rtol, atol, newton_rtol, newton_atol)`, defaults from the precision: sqrt(eps)
        (3.5e-4 in float32, 1.5e-8 in float64), Newton's `atol` 1e-3 of that (m/s)."""
        tol = float(np.sqrt(np.finfo(dtype).eps))
        pick = lambda value, default: default if value is None else value
        return (pick(self.rtol, tol), pick(self.atol, pick(self.rtol, tol)), pick(self.newton_rtol, tol),
                pick(self.newton_atol, 1e-3 * tol))

    def _uses_two_level(self, n_particles, reverse=False):
        least = MIN_TWO_LEVEL_REVERSE if reverse else MIN_TWO_LEVEL
        return self.two_level if self.two_level is not None else n_particles >= least

    def _coarse(self, lin, m, mask, h, d):
        """The forward solves' coarse correction (constant modes per block), or `None`
        (Jacobi's alone)."""
        if not self._uses_two_level(m.shape[0]):
            return None
        return coarse_correction(lin, self.theta * h, (self.theta * h) ** 2, m, mask[:, 0], d)

    def _reverse_coarse_size(self, layout, m, d):
        """The size of the reverse pass's coarse matrix (`_reverse_coarse`) on the grid `layout`
        (`grid_layout`), or `None` where it has none."""
        if layout is None or not self._uses_two_level(m.shape[0], reverse=True):
            return None
        agg = Aggregation(layout, linear=True)
        return agg.n_groups * agg.n_modes * d

    def _reverse_coarse(self, lin, m, mask, h, d, given):
        r"""`(coarse, handed)`: the transposed solves' coarse correction and what to hand to the
        previous step's (`given` from the next step's: the factor and `(ok, age)`), or `(None,
        None)`.

        Its modes are linear per block: the right-hand sides are a loss's smooth cotangents,
        which constant modes leave to many iterations (see `jaxparticles._preconditioner`). Its
        larger coarse matrix costs several times the constant one's to assemble and factorise,
        so one factor serves `REVERSE_COARSE_STEPS` steps: where `given` is a factor
        `1 <= age < REVERSE_COARSE_STEPS` steps old it is used, else one is built here (age 1).
        A factor from a nearby step is still a symmetric positive definite preconditioner: it
        changes iterations, not solutions."""
        if given is None:
            return None, None
        factor, (ok, age) = given
        mask = mask[:, 0]
        reuse = (age >= 1) & (age < REVERSE_COARSE_STEPS)

        def built():
            coarse = coarse_correction(lin, self.theta * h, (self.theta * h) ** 2, m, mask, d, linear=True)
            return coarse.L, coarse.ok, jnp.ones_like(age)

        factor, ok, age = jax.lax.cond(reuse, lambda: (factor, ok > 0.5, age + 1), built)
        coarse = CoarseCorrection(lin.grid_shape(), True, True, factor, ok, mask)
        return coarse, (factor, jnp.stack([ok.astype(age.dtype), age]))

    def _solver_of(self, lin, diagonal, coarse, mask, mass, h):
        """`solve(rhs, throw=False) -> (Δ, failed)`: conjugate gradients with the step matrix
        $M + \theta h \tilde D + \theta^2 h^2 \tilde K$ of `lin` on the free particles (the
        identity on the pinned ones), preconditioned by `1/diagonal` and `coarse`."""
        theta = self.theta
        alpha, beta = theta * h, (theta * h) ** 2

        step_mv = lin.step_mv(alpha, beta)  # (blocks summed once, outside the iterations)

        def matrix(z):  # on the free particles; the identity on the pinned ones
            zf = z * mask
            az = mass * zf + step_mv(zf)
            return az * mask + z * (1 - mask)

        # The Jacobi preconditioner 1/diagonal, scaled by max(diagonal) / (a lower bound of the
        # matrix's eigenvalues: the smallest free mass, or 1 on pinned rows). Conjugate gradients
        # are invariant to a constant factor of the preconditioner; their breakdown test is
        # not (it compares p·Ap with r·Pr against 100 n eps, which a well-posed but stiff
        # system's smooth modes fall below).
        # On a grid cloth (by default from MIN_TWO_LEVEL particles) the coarse correction of the
        # two-level preconditioner is added (`jaxparticles._preconditioner`): it removes the
        # smooth modes that Jacobi leaves.
        largest = jnp.max(diagonal)  # (also a lower bound of the matrix's norm: see `options`)
        lower = jnp.min(jnp.where(mask > 0, mass, 1.0))
        boost = jax.lax.stop_gradient(largest / lower)
        tags = (lx.symmetric_tag, lx.positive_semidefinite_tag)
        struct = jax.ShapeDtypeStruct(diagonal.shape, diagonal.dtype)
        operator = lx.FunctionLinearOperator(matrix, struct, tags=tags)
        # (The reciprocal once a solve: in every iteration a product, which XLA fuses with the
        # vector work around it, where a quotient was a kernel of its own.)
        jacobi = boost / diagonal
        if coarse is None:
            preconditioner = lx.TaggedLinearOperator(lx.DiagonalLinearOperator(jacobi), tags)
        else:
            preconditioner = lx.FunctionLinearOperator(lambda r: jacobi * r + boost * coarse(r), struct, tags=tags)
        rtol, atol, _, _ = self._tolerances(diagonal.dtype)
        cg = ConjugateGradient(rtol=rtol, atol=atol, norm=optx.rms_norm, max_steps=self.max_cg_steps)

        # The largest diagonal entry, a lower bound of the matrix's norm, for conjugate gradients'
        # rounding floor: a solve whose residual is down to the rounding of its own products
        # succeeds, where float32's precision cannot reach `rtol` (stiff cloth's soft modes).
        options = {"preconditioner": preconditioner, "operator_norm": largest}

        def solve(rhs, throw=False, guess=None):
            # (`ConjugateGradient` scales each right-hand side to a largest entry of 1, so that
            # its tolerances are relative, in the derivative rules' solves too. `guess`: where
            # its iterations start, default zero.)
            given = options if guess is None else {**options, "y0": guess}
            sol = lx.linear_solve(operator, rhs, cg, options=given, throw=throw)
            return sol.value * mask, sol.result != lx.RESULTS.successful

        return solve

    def _step_rhs(self, f0, lin, v0, mask, h):
        """The linearised step's right-hand side $h f_n - \theta h^2 \tilde K v_n$ (N·s) on the
        free particles."""
        return (h * f0 - self.theta * h * h * lin.stiffness_mv(v0)) * mask

    def _residual(self, field, dv, x0, v0, m, mask, mass, h, t):
        """The θ-method's residual `M Δv - h f(x_θ, v_θ)` (N·s) `(N, d)` at `dv`."""
        vt = v0 + self.theta * dv
        return mass * dv - h * field.total_force(x0 + self.theta * h * vt, vt, m, mask[:, 0], t)

    def _rounding_floor(self, lin, f0, x0, v0, mask, diagonal, h):
        """The Δv error (m/s, an RMS) that rounding of the forces implies: they are evaluated at
        positions and velocities known to a relative eps, an error of about
        eps (|x| K_ii + |v| D_ii + |f_i|) per component (N), h/(M + θh D_ii + θ²h² K_ii) of it in
        Δv. No step is resolved below 10x that."""
        stiff, damp = lin.diagonal(0.0, 1.0, x0), lin.diagonal(1.0, 0.0, x0)
        eps = jnp.finfo(x0.dtype).eps
        force_error = eps * (jnp.max(jnp.abs(x0)) * stiff + jnp.max(jnp.abs(v0)) * damp + jnp.abs(f0))
        return jax.lax.stop_gradient(10 * optx.rms_norm(mask * h * force_error / diagonal))

    def _linearised(self, field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t, solve=None):
        """`(Δvs, cg_failed, diverged)`: Baraff–Witkin's linearised step, then simplified-Newton
        corrections with the same matrix, `Δvs` the list of `(N, d)` iterates (m/s, one a
        solve; the last is the step's); `diverged` where the class checks its corrections
        (`checks_corrections`) and the last left a larger residual than the linearised step's.
        `solve`: the step matrix's (`_solver_of`), default the forward solves'."""
        if solve is None:
            coarse = self._coarse(lin, m, mask, h, v0.shape[1])
            solve = self._solver_of(lin, diagonal, coarse, mask, mass, h)
        dv, failed = solve(self._step_rhs(f0, lin, v0, mask, h))
        dvs = [dv]
        size = lambda r: optx.rms_norm(mask * r / diagonal)  # in m/s of Δv (Jacobi-scaled)
        first = None
        for _ in range(self._iterations() - 1):
            residual = self._residual(field, dv, x0, v0, m, mask, mass, h, t)
            first = size(residual) if first is None else first
            delta, failed_now = solve(-residual * mask)
            dv, failed = dv + delta, failed | failed_now
            dvs.append(dv)
        if first is None or not self.checks_corrections or self.newton:  # (Newton checks itself)
            return dvs, failed, jnp.zeros((), bool)
        last = size(self._residual(field, dv, x0, v0, m, mask, mass, h, t))
        floor = self._rounding_floor(lin, f0, x0, v0, mask, diagonal, h)  # (residuals below it are noise)
        return dvs, failed, jax.lax.stop_gradient(~(last <= first + floor))

    def _newton(self, field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t, guess):
        theta = self.theta
        # The residual Δv - h f/m, scaled per component by the Jacobi diagonal m/(m + θh D_ii +
        # θ²h² K_ii) of its Jacobian: the same root and Newton steps, and a residual in units of
        # the Δv error it implies, so that one tolerance serves both of Newton's tests.
        jacobi = mask * mass / diagonal + (1 - mask)

        def residual(dv, args):  # (m/s) on the free particles, Δv on the pinned
            field, x0, v0, m, mask, h, t = args
            vt = v0 + theta * dv
            f = field.total_force(x0 + theta * h * vt, vt, m, mask[:, 0], t)
            return jacobi * mask * (dv - h * f / m[:, None]) + (1 - mask) * dv

        _, _, rtol, atol = self._tolerances(x0.dtype)
        # No Δv is resolved below the rounding of the forces it balances (`_rounding_floor`): in
        # float32 that binds on stiff systems, in float64 not. A tolerance the caller chose is
        # kept as it is.
        if self.newton_atol is None:
            atol = jnp.maximum(atol, self._rounding_floor(lin, f0, x0, v0, mask, diagonal, h))
        # (The implicit adjoint's solves have cotangents or tangents of any size for right-hand
        # sides: `Relative` makes its tolerances relative to them.)
        gmres = lx.GMRES(rtol=rtol, atol=atol, norm=optx.rms_norm)
        newton = LineSearchNewton(rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=gmres)
        sol = optx.root_find(residual, newton, jax.lax.stop_gradient(guess), args=(field, x0, v0, m, mask, h, t),
                             max_steps=self.max_newton_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint(linear_solver=Relative(gmres)))
        failed = sol.result != optx.RESULTS.successful
        return sol.value * mask, diffrax.RESULTS.where(failed, diffrax.RESULTS.nonlinear_max_steps_reached,
                                                       diffrax.RESULTS.successful)


# One compiled-program boundary per step: diffrax traces a step several times (to find which
# parts of its state are traced, then in its loop), and under `grad` again; a jitted step is
# traced once for all of them. XLA inlines it, so the program it runs is the same.
@eqx.filter_jit
def _step(solver, field, t0, t1, y0, args):
    x0, v0 = y0
    m, free = args
    h = t1 - t0
    theta = solver.theta
    t = t0 + theta * h
    mask = jnp.asarray(free, x0.dtype)[:, None]
    mass = m[:, None]
    f0 = field.total_force(x0, v0, m, mask[:, 0], t)
    lin = field.linearise(x0, v0, m, t)
    diagonal = _diagonal(lin, mass, mask, theta * h, (theta * h) ** 2, x0)
    dvs, failed, diverged = solver._linearised(field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t)
    dv = dvs[-1]
    result = _step_result(failed, diverged)
    if solver.newton:
        dv, newton_result = solver._newton(field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t, dv)
        result = diffrax.RESULTS.where(result == diffrax.RESULTS.successful, newton_result, result)
    v1 = v0 + dv
    x1 = x0 + h * (v0 + theta * dv)
    return (x1, v1), result


def _diagonal(lin, mass, mask, alpha, beta, like):
    # The step matrix's diagonal, M + θh D_ii + θ²h² K_ii (1 on pinned rows): the Jacobi
    # preconditioner of the linear solves and the scaling of Newton's residual. It changes
    # iterations and tests, not solutions: no derivative.
    return jax.lax.stop_gradient((mass + lin.diagonal(alpha, beta, like)) * mask + (1 - mask))


# -- the linearised solves of a step, with their own reverse rule ------------------------------
#
# With one solve a step (`ImplicitEuler`'s default) the step is Δv = A(s)⁻¹ b(s), s the state
# and the system's parameters, A = M + θh D̃ + θ²h² K̃ and b = h f - θh² K̃ v, both from the same
# linearisation. Its reverse pass is the implicit function theorem for the residual
# r(s, Δv) = b(s) - A(s) Δv: with λ = A⁻¹ c (A is symmetric), the cotangent of s is that of
# r(·, Δv) at λ, one pullback through
#     h f - K̃ (θh² v + θ²h² Δv) - θh D̃ Δv - M Δv,
# where lineax's rule for the solve and the right-hand side's own derivative take two products
# with K̃ in reverse.
#
# Each simplified-Newton correction after it (`iterations > 1`, `ImplicitMidpoint`'s default)
# is one more solve with the same matrix, Δv_{k+1} = Δv_k + δ_k with A δ_k = g(s, Δv_k),
# g(s, Δv) = h f(x_θ, v_θ) - M Δv the θ-method's residual at Δv. In reverse, from the last
# correction back: with c the cotangent of Δv_{k+1} and λ_k = A⁻¹ c, the cotangent of s gains
# that of g(·, Δv_k) - A(·) δ_k at λ_k, and Δv_k's is c + (∂g/∂Δv_k)ᵀ λ_k (one pullback of the
# forces at x_θ, v_θ); then the first solve's rule as above, with Δv_1's cotangent. One
# transposed solve a solve, as in the forward pass.
#
# The rule also pulls back the update x1 = x0 + h (v0 + θ Δv), v1 = v0 + Δv (the state kept
# where the step was not taken) by hand. Reverse mode only (a `custom_vjp`): `step` uses it
# where the forces carry their reverse rules and Newton's method is off.
#
# The rule needs the step's iterates Δv_k, not solves for them. A step loop's reverse pass
# reruns each step from its checkpoint (diffrax's checkpoints hold states, not solves), and a
# rerun that solved again would cost the forward solves again. So the whole step is one rule
# (`_one_step`), whose forward pass saves its inputs alone: in the rerun nothing of its forward
# solves is used, and the compiler drops them. Its reverse pass gets the step's iterates and
# whether it was taken through a channel in the solver's state, `(Δvs, λs, flags, coarse)`
# `((n, N, d), (n, N, d), (2,), ...)` for `n` solves a step, the last the reverse pass's coarse
# factor and its `(ok, age)` (`_reverse_coarse`; `None` without one):
#
# - forward, each step writes its iterates and `flags = (1, taken)` into the channel it
#   returns, which the next step receives;
# - in reverse, each step's rule returns, as the cotangent of the channel it received, that
#   channel's own iterates and flags (the previous step's) with its λs. The reverse pass of the
#   step loop hands this to the previous step's rule as the cotangent of its channel output.
#
# So a rule whose channel cotangent has flags[0] == 1 has its own step's iterates and outcome.
# Where none came (the loop's last step, whose channel output nothing uses; a step called on its
# own; a channel fanned out to several steps, whose cotangents add up to flags[0] != 1) it
# solves for them itself, as its forward pass did. The λs are the transposed solves' warm
# starts: consecutive steps' λ differ little (A changes little over a step, and the cotangent of
# Δv is that of the state, smooth in time), and a transposed solve from zero takes several
# times the forward solve's iterations on a loss's smooth cotangent; each step's k-th starts
# from the k-th λ of the step after it, which the reverse pass has just solved; the coarse
# factor travels back the same way. The channel's values enter nothing else (they are `init`'s
# constants, under `stop_gradient`, and each step's outputs), so no gradient sees them: the
# iterates and the flags are the values the forward pass computed, and a guess changes where
# conjugate gradients start, not the solution they converge to (within their tolerances).


def _forces_and_linearisation(field, x0, v0, m, mask, t):
    return field.total_force(x0, v0, m, mask[:, 0], t), field.linearise(x0, v0, m, t)


def _sum_cotangents(trees):
    """The sum of cotangent trees of the same primal (integer leaves' `float0` kept)."""
    add = lambda a, b: jax.tree.map(lambda p, q: p if p.dtype == jax.dtypes.float0 else p + q, a, b)
    return functools.reduce(add, trees)


# The rule's forward and reverse passes are each a compiled-program boundary, as `_step` is:
# diffrax's and equinox's loops trace the rule several times (its primal, its forward pass under
# `jvp`, its reverse pass while finding which cotangents are zeros, then for the loop); jitted,
# each is traced once for all of them. XLA inlines them, so the program it runs is the same.
@eqx.filter_jit
def _one_step_forward(solver, static, arrays, t0, t1, x0, v0, m, mask, budget):
    """`(x1, v1, Δvs, failed, refused, budget)`: the linearised step from `(x0, v0)` and its
    corrections (`Δvs` `(n, N, d)`, one iterate a solve), taken (`x1, v1`) unless a solve
    `failed`, or it is `refused`: its corrections diverged or it gained energy beyond the
    budget."""
    field = eqx.combine(arrays, static)
    theta = solver.theta
    h = t1 - t0
    t = t0 + theta * h
    mass = m[:, None]
    f0, lin = _forces_and_linearisation(field, x0, v0, m, mask, t)
    diagonal = _diagonal(lin, mass, mask, theta * h, (theta * h) ** 2, v0)
    dvs, failed, diverged = solver._linearised(field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t)
    dv = dvs[-1]
    x1, v1 = x0 + h * (v0 + theta * dv), v0 + dv
    gained, budget = solver._budget(field, t0, t1, (x0, v0), (x1, v1), (m, mask[:, 0]), budget, ~failed & ~diverged)
    refused = gained | diverged
    taken = ~failed & ~refused
    x1, v1 = jnp.where(taken, x1, x0), jnp.where(taken, v1, v0)
    return x1, v1, jnp.stack(dvs), failed, refused, budget


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _one_step(solver, static, arrays, t0, t1, x0, v0, m, mask, budget, channel):
    """`(x1, v1, failed, refused, budget, channel)`: the linearised solves of one step of the
    vector field `eqx.combine(arrays, static)` with its checks (`_one_step_forward`); `channel`
    as above."""
    x1, v1, dvs, failed, refused, budget = _one_step_forward(solver, static, arrays, t0, t1, x0, v0, m, mask, budget)
    flags = jnp.stack([jnp.ones((), dvs.dtype), (~failed & ~refused).astype(dvs.dtype)])
    return x1, v1, failed, refused, budget, (dvs, jnp.zeros_like(dvs), flags, jax.tree.map(jnp.zeros_like, channel[3]))


def _one_step_fwd(solver, static, arrays, t0, t1, x0, v0, m, mask, budget, channel):
    out = _one_step(solver, static, arrays, t0, t1, x0, v0, m, mask, budget, channel)
    return out, (arrays, t0, t1, x0, v0, m, mask, budget, channel)


@eqx.filter_jit
def _one_step_bwd(solver, static, residuals, cotangents):
    arrays, t0, t1, x0, v0, m, mask, budget, channel = residuals
    c_x1, c_v1, _, _, _, (given_dvs, later, flags, given_coarse) = cotangents
    theta = solver.theta
    h = t1 - t0
    t = t0 + theta * h
    mass = m[:, None]
    state = lambda arrays, x0, v0, m, t: _forces_and_linearisation(eqx.combine(arrays, static), x0, v0, m, mask, t)
    (f0, lin), state_pullback = jax.vjp(state, arrays, x0, v0, m, t)
    # The step matrix's solves, preconditioned as the reverse pass's (`MIN_TWO_LEVEL_REVERSE`,
    # `_reverse_coarse`).
    diagonal = _diagonal(lin, mass, mask, theta * h, (theta * h) ** 2, v0)
    coarse, handed = solver._reverse_coarse(lin, m, mask, h, v0.shape[1], given_coarse)
    solve = solver._solver_of(lin, diagonal, coarse, mask, mass, h)

    def own():  # the step's own iterates and outcome, where no later step handed them back
        field = eqx.combine(arrays, static)
        dvs, failed, diverged = solver._linearised(field, lin, f0, diagonal, x0, v0, m, mask, mass, h, t, solve)
        y1 = (x0 + h * (v0 + theta * dvs[-1]), v0 + dvs[-1])
        gained, _ = solver._budget(field, t0, t1, (x0, v0), y1, (m, mask[:, 0]), budget, ~failed & ~diverged)
        return jnp.stack(dvs), ~failed & ~gained & ~diverged

    dvs, taken = jax.lax.cond(flags[0] == 1, lambda: (given_dvs, flags[1] > 0.5), own)
    dvs, taken = jax.lax.stop_gradient((dvs, taken))
    # The update x1 = x0 + h (v0 + θ Δv), v1 = v0 + Δv, where taken (else the state is kept).
    c_x1, c_kept_x = jnp.where(taken, c_x1, 0.0), jnp.where(taken, 0.0, c_x1)
    c_v1, c_kept_v = jnp.where(taken, c_v1, 0.0), jnp.where(taken, 0.0, c_v1)
    c_dv = theta * h * c_x1 + c_v1  # (of the last iterate)
    c_h = jnp.sum(c_x1 * (v0 + theta * dvs[-1]))
    # The transposed solves (A is symmetric), the last solve's first; each raises if it fails, as
    # lineax's do (a reverse pass has no result to report it in), and starts from the λ of the
    # same solve in the step after this one.
    transposed = lambda k, c: solve(c * mask, throw=True, guess=later[k] * mask)[0]
    lams = [None] * dvs.shape[0]

    def correction(arrays, lin, x0, v0, m, t, h, dv, delta):  # g(s, Δv) - A δ
        g = -solver._residual(eqx.combine(arrays, static), dv, x0, v0, m, mask, m[:, None], h, t)
        a, b = theta * h, (theta * h) ** 2
        return (g - m[:, None] * delta - lin.step_mv(a, b)(delta)) * mask

    corrections = []  # each correction's cotangents of (arrays, lin, x0, v0, m, t, h)
    for k in range(dvs.shape[0] - 1, 0, -1):
        lams[k] = transposed(k, c_dv)
        _, pullback = jax.vjp(correction, arrays, lin, x0, v0, m, t, h, dvs[k - 1], dvs[k] - dvs[k - 1])
        *of_state, c_previous, _ = pullback(lams[k])
        corrections.append(of_state)
        c_dv = c_dv + c_previous
    lams[0] = transposed(0, c_dv)
    dv = dvs[0]

    def first(f0, lin, v0, m, h):  # b(s) - A(s) Δv_1
        a, b = theta * h, (theta * h) ** 2
        r = h * f0 - lin.stiffness_mv(theta * h * h * v0 + b * dv) - a * lin.damping_mv(dv) - m[:, None] * dv
        return r * mask

    _, first_pullback = jax.vjp(first, f0, lin, v0, m, h)
    c_f0, c_lin, c_v0_r, c_m_r, c_h_r = first_pullback(lams[0])
    # Each cotangent of the state and the parameters: this pullback's plus the corrections'.
    of = lambda i, own: _sum_cotangents([own, *(c[i] for c in corrections)])
    c_arrays, c_x0_s, c_v0_s, c_m_s, c_t = state_pullback((c_f0, of(1, c_lin)))
    c_arrays, c_x0_s, c_v0_r, c_m_r = of(0, c_arrays), of(2, c_x0_s), of(3, c_v0_r), of(4, c_m_r)
    c_t, c_h_r = of(5, c_t), of(6, c_h_r)
    c_h = c_h + c_h_r  # (t = t0 + θ h, h = t1 - t0)
    c_t0, c_t1 = (1 - theta) * c_t - c_h, theta * c_t + c_h
    c_x0 = c_kept_x + c_x1 + c_x0_s
    c_v0 = c_kept_v + c_v1 + h * c_x1 + c_v0_r + c_v0_s
    zeros = lambda tree: jax.tree.map(jnp.zeros_like, tree)
    return (c_arrays, c_t0, c_t1, c_x0, c_v0, c_m_r + c_m_s, zeros(mask), zeros(budget),
            (channel[0], jnp.stack(lams), channel[2], handed))


_one_step.defvjp(_one_step_fwd, _one_step_bwd)


@eqx.filter_jit
def _one_step_jit(solver, field, t0, t1, y0, args, solver_state):
    """`_one_step` as a solver's step: `(y1, result, solver_state)`. (A compiled-program
    boundary, as `_step` is.)"""
    x0, v0 = y0
    m, free = args
    mask = jnp.asarray(free, x0.dtype)[:, None]
    arrays, static = eqx.partition(field, eqx.is_array)
    x1, v1, failed, refused, budget, channel = _one_step(solver, static, arrays, t0, t1, x0, v0, m, mask,
                                                         solver_state[:3], solver_state[3])
    return (x1, v1), _step_result(failed, refused), (*budget, channel)


def _step_result(cg_failed, gained) -> diffrax.RESULTS:
    """The step's result: `breakdown` where a conjugate-gradient solve broke down or did not
    converge within `max_cg_steps` (lineax's own `max_steps_reached` would read as the whole
    solve's step budget), else `nonlinear_divergence` where the step's corrections diverged
    (`ImplicitEuler`) or it raised the energy beyond what the forces can supply
    (`energy_rtol`). Newton's own failure (`newton=True`) is
    `nonlinear_max_steps_reached`."""
    result = diffrax.RESULTS.where(gained, diffrax.RESULTS.nonlinear_divergence, diffrax.RESULTS.successful)
    return diffrax.RESULTS.where(cg_failed, diffrax.RESULTS.breakdown, result)


class ImplicitEuler(AbstractImplicitSolver):
    r"""Backward Euler for particle systems, Baraff–Witkin's large steps: stable at any step for
    stiff springs and contact, first order, with numerical damping that grows with `h` (a
    spring's oscillation of frequency $\omega$ loses a fraction $\approx \omega^2 h^2/2$ of its
    amplitude per step when $\omega h \ll 1$; all of it when $\omega h \gg 1$).

    By default one linear solve a step (the linearised step, eq. 16 of Baraff & Witkin 1998);
    `newton=True` iterates to the exact backward-Euler step. See
    `jaxparticles._solver.implicit` for the equations.

    **Arguments** (all optional):

    - `rtol`, `atol`: conjugate-gradient tolerances on the root-mean-square residual, relative
        to the step's right-hand side (scaled to a largest entry of 1). Default `sqrt(eps)` of
        the dtype: `3.5e-4` in float32 (tighter stagnates in float32 rounding), `1.5e-8` in
        float64.
    - `max_cg_steps`: conjugate-gradient iterations a step before the step fails. Default 1000.
    - `iterations`: linear solves a step with the same matrix: the linearised step, then
        `iterations - 1` simplified-Newton corrections $A\,\delta = -(M\,\Delta v - h f(x_\theta,
        v_\theta))$ with the step's matrix $A$ towards the θ-method's equations. Default 1 here
        (Baraff–Witkin's step), 2 for [`jaxparticles.ImplicitMidpoint`][]. Here, corrections
        whose last leaves a larger residual (scaled by the Jacobi diagonal, beyond the rounding
        floor below) than the linearised step's diverged, and the step fails
        (`diffrax.RESULTS.nonlinear_divergence`).
    - `two_level`: the two-level preconditioner (a coarse correction on blocks of the grid, see
        `jaxparticles._preconditioner`) for systems whose particles a grid interaction lays
        out: `True` always (a system without one is refused at set-up with a `ValueError`),
        `False` never (Jacobi's alone), `None` (default) from 2048
        particles on, where it pays for its set-up each step, and in the transposed solves of
        a reverse pass (the linearised steps' own rule) from 1024 on.
    - `newton`: iterate to the exact implicit step (Newton's method with a backtracking line
        search, from the linearised step). Default `False`.
    - `newton_rtol`, `newton_atol` (m/s): Newton's (and its GMRES's) tolerances on $\Delta v$
        and on the Jacobi-scaled residual. Defaults `sqrt(eps)`, and `1e-3 sqrt(eps)` m/s or the
        rounding floor, whichever is larger: 10x the $\Delta v$ error that rounding of the
        forces implies, $10\,h\,\epsilon\,(|x| K_{ii} + |v| D_{ii} + |f_i|)/(M + \theta h D_{ii}
        + \theta^2 h^2 K_{ii})$ as an RMS (it binds in float32 on stiff systems).
    - `max_newton_steps`: Newton iterations before the step fails. Default 16. Newton's
        settings (these three) are refused with a `ValueError` without `newton=True`.
    - `energy_rtol`: the energy check's tolerance (below), relative to the energies' size.
        Default 0.5.

    Backward Euler dissipates energy, so the kinetic energy after a step can be at most the
    solve's initial energy, plus what the forces can have supplied (as for
    [`jaxparticles.ImplicitMidpoint`][]), less the lowest potential energy reached so far. A
    step after which it exceeds that by more than `energy_rtol` times the energies' size (the
    initial kinetic energy and the magnitudes of the initial and lowest potential energies)
    fails (`diffrax.RESULTS.nonlinear_divergence`, the state left at the last good step). That
    catches a linearised step that cannot hold a stiff energy its linearisation does not see
    (e.g. a behaviour function quartic near rest, such as `1 - cos θ`, whose Hessian vanishes
    where it is flat): such a run speeds up without bound, and is reported, not returned as
    motion. The potential energy itself may jump for a few steps where stiff contact starts
    (the linearised step overshoots into it, and dissipates it again): that passes.
    """

    theta: ClassVar[float] = 1.0
    default_iterations: ClassVar[int] = 1
    checks_corrections: ClassVar[bool] = True

    def order(self, terms):
        return 1

    def _gained(self, e_start, size_start, supplied, u_low, k1, u1):
        # The kinetic energy against what the budget leaves for it: at most the initial energy
        # plus the supplied, less the lowest potential energy reached (`u_low`, or `u1` where
        # lower). Backward Euler's linearised step overshoots into stiff contact where it starts
        # (the potential energy then jumps many-fold for a few steps, and the step's dissipation
        # takes it out again, the motion slow throughout); that passes. A step that does not
        # hold a stiff energy makes the particles move faster than any energy they had: that
        # fails. The size leaves out the current potential energy, which a diverging step makes
        # huge.
        low = jnp.minimum(u_low, u1)
        size = size_start + jnp.abs(low)
        floor = 1e3 * jnp.finfo(k1.dtype).eps * size
        return k1 - (e_start + supplied - low) > self.energy_rtol * size + floor


class ImplicitMidpoint(AbstractImplicitSolver):
    r"""The implicit midpoint rule for particle systems: stable at any step, second order, and
    symplectic — no numerical damping, so a fitted damping coefficient is the system's own.
    Stiff modes it cannot resolve ($\omega h \gg 1$) are kept, not damped: they oscillate at a
    wrong (aliased) frequency with their amplitude.

    By default two linear solves a step with one matrix: the linearised step, then one
    simplified-Newton correction. That is second order where the linearisation is the exact
    Jacobian (no projected pair, no direct force, no position-dependent dissipation), first
    order otherwise; `newton=True` solves the nonlinear equations: the implicit midpoint rule
    itself, second order always.

    The midpoint rule conserves energy (up to its error) where backward Euler dissipates it, so
    its steps are checked against the energy: a step fails (`diffrax.RESULTS.nonlinear_divergence`,
    the state left at the last good step) when the kinetic plus potential energy after it exceeds
    the solve's initial energy by more than what the forces can have supplied — the work
    $h\,|F\cdot v|$ of the direct forces at each step's midpoint and each potential's own change
    in time, summed — plus `energy_rtol` times the energies' size (the initial and current
    kinetic energies and magnitudes of the potential energies) and a rounding floor. Where stiff
    contact starts within a step the corrections diverge and the energy grows without bound;
    such a run is reported, not returned as motion — use [`jaxparticles.ImplicitEuler`][] or a
    smaller `dt` there.

    **Arguments:** as for [`jaxparticles.ImplicitEuler`][] (its `iterations` default 2 here;
    `energy_rtol` default 0.5, the solvers guide says why).
    """

    theta: ClassVar[float] = 0.5
    default_iterations: ClassVar[int] = 2

    def order(self, terms):
        return 2


def _kinetic(v, m, free):
    """The free particles' kinetic energy (J)."""
    return 0.5 * jnp.sum(jnp.asarray(free, v.dtype) * m * jnp.sum(v * v, axis=-1))
