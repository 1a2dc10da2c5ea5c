"""Fits that say how sure they are: least squares, the Gauss–Newton covariance, intervals,
profiles and what the data cannot tell, against closed forms, dense Jacobians, finite
differences and scipy on an independent re-implementation of the same discrete model."""

import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize
from statistics import NormalDist

import jaxparticles as jp

# -- a model linear in its parameters: everything has a closed form ------------------------------

X = np.random.default_rng(0).normal(size=(40, 3))
THETA = np.array([1.5, -0.7, 0.3])
Y = X @ THETA + 0.1 * np.random.default_rng(1).normal(size=40)


def _linear(model):
    theta = jnp.concatenate([jnp.atleast_1d(model["a"]), model["b"]])
    return jnp.asarray(X) @ theta - jnp.asarray(Y)


def test_linear_model_estimate_covariance_wald_and_profile_are_the_closed_forms(x64):
    where = lambda m: (m["a"], m["b"])
    start = {"a": jnp.asarray(0.0), "b": jnp.zeros(2)}
    fit = jp.fit_least_squares(_linear, start, where, positive=False, tol=1e-9)
    exact, ssr, *_ = np.linalg.lstsq(X, Y, rcond=None)
    got = np.concatenate([np.atleast_1d(fit.model["a"]), fit.model["b"]])
    np.testing.assert_allclose(got, exact, rtol=1e-9)
    assert fit.converged and fit.losses[0] == pytest.approx(float(Y @ Y)) and fit.losses[-1] == pytest.approx(ssr[0])

    unc = jp.uncertainty(_linear, fit.model, where, positive=False)
    s2 = ssr[0] / (40 - 3)
    np.testing.assert_allclose(unc.covariance, s2 * np.linalg.inv(X.T @ X), rtol=1e-9)
    se = np.sqrt(np.diag(s2 * np.linalg.inv(X.T @ X)))
    np.testing.assert_allclose(np.concatenate([np.ravel(a) for a in unc.stderr]), se, rtol=1e-9)
    assert unc.stderr[0].shape == () and unc.stderr[1].shape == (2,)
    z = NormalDist().inv_cdf(0.975)
    (lo_a, lo_b), (hi_a, hi_b) = unc.interval(0.95)
    np.testing.assert_allclose(np.concatenate([[lo_a], lo_b]), exact - z * se, rtol=1e-9)
    np.testing.assert_allclose(np.concatenate([[hi_a], hi_b]), exact + z * se, rtol=1e-9)
    for j in range(3):  # the profile of a linear model is the Wald parabola: the same interval
        prof = unc.profile(j, 0.95)
        np.testing.assert_allclose([prof.low, prof.high], [exact[j] - z * se[j], exact[j] + z * se[j]], rtol=1e-8)
    # the Fisher information's eigenvectors, best determined first, with their standard deviations
    dirs = unc.directions()
    eig = np.linalg.eigvalsh(X.T @ X / s2)
    np.testing.assert_allclose([d.std for d in dirs], np.sort(eig)[::-1] ** -0.5, rtol=1e-9)
    assert unc.distance < 1e-6 and unc.undetermined == () and "model['a']" in unc.report()


def test_a_float32_profile_ends_within_a_small_fraction_of_a_standard_error_in_few_refits():
    # In float32 the refitted chi2 carries rounding above 1e-6 of the threshold, so its root
    # cannot be resolved that finely: the search ends on the bracket's width (1e-5 standard
    # errors), at the Wald end of this linear model, after a few refits, not its whole budget.
    x, y = jnp.asarray(X, jnp.float32), jnp.asarray(Y, jnp.float32)
    linear = lambda m: x @ jnp.concatenate([jnp.atleast_1d(m["a"]), m["b"]]) - y  # (`_linear` in float32)
    where = lambda m: (m["a"], m["b"])
    fit = jp.fit_least_squares(linear, {"a": jnp.asarray(0.0), "b": jnp.zeros(2)}, where, positive=False)
    unc = jp.uncertainty(linear, fit.model, where, positive=False)
    assert fit.model["b"].dtype == jnp.float32
    exact, ssr, *_ = np.linalg.lstsq(X, Y, rcond=None)
    se = np.sqrt(ssr[0] / (40 - 3) * np.linalg.inv(X.T @ X)[0, 0])
    z = NormalDist().inv_cdf(0.975)
    prof = unc.profile(0, 0.95)
    np.testing.assert_allclose([prof.low, prof.high], [exact[0] - z * se, exact[0] + z * se], atol=1e-4 * se)
    assert len(prof.values) <= 30  # the centre and each side's refits


# -- a simulated pendulum spring: jp against dense jacfwd, finite differences and scipy -----------

DT, T1, SIGMA = 2e-3, 1.0, 2e-3
TS = np.arange(1, 51) * 0.02  # every 10th step
K_TRUE, C_TRUE = 30.0, 0.2


def _pendulum(k, c):
    """A particle of 0.1 kg on a damped spring (rest 0.5 m) from a pinned anchor, under gravity,
    released from a stretched, tilted position."""
    x0 = jnp.array([[0.0, 0.0], [0.4, -0.45]])
    p = jp.Particles(x0, m=jnp.array([1.0, 0.1]), pinned=[0])
    system = jp.System((jp.Gravity(jnp.array([0.0, -9.81])), jp.Springs(jnp.array([[0, 1]]), k, c, 0.5)))
    return p, system


def _observed(seed=0):
    p, system = _pendulum(K_TRUE, C_TRUE)
    clean = jp.simulate(system, p, t1=T1, dt=DT, saveat=jnp.asarray(TS)).x
    noise = SIGMA * jax.random.normal(jax.random.key(seed), clean.shape, clean.dtype)
    return jp.Observations(jnp.asarray(TS), clean + noise, mask=np.array([False, True])), p


WHERE = lambda s: (s.forces[1].stiffness, s.forces[1].damping)


def _numpy_pendulum(k, c, dt=DT):
    """The same discrete model, written independently: symplectic Euler (kick, then drift) of
    f = m g - [k (|l| - r) + c (l_dot . l/|l|)] l/|l| on the free particle."""
    x, v = np.array([0.4, -0.45]), np.zeros(2)
    out, steps = [], int(round(T1 / dt))
    every = int(round(0.02 / dt))
    for n in range(1, steps + 1):
        length = np.linalg.norm(x)
        u = x / length
        f = np.array([0.0, -0.981]) - (k * (length - 0.5) + c * (v @ u)) * u
        v = v + dt * f / 0.1
        x = x + dt * v
        if n % every == 0:
            out.append(x.copy())
    return np.array(out)


@pytest.fixture(scope="module")
def pendulum_fit():
    with jax.enable_x64(True):
        obs, p = _observed()
        residuals = jp.trajectory_residuals(obs, p, sigma=SIGMA, dt=DT)
        _, start = _pendulum(20.0, 0.4)
        fit = jp.fit_least_squares(residuals, start, WHERE)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            unc = jp.uncertainty(residuals, fit.model, WHERE)
        # determined and at its minimum; but symplectic Euler at 2 ms moves the stiffness by more
        # than a quarter of its standard error when the step is halved, and it is said
        assert [str(w.message) for w in caught] == [next(str(w.message) for w in caught if "discretisation" in str(w.message))]
        assert "model.forces[1].stiffness moves by" in str(caught[0].message)
        yield obs, p, residuals, fit, unc


def test_covariance_equals_a_dense_jacfwd_and_finite_differences(pendulum_fit):
    with jax.enable_x64(True):
        obs, p, residuals, fit, unc = pendulum_fit
        theta = jnp.log(jnp.array([fit.model.forces[1].stiffness, fit.model.forces[1].damping]))

        def r(th):
            _, system = _pendulum(jnp.exp(th[0]), jnp.exp(th[1]))
            traj = jp.simulate(system, p, t1=T1, dt=DT, saveat=obs.ts, adjoint=diffrax.ForwardMode())
            return ((traj.x[:, 1] - obs.x[:, 1]) / SIGMA).ravel()

        jac = np.asarray(jax.jacfwd(r)(theta))
        np.testing.assert_allclose(unc.working_covariance, np.linalg.inv(jac.T @ jac), rtol=1e-9)
        h = 1e-5
        fd = np.stack([(np.asarray(r(theta + h * e)) - np.asarray(r(theta - h * e))) / (2 * h) for e in np.eye(2)], 1)
        np.testing.assert_allclose(unc.working_covariance, np.linalg.inv(fd.T @ fd), rtol=1e-6)
        # sigma known: s2 = 1, and the delta method gives the values' own units
        assert not unc.sigma2_estimated and unc.s2 == 1.0
        k, c = np.asarray(fit.model.forces[1].stiffness), np.asarray(fit.model.forces[1].damping)
        np.testing.assert_allclose(unc.covariance, unc.working_covariance * np.outer([k, c], [k, c]), rtol=1e-12)
        lo, hi = unc.interval(0.95)
        z = NormalDist().inv_cdf(0.975)
        np.testing.assert_allclose(lo[0], k * np.exp(-z * np.sqrt(unc.working_covariance[0, 0])), rtol=1e-12)
        assert lo[1] < c < hi[1] and hi[1] - c > c - lo[1]  # log-space: positive and asymmetric


def test_estimates_and_standard_errors_match_scipy_on_a_numpy_reimplementation(pendulum_fit):
    obs, p, residuals, fit, unc = pendulum_fit
    y = np.asarray(obs.x[:, 1], np.float64)
    np.testing.assert_allclose(_numpy_pendulum(K_TRUE, C_TRUE), np.asarray(_observed_clean()), atol=1e-10)

    def r(th):
        return ((_numpy_pendulum(np.exp(th[0]), np.exp(th[1])) - y) / SIGMA).ravel()

    ref = scipy.optimize.least_squares(r, np.log([20.0, 0.4]), method="lm", jac="3-point", xtol=1e-14, ftol=1e-14)
    # the same minimum, to within the fit's stopping tolerance (0.01 standard errors)
    moved = np.log([fit.model.forces[1].stiffness, fit.model.forces[1].damping]) - ref.x
    assert np.all(np.abs(moved) <= 0.01 * np.sqrt(np.diag(unc.working_covariance))), moved
    cov = np.linalg.inv(ref.jac.T @ ref.jac)  # sigma known: s2 = 1
    se_scipy = np.exp(ref.x) * np.sqrt(np.diag(cov))
    np.testing.assert_allclose(np.ravel(unc.stderr), se_scipy, rtol=1e-5)
    # the truth lies within a few standard errors, and the stiffness is far better determined
    assert abs(float(fit.model.forces[1].stiffness) - K_TRUE) < 4 * float(unc.stderr[0])
    assert unc.stderr[0] / K_TRUE < unc.stderr[1] / C_TRUE


def _observed_clean():
    with jax.enable_x64(True):
        p, system = _pendulum(K_TRUE, C_TRUE)
        return jp.simulate(system, p, t1=T1, dt=DT, saveat=jnp.asarray(TS)).x[:, 1]


def test_profile_of_a_weak_damping_is_asymmetric_and_brackets_the_wald_interval(pendulum_fit):
    with jax.enable_x64(True):
        *_, unc = pendulum_fit
        prof = unc.profile("model.forces[1].damping", 0.95)
        (lo, hi) = (unc.interval(0.95)[0][1], unc.interval(0.95)[1][1])
        c = float(unc.estimate[1])
        assert prof.low < c < prof.high and hi - c > c - lo
        # both ends on the threshold: the refitted chi2 rose by z^2 s2 there
        ends = [prof.delta_chi2[np.argmin(np.abs(prof.values - e))] for e in (prof.low, prof.high)]
        np.testing.assert_allclose(ends, prof.threshold, rtol=1e-4)
        # close to the Wald interval for this well-observed window
        np.testing.assert_allclose([prof.low, prof.high], [lo, hi], rtol=0.05)


def test_report_names_every_value_and_the_residual_variance(pendulum_fit):
    *_, fit, unc = pendulum_fit
    text = unc.report()
    for name in ("model.forces[1].stiffness", "model.forces[1].damping", "95% interval", "s2 = 1 (given)",
                 "discretisation"):
        assert name in text


def test_halving_the_step_estimates_the_discretisation_shift(pendulum_fit):
    # The shift the report names against a refit at dt/2, measured in standard errors.
    with jax.enable_x64(True):
        obs, p, residuals, fit, unc = pendulum_fit
        fine = jp.fit_least_squares(residuals.refined(2), fit.model, WHERE)
        moved = (np.log(np.ravel(np.array(WHERE(fine.model)))) - np.log(unc.estimate)) / np.sqrt(np.diag(unc.working_covariance))
        np.testing.assert_allclose(unc.discretisation_shift, moved, rtol=0.05, atol=0.02)


def test_a_spring_that_never_stretches_is_named_undetermined_without_nan(x64):
    # Two springs: one between two pinned particles (at rest for ever), one holding the pendulum.
    x0 = jnp.array([[0.0, 0.0], [0.4, -0.45], [1.0, 0.0], [1.5, 0.0]])
    p = jp.Particles(x0, m=jnp.array([1.0, 0.1, 1.0, 1.0]), pinned=[0, 2, 3])
    system = jp.System((jp.Gravity(jnp.array([0.0, -9.81])), jp.Springs(jnp.array([[0, 1]]), 30.0, 0.2, 0.5),
                        jp.Springs(jnp.array([[2, 3]]), 50.0, 0.1, 0.5)))
    clean = jp.simulate(system, p, t1=0.5, dt=DT, saveat=jnp.asarray(TS[:25])).x
    obs = jp.Observations(jnp.asarray(TS[:25]), clean, mask=np.array([False, True, False, False]))
    residuals = jp.trajectory_residuals(obs, p, dt=DT)
    where = lambda s: (s.forces[1].stiffness, s.forces[2].stiffness)
    with pytest.warns(UserWarning, match=r"do not determine model\.forces\[2\]\.stiffness"):
        unc = jp.uncertainty(residuals, system, where, sigma2=SIGMA**2, discretisation=False)
    assert unc.undetermined == ("model.forces[2].stiffness",)
    assert np.isinf(unc.stderr[1]) and np.isfinite(unc.stderr[0])
    for a in (unc.covariance, unc.correlation, unc.working_covariance):
        assert np.all(np.isfinite(a))
    assert "undetermined" in unc.report()
    assert unc.directions()[-1].std == np.inf and abs(unc.directions()[-1].weights["model.forces[2].stiffness"]) > 0.99


def test_uncertainty_away_from_the_minimum_warns_with_the_gradient(x64):
    obs, p = _observed()
    residuals = jp.trajectory_residuals(obs, p, sigma=SIGMA, dt=DT)
    _, start = _pendulum(25.0, 0.2)
    # off the minimum chi2 is also far above n - P, and that is said too
    with pytest.warns(UserWarning, match=r"not at a minimum.*gradient of chi2"), \
            pytest.warns(UserWarning, match="the model does not fit the data as the noise allows"):
        jp.uncertainty(residuals, start, WHERE, discretisation=False)


def test_coverage_of_the_intervals_over_noise_draws(x64):
    # 200 noise draws fitted at once (a vmapped Levenberg-Marquardt), each with its own
    # jp.uncertainty: the 68% and 95% intervals cover the truth as often as they claim, within
    # three binomial standard errors, and the standard errors match the estimates' spread.
    p, system = _pendulum(K_TRUE, C_TRUE)
    ts = jnp.asarray(TS[::2])
    clean = jp.simulate(system, p, t1=T1, dt=DT, saveat=ts).x[:, 1]
    draws = 200
    noisy = clean + SIGMA * jax.random.normal(jax.random.key(7), (draws, *clean.shape))

    def residual(model):
        sys_, y = model
        traj = jp.simulate(sys_, p, t1=T1, dt=DT, saveat=ts, adjoint=diffrax.ForwardMode())
        return ((traj.x[:, 1] - y) / SIGMA).ravel()

    def estimate(y):
        fn = lambda th, _: residual((eqx.tree_at(WHERE, system, (jnp.exp(th[0]), jnp.exp(th[1]))), y))
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), jnp.log(jnp.array([K_TRUE, C_TRUE])),
                                 max_steps=50, throw=False)
        return sol.value

    theta = np.asarray(jax.jit(jax.vmap(estimate))(noisy))
    where = lambda m: WHERE(m[0])
    inside = {0.68: [], 0.95: []}
    se = []
    for b in range(draws):
        fitted = (eqx.tree_at(WHERE, system, (jnp.exp(theta[b, 0]), jnp.exp(theta[b, 1]))), noisy[b])
        unc = jp.uncertainty(residual, fitted, where, sigma2=1.0)
        se.append(np.sqrt(np.diag(unc.working_covariance)))
        for level in inside:
            lo, hi = unc.interval(level)
            inside[level].append([lo[0] <= K_TRUE <= hi[0], lo[1] <= C_TRUE <= hi[1]])
    for level, hits in inside.items():
        rate = np.mean(hits, axis=0)
        tolerance = 3 * np.sqrt(level * (1 - level) / draws)
        assert np.all(np.abs(rate - level) <= tolerance), (level, rate)
    ratio = np.mean(se, axis=0) / np.std(theta, axis=0, ddof=1)
    assert np.all(np.abs(ratio - 1) < 0.15), ratio  # the spread of 200 draws is known to ~5%


def test_bad_input_names_the_field(x64):
    obs, p = _observed()
    with pytest.raises(ValueError, match="sigma"):
        jp.trajectory_residuals(obs, p, sigma=-1.0, dt=DT)
    with pytest.raises(ValueError, match=r"sigma: expected a scalar or shape"):
        jp.trajectory_residuals(obs, p, sigma=jnp.ones(3), dt=DT)
    residuals = jp.trajectory_residuals(obs, p, sigma=SIGMA, dt=DT)
    _, start = _pendulum(30.0, 0.2)
    unstable = eqx.tree_at(WHERE, start, (jnp.asarray(1e9), jnp.asarray(0.2)))
    with pytest.raises(ValueError, match=r"not finite at the start, at model\.forces\[1\]\.stiffness = 1e\+09"):
        jp.fit_least_squares(residuals, unstable, WHERE)
    with pytest.raises(ValueError, match=r"positive must be a bool"):
        jp.fit_least_squares(residuals, start, WHERE, positive=(True,))
    with pytest.raises(ValueError, match=r"damping must be a finite number > 0"):
        jp.fit_least_squares(residuals, start, WHERE, damping=0.0)
    with pytest.raises(ValueError, match=r"Dogleg takes none"):
        jp.fit_least_squares(residuals, start, WHERE, solver=optx.Dogleg(rtol=1e-8, atol=1e-8), damping=1e-2)


def test_a_solver_tolerance_met_far_from_the_minimum_is_not_convergence(x64):
    # A loose solver tolerance is met after Levenberg-Marquardt's first damped step on a linear
    # model, half way to the minimum: the fit goes on (the Gauss-Newton step left is many
    # standard errors long) to the minimum; stopped there by steps=2, it says it has not
    # converged, and why.
    where = lambda m: (m["a"], m["b"])
    start = {"a": jnp.asarray(0.0), "b": jnp.zeros(2)}
    loose = optx.LevenbergMarquardt(rtol=1e3, atol=1e3)
    exact = np.linalg.lstsq(X, Y, rcond=None)[0]
    values = lambda fit: np.concatenate([np.atleast_1d(fit.model["a"]), fit.model["b"]])
    fit = jp.fit_least_squares(_linear, start, where, positive=False, solver=loose, tol=1e-9)
    assert fit.converged
    np.testing.assert_allclose(values(fit), exact, rtol=1e-8)
    with pytest.warns(UserWarning, match="the solver's tolerance was met, but the Gauss-Newton step"):
        short = jp.fit_least_squares(_linear, start, where, positive=False, solver=loose, steps=2)
    assert not short.converged and "not at a minimum" in short.message
    assert np.max(np.abs(values(short) - exact) / np.abs(exact)) > 0.1


@pytest.fixture(scope="module")
def per_spring_chain():
    """A hanging chain of four springs with one stiffness each (150..300 N/m), observed with
    1 mm noise: the system and its residual function (one, so that its compiled programs serve
    both tests)."""
    with jax.enable_x64(True):
        yield _per_spring_chain()


def _per_spring_chain():
    p, true = jp.scenes.rope(n=5, length=0.8, mass=0.5, stiffness=jnp.array([150.0, 200.0, 250.0, 300.0]), damping=0.2)
    x = p.x.at[1:, 1].set(-0.05 * jnp.arange(1, 5))
    p = jp.Particles(x, p.v, p.m, p.pinned)
    ts = jnp.arange(1, 26) * 0.04
    clean = jp.simulate(true, p, t1=1.0, dt=DT, saveat=ts).x
    obs = jp.Observations(ts, clean + 1e-3 * jax.random.normal(jax.random.key(3), clean.shape), mask=~np.asarray(p.pinned))
    return true, jp.trajectory_residuals(obs, p, sigma=1e-3, dt=DT)


def test_matrix_free_standard_errors_equal_the_dense_ones(x64, per_spring_chain):
    # One stiffness per spring of a 4-spring chain: the CG solves on J^T J (forward and reverse
    # products) give the dense covariance's diagonal.
    true, residuals = per_spring_chain
    where = lambda s: s.forces[1].stiffness
    fit = jp.fit_least_squares(residuals, true, where)
    dense = jp.uncertainty(residuals, fit.model, where, discretisation=False)
    values, se = jp.standard_errors(residuals, fit.model, where, [0, 2, 3], rtol=1e-8)
    np.testing.assert_allclose(values, dense.estimate[[0, 2, 3]], rtol=1e-12)
    np.testing.assert_allclose(se, dense.stderr[[0, 2, 3]], rtol=1e-6)  # one leaf: stderr is one array
    with pytest.raises(ValueError, match="entries must be indices in 0..3"):
        jp.standard_errors(residuals, fit.model, where, [4])


@pytest.mark.parametrize("solver, damping", [(optx.GaussNewton(rtol=1e-12, atol=1e-12), None),
                                             (optx.Dogleg(rtol=1e-12, atol=1e-12), None), (None, 1e-2)],
                         ids=["gauss-newton", "dogleg", "levenberg-marquardt-small-damping"])
def test_other_gauss_newton_solvers_reach_the_linear_minimum(x64, solver, damping):
    where = lambda m: (m["a"], m["b"])
    fit = jp.fit_least_squares(_linear, {"a": jnp.asarray(0.0), "b": jnp.zeros(2)}, where, positive=False,
                               solver=solver, tol=1e-9, damping=damping)
    exact = np.linalg.lstsq(X, Y, rcond=None)[0]
    np.testing.assert_allclose(np.concatenate([np.atleast_1d(fit.model["a"]), fit.model["b"]]), exact, rtol=1e-8)
    assert fit.converged and fit.message == ""


def test_a_fit_out_of_steps_says_so(x64):
    obs, p = _observed()
    residuals = jp.trajectory_residuals(obs, p, sigma=SIGMA, dt=DT)
    _, start = _pendulum(20.0, 0.4)
    with pytest.warns(UserWarning, match="no convergence within steps=2"):
        fit = jp.fit_least_squares(residuals, start, WHERE, steps=2)
    assert not fit.converged and "pass more steps" in fit.message
    # Each step evaluates the residuals and their Jacobian once, the first at the start.
    assert len(fit.losses) == 2 and fit.losses[-1] < fit.losses[0] and fit.evaluations == 2


def test_residuals_count_only_observed_samples_and_concatenate_a_batch():
    p, system = _pendulum(K_TRUE, C_TRUE)
    ts = jnp.asarray(TS[:10])
    traj = jp.simulate(system, p, t1=0.2, dt=DT, saveat=ts)
    mask = np.ones((10, 2), bool)
    mask[:, 0] = False
    mask[3, 1] = False  # a marker lost for one frame
    obs = jp.Observations(ts, traj.x + 0.01, mask=mask)
    r = jp.residuals(traj, obs, sigma=0.005)
    assert r.shape == (9 * 2,)  # nine observed samples of two coordinates
    np.testing.assert_allclose(r, -2.0, rtol=1e-5)
    # sigma per sample (T, N): the lost sample's value is never read
    sigma = np.full((10, 2), 0.005)
    sigma[3, 1] = np.inf
    with pytest.raises(ValueError, match=r"sigma: the noise standard deviation must be finite and > 0"):
        jp.residuals(traj, obs, sigma=sigma)
    # a batch of two trajectories: one vector, the two concatenated
    starts = [p, jp.Particles(p.x, p.v.at[1, 0].set(0.5), p.m, p.pinned)]
    trajs = [jp.simulate(system, q, t1=0.2, dt=DT, saveat=ts) for q in starts]
    batch = jax.vmap(lambda v: jp.simulate(system, jp.Particles(p.x, v, p.m, p.pinned), t1=0.2, dt=DT, saveat=ts))(
        jnp.stack([q.v for q in starts]))
    obs_b = jp.Observations(ts, jnp.stack([t.x for t in trajs]) + 0.01, mask=np.array([False, True]))
    singles = [jp.residuals(t, jp.Observations(ts, t.x + 0.01, mask=np.array([False, True])), sigma=0.005) for t in trajs]
    np.testing.assert_allclose(jp.residuals(batch, obs_b, sigma=0.005), jnp.concatenate(singles), rtol=1e-5)


def test_least_squares_reaches_the_minimum_lbfgs_reaches_on_the_main_jobs_cloth(x64):
    # The main job's problem on a smaller cloth: L-BFGS run to convergence, and the main job's
    # two stages (L-BFGS until its loss settles, then Levenberg-Marquardt), end at one minimum.
    from fit_spring_constants import START_DAMPING, START_STIFFNESS, TRUE_DAMPING, TRUE_STIFFNESS, make_cloth, spring_params

    p, true = make_cloth(8, TRUE_STIFFNESS, TRUE_DAMPING, 1.08)
    _, guess = make_cloth(8, [k * f for k, f in zip(TRUE_STIFFNESS, START_STIFFNESS)],
                          [c * f for c, f in zip(TRUE_DAMPING, START_DAMPING)], 1.08)
    ts = jnp.linspace(0.0, 0.6, 25)[1:]
    clean = jp.simulate(true, p, t1=0.6, dt=1e-3, saveat=ts).x
    noisy = clean + 2e-3 * jax.random.normal(jax.random.key(0), clean.shape)
    observed = jp.Observations(ts, noisy, mask=~np.asarray(p.pinned))
    loss = jp.trajectory_loss(observed, p, dt=1e-3)
    residuals = jp.trajectory_residuals(observed, p, sigma=2e-3, dt=1e-3)
    lbfgs = jp.fit(loss, guess, spring_params, steps=300, rtol=1e-12)
    settled = jp.fit(loss, guess, spring_params, steps=40, rtol=1e-3)
    lm = jp.fit_least_squares(residuals, settled.model, spring_params)
    assert lm.converged
    unc = jp.uncertainty(residuals, lm.model, spring_params, discretisation=False)
    off = (np.array([float(a) for a in spring_params(lbfgs.model)]) - unc.estimate) / np.ravel(unc.stderr)
    assert np.all(np.abs(off) < 0.05), off
    assert len(lm.losses) + len(settled.losses) < len(lbfgs.losses)


def test_matrix_free_fit_reaches_the_dense_fits_minimum(x64, per_spring_chain):
    # A per-spring stiffness field fitted without forming the Jacobian (CG on J^T J + lambda I)
    # ends where the dense Levenberg-Marquardt does, within the fits' tolerance.
    true, residuals = per_spring_chain
    where = lambda s: s.forces[1].stiffness
    start = eqx.tree_at(where, true, jnp.full(4, 220.0))
    dense = jp.fit_least_squares(residuals, start, where)
    free = jp.fit_least_squares(residuals, start, where, jacobian="matrix-free")
    assert dense.converged and free.converged
    unc = jp.uncertainty(residuals, dense.model, where, discretisation=False)
    off = (np.log(free.model.forces[1].stiffness) - np.log(dense.model.forces[1].stiffness)) / np.sqrt(np.diag(unc.working_covariance))
    assert np.all(np.abs(off) < 0.03), off
    with pytest.raises(ValueError, match="its own Levenberg-Marquardt"):
        jp.fit_least_squares(residuals, start, where, jacobian="matrix-free", solver=optx.GaussNewton(1e-6, 1e-6))


def test_a_noise_smaller_than_the_datas_is_flagged_by_chi2(x64):
    # Residuals divided by a third of the data's noise: chi2 is about 9 (n - P); said, with why.
    obs, p = _observed()
    residuals = jp.trajectory_residuals(obs, p, sigma=SIGMA / 3, dt=DT)
    _, start = _pendulum(K_TRUE, C_TRUE)
    fit = jp.fit_least_squares(residuals, start, WHERE)
    with pytest.warns(UserWarning, match=r"times its expected 98 \(n - P\): the model does not fit"):
        unc = jp.uncertainty(residuals, fit.model, WHERE, discretisation=False)
    assert 6 < unc.chi2 / unc.dof < 12 and "does not fit" in unc.report()


def test_a_residual_function_without_forward_mode_gets_reverse_jacobians(pendulum_fit):
    # jp.simulate's default adjoint is reverse-only: a residual function of one's own that uses
    # it is fitted and measured with reverse-mode Jacobians (one pass per residual), said in a
    # warning, to the same numbers as the forward-mode TrajectoryResiduals.
    with jax.enable_x64(True):
        obs, p, residuals, fit, unc = pendulum_fit
        plain = lambda s: jp.residuals(jp.simulate(s, p, t1=T1, dt=DT, saveat=obs.ts, throw=False), obs, sigma=SIGMA)
        with pytest.warns(UserWarning, match="no forward mode"):
            refit = jp.fit_least_squares(plain, fit.model, WHERE)
        with pytest.warns(UserWarning, match="no forward mode"):
            again = jp.uncertainty(plain, refit.model, WHERE, sigma2=1.0)
        np.testing.assert_allclose(again.working_covariance, unc.working_covariance, rtol=1e-6)
        assert refit.converged
