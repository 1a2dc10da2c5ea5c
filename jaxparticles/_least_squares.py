r"""Nonlinear least squares on a simulation: minimise $\chi^2(\theta) = \sum_i r_i(\theta)^2$ over
the trained leaves with optimistix's Gauss–Newton family, one jitted step at a time.

Each step takes the residuals and their Jacobian at a trial point; the Jacobian is formed in
forward mode, one Jacobian-vector product per parameter (a simulation's tangent is as cheap as
its value, and `n` residuals are many more than `P` parameters), and the step solves the damped
linear least-squares problem by QR of $[J;\ \sqrt\lambda I]$, which does not square $J$'s
condition number as the normal equations $J^\top J$ would.
"""

import functools
import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._fit import FitResult, progress_bar, trainable
from ._matrix_free import matrix_free, run as run_matrix_free
from ._parameters import DENSE_MAX, REVERSE_WARNING, Parameters, residuals_and_jacobian_at, residuals_at
from ._residuals import forward_capable

_ACCEPTED = (optx.LevenbergMarquardt, optx.GaussNewton, optx.Dogleg, optx.IndirectLevenbergMarquardt)


def default_solver(dtype) -> optx.AbstractLeastSquaresSolver:
    """Levenberg–Marquardt with tolerances on the relative change of the parameters and of the
    residuals: 1e-4 in float32 (the residuals' own rounding is ~1e-7 of the positions, a few
    1e-5 in units of a millimetre-sized noise), 1e-8 in float64."""
    tol = 1e-4 if jnp.finfo(dtype).bits < 64 else 1e-8
    return optx.LevenbergMarquardt(rtol=tol, atol=tol, norm=optx.rms_norm)


def fit_least_squares(residual_fn: Callable, model, where: Callable, *, solver=None, steps: int = 100,
                      positive=True, progress=False, tol: float = 1e-2, jacobian: str = "auto",
                      damping: float | None = None) -> FitResult:
    r"""Minimise $\chi^2 = \sum_i r_i^2$ of `residual_fn(model)` `(n,)` over the leaves
    `where(model)` by Levenberg–Marquardt (or another Gauss–Newton-type optimistix solver).

    **Arguments:**

    - `residual_fn`: `model -> (n,)` residuals, e.g. [`jaxparticles.trajectory_residuals`][].
        It is differentiated in forward mode; a [`jaxparticles.TrajectoryResiduals`][] does so
        with `diffrax.ForwardMode()` whatever adjoint it was built with, and a function without
        forward mode (a `jax.custom_vjp` inside) gets a reverse-mode Jacobian, one reverse pass
        per residual, with a warning.
    - `model`: any pytree (a `jp.System`, a tuple `(system, particles)`, ...).
    - `where`: picks the trained leaves (one or a tuple), as in [`jaxparticles.fit`][].
    - `solver`: `optimistix.LevenbergMarquardt` (default: relative and absolute tolerances of
        1e-4 in float32 and 1e-8 in float64 on the RMS change of the working parameters and of
        the residuals), `optimistix.GaussNewton`, `optimistix.Dogleg` or
        `optimistix.IndirectLevenbergMarquardt`.
    - `steps`: the most solver steps (each evaluates the residuals and their Jacobian once; a
        rejected trial step counts).
    - `positive`: `True` (default) fits `log` of every trained leaf (each must start `> 0`),
        `False` the values; or a tuple of bools, one per leaf of `where(model)` (e.g. a
        stiffness in log space beside initial velocities of either sign).
    - `progress`: `True` for a `tqdm.auto` bar, or a bar of your own.
    - `jacobian`: `"dense"`, `"matrix-free"`, or `"auto"` (default): dense for up to 256
        parameters, matrix-free above (see below).
    - `damping`: the first Levenberg–Marquardt damping $\lambda_0$, relative to the diagonal
        of $J^\top J$ at the start (with the dense Jacobian, Marquardt's scaling makes that
        diagonal 1; matrix-free, relative to its mean): `None` (default) for optimistix's 1
        with the dense Jacobian and Nielsen's $10^{-3}$ matrix-free. A
        start near the minimum (an L-BFGS result whose loss has settled) takes nearly
        Gauss–Newton steps at once with `damping=1e-2`; from far away a small damping costs
        rejected steps. Only for `LevenbergMarquardt` and the matrix-free fit: a `ValueError`
        for another solver (`IndirectLevenbergMarquardt` takes its own `lambda_0`).
    - `tol`: the fit stops (`converged`) when the Gauss–Newton step from the accepted iterate
        is at most `tol` standard errors long (in the covariance's metric, $|J\Delta|^2 \le$
        `tol`$^2 s^2$, with $s^2$ as in [`jaxparticles.uncertainty`][]): the estimate is then
        within `tol` of its own uncertainty from the minimum. It stops too when the solver's
        own tolerance is met. Default 0.01. Unlike a test on the change of $\chi^2$ this holds
        in float32, whose sum of $n$ squares resolves $\chi^2$ only to ~$10^{-7} n$.

    **Returns** a [`jaxparticles.FitResult`][]: `losses` holds $\chi^2$ of the accepted iterate
    after each step, the first being the start's and the last the returned model's; `history`
    the trained leaves at the same iterates; `converged` whether the solver's tolerance was met
    within `steps`; `evaluations` the residual-and-Jacobian evaluations; `message` what went
    wrong, if anything.

    **The Jacobian.** Dense (up to 256 parameters by default): formed by `P` Jacobian-vector
    products per step (batched; a simulation's tangent costs about what its value does), and
    the step solved by QR. Matrix-free (above 256, e.g. a per-spring stiffness field): never
    formed; each step solves $(J^\top J + \lambda I)\delta = -J^\top r$ by conjugate
    gradients, each product one linearised forward pass and one reverse pass, with
    Levenberg–Marquardt's damping by Nielsen's rule; `solver` does not apply to it (a
    `ValueError` if given). Its step cost grows with the conjugate-gradient iterations (at most
    100 per step), not with `P`; the residual function needs a reverse mode too (a
    `TrajectoryResiduals` with its default adjoint has both). Residuals that are not finite at the
    start are a `ValueError` naming the parameters; at a trial point the step is rejected and
    the trust region shrinks, and the first such iteration is named in `message`.
    """
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"fit_least_squares: steps must be a positive integer, got {steps!r}")
    params = Parameters(model, where, positive, "fit_least_squares")
    if jacobian not in ("auto", "dense", "matrix-free"):
        raise ValueError(f"fit_least_squares: jacobian must be 'auto', 'dense' or 'matrix-free', got {jacobian!r}")
    if damping is not None and not (isinstance(damping, (int, float)) and np.isfinite(damping) and damping > 0):
        raise ValueError(f"fit_least_squares: damping must be a finite number > 0 (or None), got {damping!r}")
    if jacobian == "matrix-free" or (jacobian == "auto" and params.size > DENSE_MAX):
        if solver is not None:
            raise ValueError("fit_least_squares: the matrix-free fit (more than 256 parameters, or "
                             "jacobian='matrix-free') is its own Levenberg-Marquardt; pass solver=None, or "
                             "jacobian='dense' for an optimistix solver")
        return _fit_matrix_free(residual_fn, model, where, params, steps, tol, progress, damping)
    solver = default_solver(params.dtype) if solver is None else solver
    if not isinstance(solver, _ACCEPTED):
        raise ValueError(f"fit_least_squares: solver must be one of {', '.join('optimistix.' + c.__name__ for c in _ACCEPTED)}, "
                         f"got {type(solver).__name__}")
    if damping is not None and not isinstance(solver, optx.LevenbergMarquardt):
        raise ValueError(f"fit_least_squares: damping is optimistix.LevenbergMarquardt's first lambda; "
                         f"{type(solver).__name__} takes none here (pass damping=None)")
    theta0 = params.theta
    fwd = forward_capable(residual_fn)
    # The residuals and their Jacobian at each trial point come from one compiled program,
    # shared with jp.uncertainty and with every later fit of the same residual function; the
    # solver's step program is linear algebra on them (see _Programs).
    evaluate = lambda theta: residuals_and_jacobian_at(fwd, residual_fn, params.layout, model, theta)
    r0, jac0, forward = evaluate(theta0)
    if not bool(forward):
        warnings.warn("fit_least_squares: " + REVERSE_WARNING, stacklevel=2)
    if not (np.all(np.isfinite(np.asarray(r0))) and np.all(np.isfinite(np.asarray(jac0)))):
        raise ValueError("fit_least_squares: the residuals are not finite at the start, " + _where_text(params, theta0))
    # Marquardt's scaling: the solver works on u = D (theta - theta0), D the start's Jacobian
    # column norms, so that its damping lambda*I is lambda*diag(J^T J) in theta and its trust
    # region's first radius means the same for a stiffness and a damping.
    norms = jnp.linalg.norm(jac0, axis=0)
    scale = jnp.where(jnp.isfinite(norms) & (norms > 0), norms, 1.0)
    dof = max(int(r0.shape[0]) - params.size, 1)
    known = bool(getattr(residual_fn, "sigma_known", False))
    programs = _programs(solver)
    u0 = jnp.zeros_like(theta0)
    state = programs.initial_state(u0, (r0, jac0, u0), jax.ShapeDtypeStruct(r0.shape, r0.dtype))
    if damping is not None:  # Levenberg-Marquardt's lambda is 1 / its trust region's step size
        state = eqx.tree_at(lambda s: s.search_state.step_size, state,
                            jnp.asarray(1.0 / damping, state.search_state.step_size.dtype))
    to_theta = lambda u: theta0 + u / scale

    bar = progress_bar(progress, steps, "fit_least_squares")
    u, losses, history, nan_at = u0, [], [], None
    done, result, taken, radius = False, optx.RESULTS.successful, 0, 1.0
    for k in range(steps):
        previous = np.asarray(u)
        trial = state.y_eval  # where the solver evaluates the residuals in this step
        r, jac = (r0, jac0) if k == 0 else evaluate(to_theta(trial))[:2]
        u, state, chi2, done, result, radius, decrement = programs.step(u, state, (r, jac / scale, trial))
        taken = k + 1
        # Within `tol` standard errors of the minimum: the Gauss-Newton step from here has
        # length sqrt(decrement / s^2) in the metric of the covariance.
        s2 = 1.0 if known else float(chi2) / dof
        near = bool(np.isfinite(float(decrement))) and float(decrement) <= tol**2 * s2
        rejected = k > 0 and np.array_equal(np.asarray(u), previous)
        if nan_at is None and rejected and not np.all(np.isfinite(np.asarray(r))):
            nan_at = (k, np.asarray(to_theta(trial)))
        losses.append(float(chi2))
        history.append(np.asarray(to_theta(u)))
        if bar is not None:
            bar.set_postfix(chi2=f"{float(chi2):.4e}", refresh=False)
            bar.update(1)
        # The solver's own tolerance also stops steps that a small trust region keeps short
        # away from the minimum: then go on while steps remain, unless the region collapsed.
        distance = float(np.sqrt(max(float(decrement), 0.0) / s2)) if np.isfinite(float(decrement)) else float("inf")
        collapsed = radius is not None and float(radius) <= float(jnp.finfo(params.dtype).eps)
        if near or (bool(done) and (distance <= 10 * tol or collapsed or result != optx.RESULTS.successful)):
            break
    if bar is not None and bar is not progress:
        bar.close()
    # The solver's own tolerance (a small change of the iterate and of the residuals) counts
    # as converged only where the Gauss-Newton step left is within 10 tol standard errors, and
    # not after a trust region shrunk to nothing (its zero step meets that tolerance).
    solver_stop = bool(done) and bool(result == optx.RESULTS.successful) and not collapsed
    converged = bool(near or (solver_stop and distance <= 10 * tol))
    if converged:
        message = ""
    elif solver_stop:
        message = (f"fit_least_squares: the solver's tolerance was met, but the Gauss-Newton step from the result is "
                   f"{distance:.3g} standard errors long: it is not at a minimum (the steps shrank where the residuals' "
                   "linear model predicts them badly); start nearer, e.g. fit with jp.fit first")
    elif not bool(done):
        message = (f"fit_least_squares: no convergence within steps={steps} (the last step changed chi^2 from "
                   f"{losses[max(0, len(losses) - 2)]:.6g} to {losses[-1]:.6g}); pass more steps")
    elif collapsed:
        message = ("fit_least_squares: the trust region shrank to nothing: no step from the last iterate lowers chi^2 "
                   "(the residuals are not smooth there, or not finite around it); start nearer, or fit with jp.fit first")
    else:
        message = f"fit_least_squares: the solver stopped: {result}"
    return _result(params, model, where, history, losses, converged, taken, message, nan_at)


def _result(params, model, where, history, losses, converged, evaluations, message, nan_at) -> FitResult:
    """The `FitResult` of a least-squares fit from its iterates `history` (working vectors)
    and their chi^2 `losses`; a fit that did not converge warns with its `message`, to which
    the first trial point with non-finite residuals `nan_at = (step, theta)` is added."""
    if nan_at is not None:
        message += ("; " if message else "") + (f"the residuals were not finite at the trial point of step {nan_at[0]}, "
                                                 + _where_text(params, nan_at[1]) + " (the step was rejected)")
    if not converged:
        warnings.warn(message, stacklevel=3)
    spec = trainable(model, where)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[eqx.filter(params.to_model(jnp.asarray(h)), spec)
                                                                 for h in history])
    return FitResult(model=params.to_model(jnp.asarray(history[-1])), losses=jnp.asarray(losses, params.dtype),
                     history=stacked, converged=converged, evaluations=evaluations, message=message)


class _Programs:
    """The compiled step of a solver. The residual function it minimises, `fn(u, (r, jac,
    u_at))`, returns residuals `r` evaluated outside at the solver's trial point `u_at` (a
    custom JVP gives `jac @ du` for their linearisation), so the step is linear algebra on
    `(n,)` and `(n, P)` arrays: it compiles in a moment, and one program serves every residual
    function of the same size. It is an error (raised) for the solver to evaluate anywhere
    else; optimistix's Gauss–Newton family evaluates once per step, at `state.y_eval`."""

    def __init__(self, solver):
        self.solver, self.options, self.tags, self._state = solver, {"jac": "fwd"}, frozenset(), {}
        self.fn = lambda u, args: (_evaluated(u, *args), None)
        self.step = eqx.filter_jit(self._step)  # the state's linearisation jaxpr is static, kept by identity

    def initial_state(self, u0, args, f_struct):
        # The initial state depends only on shapes: one per size of problem, so its static
        # jaxpr, and the compiled step, are reused by every fit of that size.
        key = (u0.shape, u0.dtype, f_struct.shape)
        if key not in self._state:
            self._state[key] = self.solver.init(self.fn, u0, args, self.options, f_struct, None, self.tags)
        return self._state[key]

    def _step(self, u, state, args):
        r, jac, u_at = args
        ok = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac))
        args = (_finite(r), jnp.where(ok, jac, 0.0), u_at)
        u, state, _ = self.solver.step(self.fn, u, args, self.options, state, self.tags)
        done, result = self.solver.terminate(self.fn, u, args, self.options, state, self.tags)
        chi2 = jnp.sum(state.f_info.residual**2)
        return (u, state, chi2, done, result, _step_size(state), _newton_decrement(state.f_info))


@jax.custom_jvp
def _evaluated(u, r, jac, u_at):
    return eqx.error_if(r, jnp.any(u != u_at), "fit_least_squares: the solver evaluated its residuals away from "
                        "the trial point they were computed at")


@_evaluated.defjvp
def _evaluated_jvp(primals, tangents):
    u, r, jac, u_at = primals
    return _evaluated(u, r, jac, u_at), jac @ tangents[0]


def _programs(solver) -> _Programs:
    try:
        return _cached_programs(solver)
    except TypeError:  # a solver with array fields is not hashable: compile for this fit alone
        return _Programs(solver)


@functools.lru_cache(maxsize=16)
def _cached_programs(solver) -> _Programs:
    return _Programs(solver)


def _newton_decrement(f_info):
    r"""$|J \Delta|^2$ for the Gauss–Newton step $\Delta$ from the accepted iterate: the
    residuals' squared norm projected on the Jacobian's columns, from its QR (the decrease of
    $\chi^2$ the linearised model predicts; in units of $s^2$, the squared distance to the
    minimum in the covariance's metric)."""
    q, _ = jnp.linalg.qr(f_info.jac.as_matrix())
    return jnp.sum((q.T @ f_info.residual) ** 2)


def _step_size(state):
    try:
        return state.search_state.step_size
    except AttributeError:
        return None


def _finite(r):
    """`r`, or where any entry is not finite (a solve that blew up at a trial point) a constant
    vector whose sum of squares is far above any real one but finite: the trust region then
    sees a failed step and shrinks, where a NaN would compare as neither better nor worse."""
    big = jnp.sqrt(jnp.finfo(r.dtype).max) / (4.0 * jnp.sqrt(jnp.asarray(r.size, r.dtype)))
    return jnp.where(jnp.all(jnp.isfinite(r)), r, jnp.full_like(r, big))


def _fit_matrix_free(residual_fn, model, where, params, steps, tol, progress, damping) -> FitResult:
    theta0 = params.theta
    r0 = np.asarray(residuals_at(residual_fn, params.layout, model, theta0))
    if not np.all(np.isfinite(r0)):
        raise ValueError("fit_least_squares: the residuals are not finite at the start, " + _where_text(params, theta0))
    programs = matrix_free(forward_capable(residual_fn), residual_fn, params.layout)
    bar = progress_bar(progress, steps, "fit_least_squares")

    def on_step(k, theta, chi2):
        if bar is not None:
            bar.set_postfix(chi2=f"{chi2:.4e}", refresh=False)
            bar.update(1)

    known = bool(getattr(residual_fn, "sigma_known", False))
    _, losses, history, converged, evaluations, nan_at = run_matrix_free(
        programs, model, theta0, steps, tol, max(r0.shape[0] - params.size, 1), known, on_step,
        1e-3 if damping is None else damping)
    if bar is not None and bar is not progress:
        bar.close()
    message = "" if converged else (f"fit_least_squares: no convergence within steps={steps} (matrix-free; chi^2 "
                                    f"{losses[max(0, len(losses) - 2)]:.6g} -> {losses[-1]:.6g}); pass more steps")
    return _result(params, model, where, history, losses, converged, evaluations, message, nan_at)


def _where_text(params: Parameters, theta) -> str:
    values = np.asarray(params.values(jnp.asarray(theta)))
    shown = ", ".join(f"{n} = {v:.6g}" for n, v in list(zip(params.names, values))[:8])
    more = f" (and {params.size - 8} more)" if params.size > 8 else ""
    return f"at {shown}{more}"
