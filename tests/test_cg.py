"""The implicit steps' conjugate gradients (`jaxparticles._cg.ConjugateGradient`) against dense
solves, closed-form derivatives and lineax's own conjugate gradients."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

from jaxparticles._cg import ConjugateGradient

PSD = (lx.symmetric_tag, lx.positive_semidefinite_tag)


def _spd(n, seed, condition=1e4):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = (Q * np.geomspace(1.0, condition, n)) @ Q.T
    return 0.5 * (A + A.T), rng.normal(size=n)


def _jacobi(A):
    return lx.TaggedLinearOperator(lx.DiagonalLinearOperator(1 / jnp.diag(A)), PSD)


def test_solves_like_a_dense_solve_and_stops_where_lineax_cg_stops(x64):
    # A 60 x 60 symmetric positive definite system of condition number 1e4, Jacobi-preconditioned:
    # the solution equals numpy's to the tolerance's accuracy, and the iterations (with the true
    # residual recomputed every 10 steps) stop at the same step as lineax.CG's on the system
    # scaled to a largest right-hand side entry of 1, which uses the same stopping test and the
    # same recomputation inside one loop.
    # (A power of two apart, the two scalings round alike.)
    A, b = map(jnp.asarray, _spd(60, 0))
    b = b / jnp.max(jnp.abs(b))
    operator = lx.MatrixLinearOperator(A, PSD)
    options = {"preconditioner": _jacobi(A)}
    tol = dict(rtol=1e-12, atol=1e-12, norm=optx.rms_norm, max_steps=1000)
    ours = lx.linear_solve(operator, 4.0 * b, ConjugateGradient(**tol), options=options)
    theirs = lx.linear_solve(operator, b, lx.CG(**tol), options=options)
    exact = np.linalg.solve(A, 4.0 * b)
    np.testing.assert_allclose(ours.value, exact, rtol=1e-8, atol=1e-8 * np.abs(exact).max())
    assert ours.result == lx.RESULTS.successful
    assert 10 < int(ours.stats["num_steps"]) == int(theirs.stats["num_steps"])
    np.testing.assert_allclose(ours.value, 4.0 * theirs.value, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_tolerances_are_relative_to_the_right_hand_side(dtype, request):
    # A⁻¹(s b) = s A⁻¹ b in the same number of steps, for scales s far below and above `atol`:
    # the stopping test is on the system scaled to a largest right-hand side entry of 1, so a
    # tiny right-hand side (a derivative rule's cotangent) is solved as accurately as any
    # other. (Powers of two, so that the scaled systems round alike and the steps are equal.)
    if dtype == "float64":
        request.getfixturevalue("x64")
    A, b = _spd(40, 5, condition=1e3)
    A, b = jnp.asarray(A, dtype), jnp.asarray(b, dtype)
    solver = ConjugateGradient(rtol=1e-4, atol=1e-4, norm=optx.rms_norm, max_steps=500)
    operator = lx.MatrixLinearOperator(A, PSD)
    solve = jax.jit(lambda b: lx.linear_solve(operator, b, solver, options={"preconditioner": _jacobi(A)}))
    one = solve(b)
    exact = np.linalg.solve(np.asarray(A, np.float64), np.asarray(b, np.float64))
    assert np.abs(np.asarray(one.value) - exact).max() < 1e-2 * np.abs(exact).max()
    for s in (2.0**-80, 2.0**-40, 2.0**40):
        scaled = solve(jnp.asarray(s, dtype) * b)
        assert scaled.result == lx.RESULTS.successful
        assert int(scaled.stats["num_steps"]) == int(one.stats["num_steps"]) > 5
        np.testing.assert_array_equal(np.asarray(scaled.value) / s, one.value)


def test_derivatives_of_the_solution_are_the_implicit_ones_in_both_modes(x64):
    # x(θ) = A(θ)⁻¹ b(θ) with A = A0 + θ A1, b = b0 + θ b1: dx/dθ = A⁻¹ (b1 - A1 x), by
    # jax.grad (through the transposed solve) and jax.jvp (through the tangent solve), under vmap.
    # (The preconditioner carries no derivative: it changes the iterations, not the solution.)
    A0, b0 = _spd(30, 1)
    A1, b1 = _spd(30, 2, condition=10.0)
    A0, b0, A1, b1 = map(jnp.asarray, (A0, b0, A1, b1))
    solver = ConjugateGradient(rtol=1e-11, atol=1e-11, norm=optx.rms_norm, max_steps=1000)
    w = jnp.asarray(np.random.default_rng(3).normal(size=30))

    def x_of(theta):
        A = A0 + theta * A1
        return lx.linear_solve(lx.MatrixLinearOperator(A, PSD), b0 + theta * b1, solver,
                               options={"preconditioner": _jacobi(jax.lax.stop_gradient(A))}).value

    thetas = jnp.array([0.0, 0.3, 1.0])
    grads = jax.jit(jax.vmap(jax.grad(lambda t: jnp.dot(w, x_of(t)))))(thetas)
    tangents = jax.jit(jax.vmap(lambda t: jax.jvp(x_of, (t,), (1.0,))[1]))(thetas)
    for theta, g, tangent in zip(thetas, grads, tangents):
        A = np.asarray(A0 + theta * A1)
        x = np.linalg.solve(A, np.asarray(b0 + theta * b1))
        dx = np.linalg.solve(A, np.asarray(b1) - np.asarray(A1) @ x)
        np.testing.assert_allclose(tangent, dx, rtol=1e-7, atol=1e-9 * np.abs(dx).max())
        np.testing.assert_allclose(g, np.dot(w, dx), rtol=1e-7)


def test_a_zero_right_hand_side_gives_zero_at_once():
    A, _ = map(jnp.asarray, _spd(10, 5))
    solver = ConjugateGradient(rtol=1e-6, atol=1e-6, norm=optx.rms_norm, max_steps=5)
    sol = lx.linear_solve(lx.MatrixLinearOperator(A, PSD), jnp.zeros(10), solver, options={"preconditioner": _jacobi(A)})
    assert sol.result == lx.RESULTS.successful and int(sol.stats["num_steps"]) == 0
    assert bool(jnp.all(sol.value == 0))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_breakdown_test_does_not_depend_on_the_preconditioners_scale(dtype, request):
    # Preconditioned CG's iterates do not depend on a scaling c of the preconditioner (z, p and
    # alpha p are c z, c p and the same step), so neither may its breakdown test: an SPD system
    # is solved alike with c in 1e-8 .. 1e8, and an indefinite one breaks down for every c.
    if dtype == "float64":
        request.getfixturevalue("x64")
    A, b = (jnp.asarray(a, dtype) for a in _spd(40, 5, condition=1e2))
    solver = ConjugateGradient(rtol=1e-5, atol=1e-5, norm=optx.rms_norm, max_steps=200)
    solve = jax.jit(lambda A, b, c: lx.linear_solve(
        lx.MatrixLinearOperator(A, PSD), b, solver, throw=False,
        options={"preconditioner": lx.TaggedLinearOperator(lx.DiagonalLinearOperator(c / jnp.diag(A)), PSD)}))
    exact = np.linalg.solve(np.asarray(A, np.float64), np.asarray(b, np.float64))
    steps = set()
    for c in (1e-8, 1.0, 1e8):
        sol = solve(A, b, jnp.asarray(c, dtype))
        assert sol.result == lx.RESULTS.successful, c
        np.testing.assert_allclose(sol.value, exact, rtol=0, atol=1e-3 * np.abs(exact).max())
        steps.add(int(sol.stats["num_steps"]))
        bad = solve(A - 2 * jnp.max(jnp.linalg.eigvalsh(A)) * jnp.eye(40, dtype=A.dtype), b, jnp.asarray(c, dtype))
        assert bad.result == lx.RESULTS.breakdown, c
    assert max(steps) - min(steps) <= 1


@pytest.mark.parametrize("case", ["indefinite", "out of steps", "singular preconditioner", "nan in the matrix",
                                  "nan in the right-hand side", "nan in the preconditioner"])
def test_a_failed_solve_is_reported_never_returned_as_converged(case):
    # An operator tagged positive semi-definite that is not (p·Ap < 0 on its first direction)
    # breaks down, as does a preconditioner that is zero on the residual; a well-posed system
    # given too few steps runs out of them; a NaN in the matrix, the right-hand side or the
    # preconditioner is non-finite input (it stops the iterations at their start: not a
    # converged zero). All come back as failures with finite values, never as a successful solve.
    A, b = map(jnp.asarray, _spd(40, 4))
    if case.startswith("nan"):
        options, max_steps, expected = {"preconditioner": _jacobi(A)}, 100, lx.RESULTS.nonfinite_input
        if case == "nan in the matrix":
            A = A.at[3, 5].set(jnp.nan).at[5, 3].set(jnp.nan)
        elif case == "nan in the right-hand side":
            b = b.at[7].set(jnp.nan)
        else:
            options = {"preconditioner": _jacobi(A.at[7, 7].set(jnp.nan))}
    elif case == "indefinite":
        A = A - 2 * jnp.max(jnp.linalg.eigvalsh(A)) * jnp.eye(40)
        options, max_steps, expected = {}, 100, lx.RESULTS.breakdown
    elif case == "singular preconditioner":  # zero on half the residual: r·Pr = 0 with r != 0
        b = b.at[:20].set(0.0)
        zero_half = lx.TaggedLinearOperator(lx.DiagonalLinearOperator((jnp.arange(40) < 20).astype(A.dtype)), PSD)
        options, max_steps, expected = {"preconditioner": zero_half}, 100, lx.RESULTS.breakdown
    else:
        options, max_steps, expected = {"preconditioner": _jacobi(A)}, 3, lx.RESULTS.max_steps_reached
    solver = ConjugateGradient(rtol=1e-6, atol=1e-6, norm=optx.rms_norm, max_steps=max_steps)
    sol = jax.jit(lambda A, b: lx.linear_solve(lx.MatrixLinearOperator(A, PSD), b, solver, options=options,
                                               throw=False))(A, b)
    assert sol.result == expected
    assert bool(jnp.all(jnp.isfinite(sol.value)))
    with pytest.raises(Exception, match="breakdown|maximum number of solver steps|non-finite"):
        jax.block_until_ready(lx.linear_solve(lx.MatrixLinearOperator(A, PSD), b, solver, options=options))


def test_a_solve_at_the_rounding_floor_succeeds_with_the_backward_error_of_its_precision():
    # A backward-Euler step's matrix M + h² K for a chain of 200 unit masses and stiff springs
    # (h² k / m = 1e6, condition number 4e6), in float32, with a smooth right-hand side (a
    # cotangent of a loss of the positions): the solution is large on the soft modes, so a
    # residual computed in float32 carries errors of about eps |A| |y|, above rtol |b|. Without
    # the operator's norm the iterations stagnate there and the solve runs out of steps; with
    # it the solve stops there, successfully, and its answer solves a system within a small
    # multiple of eps of (A, b): the normwise backward error ||b - A y|| / (||A|| ||y|| + ||b||),
    # in float64.
    n = 200
    laplacian = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    laplacian[0, 0] = laplacian[-1, -1] = 1
    A64 = np.eye(n) + 1e6 * laplacian
    b64 = np.cos(np.pi * np.arange(n) / n) + 0.1 * np.random.default_rng(0).normal(size=n)
    A, b = jnp.asarray(A64, jnp.float32), jnp.asarray(b64, jnp.float32)
    operator = lx.MatrixLinearOperator(A, PSD)
    solver = ConjugateGradient(rtol=3.5e-4, atol=3.5e-4, norm=optx.rms_norm, max_steps=3000)
    floor = {"preconditioner": _jacobi(A), "operator_norm": jnp.max(jnp.diag(A))}
    solve = jax.jit(lambda b, options: lx.linear_solve(operator, b, solver, options=options, throw=False))
    stuck = solve(b, {"preconditioner": _jacobi(A)})
    assert stuck.result == lx.RESULTS.max_steps_reached
    floored = solve(b, floor)
    assert floored.result == lx.RESULTS.successful
    y = np.asarray(floored.value, np.float64)
    backward_error = np.linalg.norm(b64 - A64 @ y) / (np.linalg.norm(A64, 2) * np.linalg.norm(y) + np.linalg.norm(b64))
    assert backward_error < solver.rounding * float(np.finfo(np.float32).eps)
    # The transposed solve of a reverse pass gets the same floor (without it, it would raise):
    # grad of b · A(θ)⁻¹ b with A(θ) = θ A at θ = 1 is -λ · A y with λ = A⁻ᵀ b, the same system
    # as y's, so -y · A y. At the floor that is known only as well as the forward solve's
    # residual allows: -y · A y and -b · y, the same gradient from y (b = A y exactly), differ
    # by it. The reverse pass's gradient lies within twice that spread.
    value = lambda theta: jnp.dot(b, lx.linear_solve(lx.MatrixLinearOperator(theta * A, PSD), b, solver,
                                                     options=floor).value)
    spread = abs(b64 @ y - y @ A64 @ y)
    assert 0 < spread < 1e-3 * abs(y @ A64 @ y)
    assert abs(float(jax.jit(jax.grad(value))(jnp.float32(1.0))) + y @ A64 @ y) < 2 * spread


def test_a_guess_near_the_solution_takes_fewer_steps_to_the_same_solution(x64):
    # The `y0` option: from a guess that solves a right-hand side 1e-3 away (as the reverse
    # pass's warm starts do: the next step's λ) the iterations stop at the same tolerance in
    # fewer steps, at the same solution; from the exact solution, in one (the
    # stopping test also asks for a last update within the tolerance); a guess
    # worse than zero (a residual larger than the right-hand side) is ignored: the steps from
    # zero, to the same solution.
    A, b = map(jnp.asarray, _spd(60, 2, condition=1e3))
    operator = lx.MatrixLinearOperator(A, PSD)
    solver = ConjugateGradient(rtol=1e-10, atol=1e-10, norm=optx.rms_norm, max_steps=1000)
    solve = jax.jit(lambda guess: lx.linear_solve(operator, b, solver,
                                                  options={"preconditioner": _jacobi(A), "y0": guess}))
    cold = lx.linear_solve(operator, b, solver, options={"preconditioner": _jacobi(A)})
    exact = np.linalg.solve(A, b)
    near = np.linalg.solve(A, b + 1e-3 * np.abs(b).max() * np.random.default_rng(0).normal(size=b.shape))
    warm, at_solution, worse = solve(jnp.asarray(near)), solve(jnp.asarray(exact)), solve(jnp.asarray(-50 * exact))
    for sol in (cold, warm, at_solution, worse):
        assert sol.result == lx.RESULTS.successful
        np.testing.assert_allclose(sol.value, exact, rtol=1e-7, atol=1e-7 * np.abs(exact).max())
    steps = {name: int(sol.stats["num_steps"]) for name, sol in
             (("cold", cold), ("warm", warm), ("exact", at_solution), ("worse", worse))}
    assert steps["exact"] == 1 and 1 < steps["warm"] < steps["cold"] == steps["worse"], steps
