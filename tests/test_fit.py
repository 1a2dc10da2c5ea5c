"""Fitting helpers: recover known parameters; only the chosen leaves change; batched losses."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxparticles as jp

TS = np.linspace(0.02, 1.0, 50)


def _rope_fit(observed, p, true, steps=30):
    where = lambda s: (s.forces[1].stiffness, s.forces[1].damping, s.forces[2].k)
    start = eqx.tree_at(where, true, (jnp.array(150.0), jnp.array(1.2), jnp.array(0.05)))
    ts = jnp.asarray(TS)
    loss = lambda s: jp.squared_error(jp.simulate(s, p, t1=1.0, dt=2e-3, saveat=ts).x, observed)
    return jp.fit(loss, start, where, steps=steps), start, loss


def test_recovers_stiffness_damping_and_drag_from_noiseless_data(x64):
    p, true = jp.scenes.rope(n=6, stiffness=300.0, damping=0.5, drag=0.2)
    observed = jp.simulate(true, p, t1=1.0, dt=2e-3, saveat=jnp.asarray(TS)).x
    result, start, loss = _rope_fit(observed, p, true)
    fitted = result.model
    np.testing.assert_allclose([fitted.forces[1].stiffness, fitted.forces[1].damping, fitted.forces[2].k],
                               [300.0, 0.5, 0.2], rtol=1e-3)
    assert result.losses[-1] < 1e-3 * result.losses[0]
    # the start, every step's iterate, and the returned model's loss last
    k = len(result.losses)
    assert 3 <= k <= 31 and result.history.forces[1].stiffness.shape == (k,)
    np.testing.assert_allclose(result.losses[-1], loss(fitted), rtol=1e-10, atol=1e-25)
    np.testing.assert_allclose(result.losses[0], loss(start), rtol=1e-10)
    assert result.converged == (k < 31) and result.evaluations >= k - 1
    # Only the chosen leaves changed: the pairs, rest lengths and gravity are the start's.
    np.testing.assert_array_equal(fitted.forces[1].pairs, start.forces[1].pairs)
    np.testing.assert_array_equal(fitted.forces[1].rest_length, start.forces[1].rest_length)
    np.testing.assert_array_equal(fitted.forces[0].g, start.forces[0].g)
    # and the history starts at the initial guess
    np.testing.assert_allclose(result.history.forces[1].stiffness[0], 150.0)


def test_noisy_observations_give_a_bounded_error(x64):
    # 1 mm Gaussian noise on 50 snapshots of 5 free particles: stiffness within 1%, drag within 5%.
    p, true = jp.scenes.rope(n=6, stiffness=300.0, damping=0.5, drag=0.2)
    clean = jp.simulate(true, p, t1=1.0, dt=2e-3, saveat=jnp.asarray(TS)).x
    noisy = clean + 1e-3 * jax.random.normal(jax.random.key(0), clean.shape)
    fitted = _rope_fit(noisy, p, true)[0].model
    np.testing.assert_allclose(fitted.forces[1].stiffness, 300.0, rtol=1e-2)
    np.testing.assert_allclose(fitted.forces[2].k, 0.2, rtol=5e-2)


def test_recovers_mass_and_gravity(x64):
    # Masses of a two-body spring (stiffness known) and gravity of a projectile with known drag,
    # training leaves of a (system, particles) model.
    ts = jnp.linspace(0.05, 1.0, 20)
    pairs = jnp.array([[0, 1]])
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81])), jp.Drag(0.3), jp.Springs(pairs, 40.0, 0.2, 0.5)])
    true_p = jp.Particles(jnp.array([[0.0, 0.0], [0.7, 0.1]]), jnp.array([[0.0, 1.0], [0.5, 0.0]]), jnp.array([0.8, 1.7]))
    observed = jp.simulate(system, true_p, t1=1.0, dt=1e-3, saveat=ts, solver=jp.VelocityVerlet()).x
    where = lambda model: (model[0].forces[0].g, model[1].m)
    start = (eqx.tree_at(lambda s: s.forces[0].g, system, jnp.array([0.0, -5.0])),
             jp.Particles(true_p.x, true_p.v, jnp.array([1.0, 1.0])))
    loss = lambda model: jp.squared_error(
        jp.simulate(model[0], model[1], t1=1.0, dt=1e-3, saveat=ts, solver=jp.VelocityVerlet()).x, observed)
    # g has a negative component, so this fit trains the raw values (positive=False)
    result = jp.fit(loss, start, where, optimizer=optax.lbfgs(), steps=40, positive=False)
    np.testing.assert_allclose(result.model[1].m, [0.8, 1.7], rtol=1e-3)
    np.testing.assert_allclose(result.model[0].forces[0].g, [0.0, -9.81], rtol=1e-3, atol=1e-6)


def test_batched_loss_is_the_mean_of_per_trajectory_losses():
    p, system = jp.scenes.rope(n=4)
    v0s = jnp.stack([p.v.at[-1, 1].set(s) for s in (-1.0, 0.0, 2.0)])
    ts = jnp.linspace(0.1, 0.5, 5)
    observed = jnp.zeros((5,) + p.x.shape)

    def one(v0):
        traj = jp.simulate(system, jp.Particles(p.x, v0, p.m, p.pinned), t1=0.5, dt=1e-3, saveat=ts)
        return jp.squared_error(traj.x, observed, mask=~p.pinned)

    batched = jnp.mean(jax.vmap(one)(v0s))
    np.testing.assert_allclose(batched, np.mean([one(v) for v in v0s]), rtol=1e-6)
    # the mask leaves the pinned particle out: the mean is over the 3 free particles only
    traj = jp.simulate(system, jp.Particles(p.x, v0s[0], p.m, p.pinned), t1=0.5, dt=1e-3, saveat=ts)
    np.testing.assert_allclose(one(v0s[0]), np.mean(np.sum(np.asarray(traj.x[:, 1:]) ** 2, -1)), rtol=1e-6)


@jax.custom_jvp
def _edge(theta):
    """Zero, with an infinite derivative beyond 3: a loss that stays finite while its gradient
    blows up, as a trajectory on the edge of instability does."""
    return 0.0 * theta


@_edge.defjvp
def _edge_jvp(primals, tangents):
    (theta,), (dtheta,) = primals, tangents
    return 0.0 * theta, jnp.where(theta > 3.0, jnp.inf, 0.0) * dtheta


def test_line_search_treats_non_finite_losses_and_gradients_as_outside_the_domain():
    # (θ - 10)² on the domain θ <= 3, beyond which either the loss is NaN or only its gradient
    # is infinite: L-BFGS, extrapolating towards 10, must stop at the edge θ = 3 (loss 49) with
    # finite iterates and a loss that never increases.
    for loss in (lambda th: jnp.where(th[0] > 3.0, jnp.nan, (th[0] - 10.0) ** 2),
                 lambda th: (th[0] - 10.0) ** 2 + _edge(th[0])):
        result = jp.fit(loss, jnp.array([0.0]), lambda m: m, steps=8, positive=False)
        losses = np.asarray(result.losses)
        assert np.all(np.isfinite(losses)) and np.all(np.diff(losses) <= 0)
        np.testing.assert_allclose(result.model, [3.0], atol=1e-5)
        np.testing.assert_allclose(losses[-1], 49.0, rtol=1e-5)


def _rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def test_lbfgs_steps_meet_the_strong_wolfe_conditions_with_one_evaluation_site(x64):
    # Rosenbrock's function in 6 dimensions (minimum 0 at (1, ..., 1); Nocedal & Wright's test
    # function) from (-1.2, 1, -1.2, ...) by jp.LBFGS steps. Every step p either meets both strong
    # Wolfe conditions (Nocedal & Wright eq. 3.7), sufficient decrease f(x + p) <= f(x) + c1 ∇f(x)·p
    # (or Hager & Zhang's approximate form near the minimum, f(x + p) <= f(x) + ε|f(x)|) and small
    # curvature |∇f(x + p)·p| <= c2 |∇f(x)·p|, or stays where it is. The evaluations a
    # step reports are the loss's calls (counted by a callback in it). The step program holds one
    # call of the loss; optax.lbfgs's update holds two (both branches of its zoom line search's
    # conditional), and a fit's step with it a third (the first step's evaluation).
    calls = []

    def loss(x):
        jax.debug.callback(lambda: calls.append(1))
        return _rosenbrock(x)

    opt = jp.LBFGS()
    step = jax.jit(lambda x, state: opt.step(jax.value_and_grad(loss), x, state))
    x = jnp.tile(jnp.array([-1.2, 1.0]), 3)
    state = opt.init(x)
    jaxpr = str(jax.make_jaxpr(step)(x, state))
    optax_jaxpr = str(jax.make_jaxpr(lambda x: optax.lbfgs().update(
        x, optax.lbfgs().init(x), x, value=jnp.inf, grad=x, value_fn=loss))(x))
    assert jaxpr.count("debug_callback[") == 1 and optax_jaxpr.count("debug_callback[") == 2
    evaluations = 0
    for k in range(200):
        g0 = state.grad
        new, state, f0, count = step(x, state)
        evaluations += int(count)
        jax.block_until_ready(new)
        if k == 0:
            g0 = jax.grad(_rosenbrock)(x)
        p = new - x
        f1, g1 = float(state.value), state.grad
        if np.any(np.asarray(p) != 0):
            assert f1 <= float(f0) + max(opt.slope_rtol * float(g0 @ p), opt.approx_rtol * abs(float(f0)))
            assert abs(float(g1 @ p)) <= opt.curv_rtol * abs(float(g0 @ p))
        x = new
        if f1 < 1e-20:
            break
    assert len(calls) == evaluations
    np.testing.assert_allclose(np.asarray(x), np.ones(6), atol=1e-9)


def test_lbfgs_options_out_of_range_are_value_errors():
    for kwargs, match in (({"memory_size": 0}, "memory_size must be a positive integer"),
                          ({"max_linesearch_steps": 2.5}, "max_linesearch_steps must be a positive integer"),
                          ({"slope_rtol": 0.9, "curv_rtol": 0.5}, "need 0 < slope_rtol < curv_rtol < 1"),
                          ({"approx_rtol": -1e-6}, r"approx_rtol must be a number in \[0, 1\)")):
        with pytest.raises(ValueError, match=match):
            jp.LBFGS(**kwargs)


def test_training_an_integer_leaf_is_a_value_error_saying_so():
    # The springs' pair indices are integers: no gradient reaches them, no optimiser steps them.
    p, system = jp.scenes.rope(n=4)
    with pytest.raises(ValueError, match=r"model.forces\[1\].pairs of dtype int32; integer .* cannot be trained"):
        jp.fit(lambda s: jnp.sum(s.force(p) ** 2), system, lambda s: s.forces[1].pairs, steps=1)


def test_a_refit_with_the_same_loss_reuses_the_compiled_step_and_its_result():
    # The step is compiled once per loss function, optimizer and model structure, the start an
    # argument: a second fit from another start traces the loss no more, and a fit from the
    # same start repeats the first exactly. Quadratic: L-BFGS reaches the minimum (3, -1).
    traces = []

    def loss(m):
        traces.append(1)
        return (m["a"] - 3.0) ** 2 + 10.0 * (m["b"] + 1.0) ** 2

    where = lambda m: (m["a"], m["b"])
    first = jp.fit(loss, {"a": jnp.asarray(0.5), "b": jnp.asarray(0.0)}, where, steps=20, positive=False)
    count = len(traces)
    second = jp.fit(loss, {"a": jnp.asarray(-2.0), "b": jnp.asarray(4.0)}, where, steps=20, positive=False)
    again = jp.fit(loss, {"a": jnp.asarray(0.5), "b": jnp.asarray(0.0)}, where, steps=20, positive=False)
    assert count > 0 and len(traces) == count
    for r in (first, second):
        np.testing.assert_allclose([float(r.model["a"]), float(r.model["b"])], [3.0, -1.0], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(again.losses), np.asarray(first.losses))
