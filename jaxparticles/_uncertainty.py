r"""How sure a least-squares fit is: the Gauss–Newton covariance at the estimate, its standard
errors, correlations, Wald and profile-likelihood intervals, and the parameter combinations the
data do not determine.

At a minimum $\hat\theta$ of $\chi^2(\theta) = \sum_i r_i(\theta)^2$ with Jacobian
$J = \partial r / \partial\theta$ `(n, P)`, the covariance of the estimate is (Bates & Watts,
*Nonlinear Regression Analysis and Its Applications*, 1988, §2.3)

$$C_\theta = s^2 (J^\top J)^{-1}, \qquad s^2 = \chi^2(\hat\theta) / (n - P),$$

or $s^2 = 1$ when the residuals are already divided by the known noise. It is computed from
the singular value decomposition of $J$ (columns scaled to unit norm), which does not square
$J$'s condition number. A positive parameter fitted as $\theta = \log p$ has, by the delta
method, $\mathrm{se}(p) = p\, \mathrm{se}(\theta)$; its Wald interval
$\exp(\hat\theta \pm z\, \mathrm{se}(\theta))$ stays positive and is asymmetric in $p$.
"""

import functools
import warnings
from collections.abc import Callable
from statistics import NormalDist
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ._matrix_free import column_norms, linearised, normal_operator
from ._parameters import DENSE_MAX, REVERSE_WARNING, Parameters, residuals_and_jacobian_at, residuals_at
from ._residuals import TrajectoryResiduals, forward_capable

# A relative standard error above this (sd(log p) for a positive parameter) is "weakly
# determined": the data leave the value uncertain by a factor of e or more.
WEAK = 1.0
# The shift of the estimate when the step is halved, in standard errors, above which the
# report warns that discretisation error competes with noise.
DISCRETISATION_WARN = 0.25
# At a minimum the Gauss–Newton step is this many standard errors long at most.
NOT_AT_MINIMUM = 0.1


class Direction(NamedTuple):
    """A combination of the working parameters (an eigenvector of the Fisher information
    $J^\\top J / s^2$): `std`, its standard deviation (the eigenvalue's $-1/2$ power; `inf` if
    the data do not see it), and `weights`, parameter name to component (unit norm)."""

    std: float
    weights: dict


class Profile(NamedTuple):
    """A profile likelihood of one parameter: `low`, `high` the interval (the parameter's own
    units); `values` the parameter values evaluated and `delta_chi2` their
    $[\\chi^2_\\text{profile} - \\chi^2_\\text{min}] / s^2$, sorted by value; `threshold` the
    level's $z^2$."""

    low: float
    high: float
    values: np.ndarray
    delta_chi2: np.ndarray
    threshold: float


class Uncertainty(eqx.Module):
    r"""The uncertainty of a fitted model, from [`jaxparticles.uncertainty`][].

    **Fields** (`P` trained values, flattened in the order of `where(model)`):

    - `names`: one name per value, e.g. `model.forces[1].stiffness`.
    - `estimate`: the values `(P,)`, in their own units.
    - `covariance`: `(P, P)`, in the values' own units (the delta method for positive ones).
    - `working_covariance`: `(P, P)` in the space of the fit ($\log p$ for positive values).
    - `correlation`: `(P, P)`.
    - `s2`: the residual variance used, $\chi^2/(n-P)$ or the given one; `sigma2_estimated`
        whether it was estimated; `chi2`, `n` (residuals), `dof` ($n - P$).
    - `undetermined`: the names of values the data do not determine at all (a singular
        direction of $J$: a spring that never stretches); their standard errors are `inf`,
        and `covariance` holds only the determined part (a pseudo-inverse).
    - `weak`: the names of values with a relative standard error above 1.
    - `distance`: the Gauss–Newton step from the estimate to the minimum, in standard errors
        (0 at a minimum; a warning above 0.1).
    - `discretisation_shift`: `(P,)` the estimate's change when the residuals are
        re-evaluated at half the step (a Gauss–Newton step on them), in standard errors;
        `None` when not checked.

    **Methods:** `stderr` (a property), `interval(level)`, `report()`, `directions()`,
    `profile(which, level)`.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    estimate: np.ndarray
    covariance: np.ndarray
    working_covariance: np.ndarray
    correlation: np.ndarray
    s2: float
    sigma2_estimated: bool = eqx.field(static=True)
    chi2: float
    n: int = eqx.field(static=True)
    dof: int = eqx.field(static=True)
    undetermined: tuple[str, ...] = eqx.field(static=True)
    weak: tuple[str, ...] = eqx.field(static=True)
    distance: float
    discretisation_shift: np.ndarray | None
    _theta: np.ndarray
    _working_stderr: np.ndarray
    _fisher: tuple  # (eigenvalues ascending, eigenvectors as columns) of J^T J / s^2, working space
    _params: Parameters = eqx.field(static=True)
    _residuals: Callable = eqx.field(static=True)

    @property
    def stderr(self):
        """The standard errors, like `where(model)` (one array, or a tuple of them; same
        shapes), in the values' own units (`inf` for an undetermined value)."""
        return self._like(self._flat_stderr())

    def _flat_stderr(self) -> np.ndarray:
        return np.where(self._params.positive, self.estimate * self._working_stderr, self._working_stderr)

    def _like(self, flat):
        parts = tuple(np.asarray(a) for a in self._params.unflatten(flat))
        return parts[0] if self._params.single else parts

    def interval(self, level: float = 0.95) -> tuple[tuple, tuple]:
        r"""The Wald interval $\hat\theta \pm z\,\mathrm{se}(\theta)$ at confidence `level`,
        in the space of the fit (so a positive value's interval is
        $\exp(\log\hat p \pm z\,\mathrm{se})$: positive and asymmetric). Returns
        `(low, high)`, each like `where(model)` (one array, or a tuple of them)."""
        lo, hi = self._flat_interval(level)
        return self._like(lo), self._like(hi)

    def _flat_interval(self, level):
        z = _z(level)
        lo, hi = self._theta - z * self._working_stderr, self._theta + z * self._working_stderr
        pos = self._params.positive
        with np.errstate(over="ignore"):
            return np.where(pos, np.exp(lo), lo), np.where(pos, np.exp(hi), hi)

    def directions(self) -> tuple[Direction, ...]:
        """The eigen-decomposition of the Fisher information $J^\\top J / s^2$ in the space of
        the fit: every parameter combination with its standard deviation, the best determined
        first and the worst last."""
        values, vectors = self._fisher
        out = []
        for k in np.argsort(-values):
            std = float(values[k] ** -0.5) if values[k] > 0 else float("inf")
            out.append(Direction(std, {name: float(w) for name, w in zip(self.names, vectors[:, k])}))
        return tuple(out)

    def report(self, level: float = 0.95) -> str:
        """A table a person reads: each value with its standard error, relative error and
        `level` interval; the correlations above 0.5; the undetermined and weakly determined
        values with the worst direction; the residual variance; the discretisation check."""
        se = self._flat_stderr()
        lo, hi = self._flat_interval(level)
        width = max(12, max(len(n) for n in self.names) + 2)
        lines = [f"{'parameter':<{width}}{'value':>12}{'stderr':>12}{'rel. err':>10}   {level:.0%} interval"]
        for k, name in enumerate(self.names):
            rel = se[k] / abs(self.estimate[k]) if self.estimate[k] != 0 else float("inf")
            flag = "  undetermined" if name in self.undetermined else ("  weak" if name in self.weak else "")
            lines.append(f"{name:<{width}}{self.estimate[k]:>12.6g}{se[k]:>12.3g}{rel:>10.2%}   "
                         f"[{lo[k]:.6g}, {hi[k]:.6g}]{flag}")
        pairs = [(i, j) for i in range(len(self.names)) for j in range(i) if abs(self.correlation[i, j]) > 0.5]
        if pairs:
            lines.append("correlations above 0.5:")
            lines += [f"  {self.names[i]} ~ {self.names[j]}: {self.correlation[i, j]:+.3f}" for i, j in pairs]
        if self.undetermined or self.weak:
            worst = self.directions()[-1]
            lines.append(_named(self.undetermined, self.weak) + "; the worst determined direction (std "
                         f"{worst.std:.3g}): {_direction_text(worst)}")
        source = "estimated, chi2/(n - P)" if self.sigma2_estimated else "given"
        lines.append(f"n = {self.n} residuals, P = {len(self.names)}, chi2 = {self.chi2:.6g}, s2 = {self.s2:.4g} ({source})")
        if _misfit(self.chi2, self.s2, self.dof, self.sigma2_estimated):
            lines.append(f"chi2 / s2 is {self.chi2 / self.s2 / self.dof:.3g} times its expected n - P: the model does not fit "
                         "as the noise allows (a missing force, a local minimum, or more noise than given)")
        if self.distance > NOT_AT_MINIMUM:
            lines.append(f"not at a minimum: the Gauss-Newton step to it is {self.distance:.3g} standard errors long")
        if self.discretisation_shift is not None:
            worst = int(np.argmax(np.abs(self.discretisation_shift)))
            lines.append(f"discretisation: at half the step the estimate moves by at most "
                         f"{abs(self.discretisation_shift[worst]):.3g} standard errors ({self.names[worst]})"
                         + (" - more than the noise allows; refit with a smaller step or a higher-order solver"
                            if abs(self.discretisation_shift[worst]) > DISCRETISATION_WARN else ""))
        return "\n".join(lines)

    def profile(self, which, level: float = 0.95, *, steps: int = 50) -> Profile:
        r"""The profile-likelihood interval of one value (Venzon & Moolgavkar, *Applied
        Statistics* 1988; Raue et al., *Bioinformatics* 2009): the values $\theta_j$ where
        $\min_{\theta_{-j}} \chi^2 - \chi^2_\text{min}$ reaches $z^2 s^2$, the other values
        refitted (Levenberg–Marquardt, `steps` at most) at each trial $\theta_j$.

        `which` is an index into `names` or a name. The two ends are found by the secant
        method started at the Wald interval's ends, so on a model linear in its parameters
        the profile interval is the Wald interval; each to within `1e-6` of the threshold, or
        to a bracket `1e-5` standard errors wide where the refitted chi2's rounding is larger
        (float32). Returns a [`jaxparticles.Profile`][]
        (`low`, `high` in the value's own units, and the points evaluated)."""
        j = self.names.index(which) if isinstance(which, str) else int(which)
        if not 0 <= j < len(self.names):
            raise ValueError(f"Uncertainty.profile: which must name one of the {len(self.names)} values, got {which!r}")
        if self.names[j] in self.undetermined:
            raise ValueError(f"Uncertainty.profile: {self.names[j]} is undetermined by the data; it has no interval")
        threshold = _z(level) ** 2
        delta = _profiler(self, j, steps)
        centre, se = float(self._theta[j]), float(self._working_stderr[j])
        points = {centre: 0.0}
        ends = []
        for sign in (-1.0, 1.0):
            ends.append(_crossing(lambda t: delta(t) - threshold, centre, centre + sign * np.sqrt(threshold) * se,
                                  points, threshold))
        order = sorted(points)
        values = np.array(order)
        pos = bool(self._params.positive[j])
        to_value = np.exp if pos else (lambda a: a)
        low, high = float(to_value(min(ends))), float(to_value(max(ends)))
        return Profile(low, high, to_value(values), np.array([points[t] for t in order]), threshold)


def uncertainty(residual_fn: Callable, model, where: Callable, *, sigma2=None, positive=True,
                discretisation: bool = True) -> Uncertainty:
    r"""The Gauss–Newton uncertainty of the leaves `where(model)` of a fitted `model`.

    **Arguments:**

    - `residual_fn`: `model -> (n,)`, the residuals the fit minimised (e.g.
        [`jaxparticles.trajectory_residuals`][]).
    - `model`, `where`: the fitted model and its trained leaves, as given to
        [`jaxparticles.fit_least_squares`][].
    - `sigma2`: the residuals' variance $s^2$ if known; default `None`: 1 when the residual
        function was built with a known `sigma` (a
        [`jaxparticles.TrajectoryResiduals`][] with `sigma_known`), else estimated as
        $\chi^2 / (n - P)$.
    - `positive`: the space of the fit, as in `fit_least_squares` (`log` of positive values):
        the Wald intervals and `directions` are in it.
    - `discretisation`: for a [`jaxparticles.TrajectoryResiduals`][] with fixed steps,
        re-evaluate the residuals at half the step and estimate how far the estimate moves
        (one Gauss–Newton step on them, with this Jacobian), reported in standard errors;
        above 0.25 it warns. Default `True`.

    The Jacobian is taken in forward mode (one Jacobian-vector product per value; a
    `TrajectoryResiduals` is simulated with `diffrax.ForwardMode()` for it whatever its
    adjoint), or in reverse mode, one pass per residual, where the function has no forward
    mode. `P` up to 256 values is supported (a dense `(n, P)` Jacobian).

    Warns when a value is undetermined or weakly determined (naming it and the worst
    direction), when the model is not at a minimum (naming the gradient's size), and, with a
    given noise, when $\chi^2/s^2$ exceeds its expected $n - P$ by more than five of its
    standard deviations $\sqrt{2(n - P)}$ (the model does not fit as the noise allows: a
    missing force, a local minimum, or more noise than given; the standard errors are then
    too small).
    """
    params = Parameters(model, where, positive, "uncertainty")
    if params.size > DENSE_MAX:
        raise ValueError(f"uncertainty: {params.size} values, more than {DENSE_MAX} (a dense Jacobian of one forward pass per "
                         "value); take the standard errors of chosen entries matrix-free with jp.standard_errors")
    if sigma2 is not None:
        sigma2 = float(sigma2)
        if not np.isfinite(sigma2) or sigma2 <= 0:
            raise ValueError(f"uncertainty: sigma2 must be finite and > 0, got {sigma2}")
    theta = params.theta
    r, jac, forward = residuals_and_jacobian_at(forward_capable(residual_fn), residual_fn, params.layout, model, theta)
    if not bool(forward):
        warnings.warn("uncertainty: " + REVERSE_WARNING, stacklevel=2)
    r, jac = np.asarray(r, np.float64), np.asarray(jac, np.float64)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(jac))):
        raise ValueError("uncertainty: the residuals or their Jacobian are not finite at the model")
    n, p = jac.shape
    chi2 = float(r @ r)
    dof = n - p
    if sigma2 is None and getattr(residual_fn, "sigma_known", False):
        sigma2, estimated = 1.0, False
    elif sigma2 is None:
        if dof <= 0:
            raise ValueError(f"uncertainty: {n} residuals for {p} values leave no degrees of freedom to estimate s2; "
                             "give sigma2")
        sigma2, estimated = chi2 / dof, True
    else:
        estimated = False

    # SVD of the column-scaled Jacobian: J D^-1 = U S V^T, so (J^T J)^-1 = D^-1 V S^-2 V^T D^-1.
    norms = np.linalg.norm(jac, axis=0)
    rcond = 1e3 * float(np.finfo(np.dtype(params.dtype)).eps)
    seen = norms > rcond * max(norms.max(), np.finfo(float).tiny)
    d = np.where(seen, norms, 1.0)
    u, sv, vt = np.linalg.svd(jac / d, full_matrices=False)
    keep = sv > rcond * sv.max() if sv.size else sv.astype(bool)
    blind = [vt[k] for k in range(p) if not keep[k]]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0) ** 2, 0.0)
    working = sigma2 * (vt.T * inv) @ vt / np.outer(d, d)
    undetermined_mask = ~seen.copy()
    for v in blind:
        undetermined_mask |= np.abs(v) > 0.1
    working_se = np.sqrt(np.clip(np.diag(working), 0.0, None))
    working_se = np.where(undetermined_mask, np.inf, working_se)
    values = np.asarray(params.values(theta), np.float64)
    theta64 = np.asarray(theta, np.float64)
    factor = np.where(params.positive, values, 1.0)
    covariance = working * np.outer(factor, factor)
    sd = np.sqrt(np.clip(np.diag(working), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        correlation = np.where(np.outer(sd, sd) > 0, working / np.outer(sd, sd), 0.0)
    np.fill_diagonal(correlation, 1.0)
    relative = np.where(params.positive, working_se, working_se / np.maximum(np.abs(values), np.finfo(float).tiny))
    names = params.names
    undetermined = tuple(nm for nm, m in zip(names, undetermined_mask) if m)
    weak = tuple(nm for nm, m, rel in zip(names, undetermined_mask, relative) if not m and rel > WEAK)

    # The Fisher information J^T J / s^2 in the working space, eigen-decomposed.
    fisher = (jac.T @ jac) / sigma2
    eigenvalues, eigenvectors = np.linalg.eigh(fisher)
    eigenvalues = np.where(eigenvalues > rcond * max(eigenvalues.max(), 0.0), eigenvalues, 0.0)

    # The distance to the minimum: the Gauss-Newton step from here, in the covariance's metric.
    projected = u[:, keep].T @ r
    distance = float(np.sqrt(projected @ projected / sigma2))
    gradient = 2.0 * jac.T @ r

    shift = None
    if discretisation and isinstance(residual_fn, TrajectoryResiduals) and residual_fn.simulate_kwargs.get("dt") is not None:
        r_fine = np.asarray(residuals_at(residual_fn.refined(2), params.layout, model, theta), np.float64)
        if np.all(np.isfinite(r_fine)):
            # One Gauss-Newton step on the refined residuals, minus the one on these (zero at a minimum).
            step = -(vt.T * np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)) @ (u.T @ (r_fine - r)) / d
            with np.errstate(divide="ignore", invalid="ignore"):
                shift = np.where(np.isfinite(working_se) & (working_se > 0), step / working_se, 0.0)

    result = Uncertainty(names=names, estimate=values, covariance=covariance, working_covariance=working,
                         correlation=correlation, s2=float(sigma2), sigma2_estimated=estimated, chi2=chi2, n=n, dof=dof,
                         undetermined=undetermined, weak=weak, distance=distance, discretisation_shift=shift,
                         _theta=theta64, _working_stderr=working_se, _fisher=(eigenvalues, eigenvectors),
                         _params=params, _residuals=residual_fn)
    if undetermined or weak:
        worst = result.directions()[-1]
        warnings.warn(f"uncertainty: {_named(undetermined, weak)}; the worst determined direction (std {worst.std:.3g}) "
                      f"is {_direction_text(worst)}", stacklevel=2)
    if _misfit(chi2, sigma2, dof, estimated):
        warnings.warn(f"uncertainty: chi2 = {chi2 / sigma2:.4g} with the given noise, {chi2 / sigma2 / dof:.3g} times its "
                      f"expected {dof} (n - P): the model does not fit the data as the noise allows (a missing force, "
                      "a local minimum, or a larger noise than given), and the standard errors are too small", stacklevel=2)
    if distance > NOT_AT_MINIMUM:
        warnings.warn(f"uncertainty: the model is not at a minimum of chi2: the Gauss-Newton step to it is "
                      f"{distance:.3g} standard errors long (|gradient of chi2| = {np.linalg.norm(gradient):.3g}); "
                      "fit further (fit_least_squares) before reading the uncertainty", stacklevel=2)
    if shift is not None and np.max(np.abs(shift)) > DISCRETISATION_WARN:
        worst = int(np.argmax(np.abs(shift)))
        warnings.warn(f"uncertainty: at half the step the estimate of {names[worst]} moves by {abs(shift[worst]):.3g} "
                      "standard errors: discretisation error competes with the noise; refit with a smaller dt or a "
                      "higher-order solver", stacklevel=2)
    return result


def standard_errors(residual_fn: Callable, model, where: Callable, entries, *, sigma2=None, positive=True,
                    rtol: float = 1e-5, max_steps: int = 500) -> tuple[np.ndarray, np.ndarray]:
    r"""Standard errors of chosen entries of many trained values, matrix-free: for each entry
    $j$ the conjugate-gradient solve $(J^\top J)\, x = e_j$ with products
    $J^\top (J v)$ (a Jacobian-vector product in forward mode and a vector-Jacobian product in
    reverse mode, each one pass through the simulation), and $\mathrm{se}_j = \sqrt{s^2 x_j}$.

    For fits of thousands of values (a per-spring stiffness field), where the dense Jacobian of
    [`jaxparticles.uncertainty`][] would take a forward pass per value. `entries` are indices
    into the flattened values (the order of `where(model)`, each leaf in C order); `sigma2` and
    `positive` are those of `uncertainty` ($s^2$ estimated as $\chi^2/(n-P)$ by default, 1 for
    residuals with a known `sigma`). The solves are Jacobi-preconditioned: they run on
    $D^{-1} J^\top J D^{-1}$, $D$ the Jacobian's column norms (one forward-mode tangent per
    value, batched, once per call), so each takes as many products as that scaled matrix's
    conditioning needs, to a relative tolerance `rtol`, at most `max_steps` (an entry whose
    solve did not converge is NaN, with a warning). A [`jaxparticles.TrajectoryResiduals`][]
    needs an adjoint with a reverse mode (the default); its forward products use
    `diffrax.ForwardMode()`.

    Returns `(values, stderr)` for the entries, in the values' own units (the delta method for
    positive ones).
    """
    params = Parameters(model, where, positive, "standard_errors")
    entries = np.atleast_1d(np.asarray(entries))
    if entries.dtype.kind not in "iu" or entries.ndim != 1 or np.any(entries < 0) or np.any(entries >= params.size):
        raise ValueError(f"standard_errors: entries must be indices in 0..{params.size - 1}, got {entries!r}")
    forward, backward = forward_capable(residual_fn), residual_fn
    theta = params.theta
    r = np.asarray(residuals_at(backward, params.layout, model, theta), np.float64)
    if not np.all(np.isfinite(r)):
        raise ValueError("standard_errors: the residuals are not finite at the model")
    n, p = r.shape[0], params.size
    if sigma2 is None:
        sigma2 = 1.0 if getattr(residual_fn, "sigma_known", False) else float(r @ r) / max(n - p, 1)
    solve = _normal_solver(forward, backward, params.layout, rtol, max_steps)
    d = column_norms(forward, params.layout, model, theta)
    values = np.asarray(params.values(theta), np.float64)
    out = []
    for j in entries:
        x, ok = solve(model, theta, d, jnp.zeros(p, theta.dtype).at[int(j)].set(1.0))
        if not bool(ok):
            warnings.warn(f"standard_errors: the conjugate-gradient solve for {params.names[int(j)]} did not converge in "
                          f"{max_steps} steps; its standard error is NaN", stacklevel=2)
        var = float(x[int(j)]) * sigma2 if bool(ok) else float("nan")
        se = np.sqrt(var) if var >= 0 else float("nan")
        out.append(values[int(j)] * se if params.positive[int(j)] else se)
    return values[entries], np.array(out)


@functools.lru_cache(maxsize=8)
def _normal_solver(forward, backward, layout, rtol, max_steps):
    @eqx.filter_jit
    def solve(model, theta, d, unit):
        _, linear, pullback = linearised(forward, backward, layout, model, theta)
        # On the scaled matrix D^-1 J^T J D^-1 (D the column norms: a unit diagonal, which is
        # Jacobi preconditioning), z = (D^-1 J^T J D^-1)^-1 e_j has z_j >= 1 (Cauchy-Schwarz),
        # so lineax's elementwise tolerances atol + rtol |z| mean rtol; x_j = z_j / d_j^2.
        operator = normal_operator(linear, pullback, theta, scale=d)
        sol = lx.linear_solve(operator, unit, lx.CG(rtol=rtol, atol=rtol, max_steps=max_steps), throw=False)
        return sol.value / (d * d), sol.result == lx.RESULTS.successful

    return solve


def _misfit(chi2, s2, dof, estimated) -> bool:
    """With a given noise, whether chi2/s2 exceeds its expected n - P by more than five of its
    standard deviations sqrt(2 (n - P))."""
    return not estimated and dof > 0 and chi2 / s2 > dof + 5.0 * np.sqrt(2.0 * dof)


def _named(undetermined, weak) -> str:
    parts = []
    if undetermined:
        parts.append("the data do not determine " + ", ".join(undetermined))
    if weak:
        parts.append("weakly determined (relative standard error above 100%): " + ", ".join(weak))
    return "; ".join(parts)


def _direction_text(direction: Direction) -> str:
    terms = sorted(direction.weights.items(), key=lambda kv: -abs(kv[1]))
    return " ".join(f"{w:+.2f} {name}" for name, w in terms if abs(w) >= 0.05)


def _z(level) -> float:
    level = float(level)
    if not 0 < level < 1:
        raise ValueError(f"Uncertainty: level must lie in (0, 1), got {level}")
    return NormalDist().inv_cdf(0.5 + level / 2)


def _profiler(unc: Uncertainty, j: int, steps: int) -> Callable:
    """`theta_j -> [min over the others of chi2 - chi2_min] / s2` (working space), the others
    refitted by Levenberg–Marquardt from the estimate, one compiled program for every trial."""
    params = unc._params
    fn = forward_capable(unc._residuals)
    theta = jnp.asarray(unc._theta, params.dtype)
    others = np.array([k for k in range(params.size) if k != j])
    se = np.where(np.isfinite(unc._working_stderr), unc._working_stderr, 1.0)[others]
    scale = jnp.asarray(se, params.dtype)
    tol = 1e-6 if jnp.finfo(params.dtype).bits < 64 else 1e-10
    solver = optx.LevenbergMarquardt(rtol=tol, atol=tol, norm=optx.rms_norm)

    def full(u, tj):
        return theta.at[others].set(theta[others] + u * scale).at[j].set(tj)

    @jax.jit
    def profile(tj):
        residual = lambda u, _: fn(params.to_model(full(u, tj)))
        if others.size == 0:
            r = residual(jnp.zeros(0, params.dtype), None)
        else:
            sol = optx.least_squares(residual, solver, jnp.zeros(others.size, params.dtype), max_steps=steps, throw=False)
            r = residual(sol.value, None)
        return r

    def delta(tj):
        r = np.asarray(profile(jnp.asarray(tj, params.dtype)), np.float64)
        return (float(r @ r) - unc.chi2) / unc.s2

    return delta


def _crossing(g: Callable, centre: float, start: float, points: dict, threshold: float, iterations: int = 30) -> float:
    """The root of `g(t) = delta(t) - threshold` between `centre` (where `g = -threshold`) and
    beyond, on the side of `start`: `start` itself if `g` vanishes there (a linear model's
    Wald end), else regula falsi (Illinois) on a bracket widened from `start` by doublings.
    Records `delta` at every point evaluated in `points`.

    It stops where `|g| <= 1e-6 threshold`, or where the bracket is narrower than `1e-5`
    standard errors (the standard error `|start - centre| / z`, `z = sqrt(threshold)`),
    returning the end of the bracket whose `delta` is nearer the threshold. On a smooth
    profile `delta` is then within about `2e-5 z` of it (its slope is about `2 z` per
    standard error there). In float32 a simulated `delta` carries rounding far above
    `1e-6 threshold`: the bracket's width is what ends the iterations, at a point known to
    `1e-5` of a standard error."""

    def at(t):
        value = g(t)
        points[t] = value + threshold
        return value

    a, ga = centre, -threshold
    b, gb = start, at(start)
    for _ in range(8):  # a profile flatter than the Wald parabola: widen the bracket
        if gb >= 0 or not np.isfinite(gb):
            break
        a, ga = b, gb
        b = centre + 2.0 * (b - centre)
        gb = at(b)
    if not np.isfinite(gb):  # the model fails beyond: bisect towards the finite side
        gb = threshold
    if gb < 0:
        return float("inf") if b > centre else float("-inf")
    side = 0
    xtol = 1e-5 * abs(start - centre) / np.sqrt(threshold)
    for _ in range(iterations):
        if abs(gb) <= 1e-6 * threshold:
            return b
        if abs(b - a) <= xtol:
            break
        c = b - gb * (b - a) / (gb - ga)
        gc = at(c)
        if not np.isfinite(gc):
            gc = threshold
        if gc > 0:
            b, gb = c, gc
            if side == 1:
                ga *= 0.5
            side = 1
        else:
            a, ga = c, gc
            if side == -1:
                gb *= 0.5
            side = -1
        if abs(gc) <= 1e-6 * threshold:
            return c
    # (the bracket's end whose own delta is nearer the threshold; Illinois halves the g it keeps)
    off = lambda t: abs(points[t] - threshold) if np.isfinite(points[t]) else np.inf
    return min((a, b), key=off)
