r"""Levenberg–Marquardt without forming the Jacobian, for fits of many parameters.

Each step solves $(J^\top J + \lambda I)\,\delta = -J^\top r$ by conjugate gradients, each
product $J^\top (J v)$ one linearised forward-mode pass (`jax.linearize`, once per step) and one
reverse pass (`jax.vjp`, once per step) through the simulation; nothing of size `n × P` is
stored. $\lambda$ follows Nielsen's rule (*Damping parameter in Marquardt's method*, IMM
report, 1999): after an accepted step with gain ratio $\rho$ it is multiplied by
$\max(1/3, 1 - (2\rho - 1)^3)$, after a rejected one by $\nu$, which doubles. The working
parameters are $\log$ of positive values, so the damping $\lambda I$ is relative to each value's
size.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from ._parameters import place, residuals_at


class MatrixFree:
    """The compiled pieces of a matrix-free fit, for one residual function pair and layout:
    `step(model, theta, lam) -> (r, delta, predicted, converged_cg)` and
    `residuals(model, theta)`."""

    def __init__(self, forward, backward, layout, cg_rtol, cg_steps):
        self.forward, self.backward, self.layout = forward, backward, layout
        self.cg_rtol, self.cg_steps = cg_rtol, cg_steps
        self.residuals = lambda model, th: residuals_at(backward, layout, model, th)
        self.step = eqx.filter_jit(self._step)
        self.scale = eqx.filter_jit(self._scale)

    def _scale(self, model, theta, key):
        """An estimate of the mean diagonal of J^T J (Hutchinson: E|J z|^2 / P for Rademacher
        z, eight probes), the scale of the first damping."""
        f = lambda th: self.forward(place(self.layout, model, th))
        probes = jax.random.rademacher(key, (8, theta.shape[0]), theta.dtype)
        columns = jax.lax.map(lambda z: jax.jvp(f, (theta,), (z,))[1], probes)
        return jnp.mean(jnp.sum(columns**2, axis=1)) / theta.shape[0]

    def _step(self, model, theta, lam, diag):
        r, linear, pullback = linearised(self.forward, self.backward, self.layout, model, theta)
        gradient = pullback(r)[0]
        # lineax's tolerances are elementwise, atol + rtol |y|: atol is rtol times the size the
        # solution has, |g| / (lambda + the diagonal's scale) as a rough guess.
        size = jnp.sqrt(jnp.mean(gradient**2)) / (lam + diag)
        solver = lx.CG(rtol=self.cg_rtol, atol=self.cg_rtol * size, max_steps=self.cg_steps)
        sol = lx.linear_solve(normal_operator(linear, pullback, theta, shift=lam), -gradient, solver, throw=False)
        delta = sol.value
        j_delta = linear(delta)
        predicted = -2.0 * jnp.dot(gradient, delta) - jnp.dot(j_delta, j_delta)  # chi2 decrease of the linear model
        decrement = jnp.dot(j_delta, j_delta)
        return r, delta, predicted, decrement, sol.result == lx.RESULTS.successful


def linearised(forward, backward, layout, model, theta):
    """The residuals at `theta`, their linearisation `v -> J v` (forward mode, `forward`) and
    the pullback `u -> (J^T u,)` (reverse mode, `backward`): each product then costs one
    linear pass, not a fresh simulation."""
    r, linear = jax.linearize(lambda th: forward(place(layout, model, th)), theta)
    _, pullback = jax.vjp(lambda th: backward(place(layout, model, th)), theta)
    return r, linear, pullback


def normal_operator(linear, pullback, theta, *, shift=0.0, scale=1.0) -> lx.AbstractLinearOperator:
    """`v -> D^-1 J^T J D^-1 v + shift v` with `D = diag(scale)`, positive semidefinite, for
    conjugate gradients."""
    return lx.FunctionLinearOperator(lambda v: pullback(linear(v / scale))[0] / scale + shift * v,
                                     jax.ShapeDtypeStruct(theta.shape, theta.dtype), lx.positive_semidefinite_tag)


@eqx.filter_jit
def column_norms(forward, layout, model, theta, batch: int = 16):
    """The Jacobian's column norms $|J e_j|$ `(P,)`, one forward-mode tangent per parameter,
    `batch` at a time; a column that is zero (a value the residuals do not see) gets 1."""
    f = lambda th: forward(place(layout, model, th))
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    squares = jax.lax.map(lambda e: jnp.sum(jax.jvp(f, (theta,), (e,))[1] ** 2), basis,
                          batch_size=min(batch, theta.shape[0]))
    norms = jnp.sqrt(squares)
    return jnp.where(jnp.isfinite(norms) & (norms > 0), norms, 1.0)


@functools.lru_cache(maxsize=8)
def matrix_free(forward, backward, layout, cg_rtol=1e-3, cg_steps=100) -> MatrixFree:
    return MatrixFree(forward, backward, layout, cg_rtol, cg_steps)


def run(programs: MatrixFree, model, theta0, steps, tol, dof, known, on_step, damping=1e-3):
    """The Levenberg–Marquardt loop. `on_step(k, theta, chi2)` after each step. Returns
    `(theta, losses, history, converged, evaluations, nonfinite_at)`; the first damping is
    `damping` times the mean diagonal of J^T J."""
    theta = theta0
    r = np.asarray(programs.residuals(model, theta))
    chi2 = float(np.sum(r.astype(np.float64) ** 2))
    mean_diag = float(programs.scale(model, theta, jax.random.key(0)))
    lam, nu = damping * max(mean_diag, np.finfo(np.float32).tiny), 2.0
    losses, history = [chi2], [np.asarray(theta)]
    converged, evaluations, nonfinite_at = False, 1, None
    for k in range(1, steps):
        _, delta, predicted, decrement, _ = programs.step(model, theta, jnp.asarray(lam, theta.dtype),
                                                          jnp.asarray(mean_diag, theta.dtype))
        trial = theta + delta
        r_new = np.asarray(programs.residuals(model, trial))
        evaluations += 1
        new = float(np.sum(r_new.astype(np.float64) ** 2)) if np.all(np.isfinite(r_new)) else np.inf
        if not np.isfinite(new) and nonfinite_at is None:
            nonfinite_at = (k, np.asarray(trial))
        rho = (chi2 - new) / float(predicted) if float(predicted) > 0 else -1.0
        s2 = 1.0 if known else chi2 / dof
        if rho > 1e-3:
            theta, chi2 = trial, new
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            # Near the minimum (a small damping), the step is the Gauss-Newton one: stop when
            # it is within `tol` standard errors.
            if float(decrement) <= tol**2 * s2 and lam <= 1e-2 * mean_diag:
                converged = True
        else:
            lam *= nu
            nu *= 2.0
        losses.append(chi2)
        history.append(np.asarray(theta))
        on_step(k, theta, chi2)
        if converged:
            break
    return theta, losses, history, converged, evaluations, nonfinite_at
