"""Gradients of trajectories against central finite differences; jit, vmap and grad together."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp
from helpers import central_difference, value_and_derivative

TS = jnp.linspace(0.1, 1.0, 10)


def _loss(stiffness, damping, m, x0, v0, solver):
    # A pinned 4-particle rope with gravity and drag; the loss weighs every saved position.
    pairs = jnp.array([[0, 1], [1, 2], [2, 3], [1, 3]])
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81])), jp.Drag(0.2),
                        jp.Springs(pairs, stiffness, damping, jnp.array([0.3, 0.3, 0.3, 0.6]))])
    p = jp.Particles(x0, v0, m, pinned=[0])
    traj = jp.simulate(system, p, t1=1.0, dt=5e-3, solver=solver, saveat=TS)
    w = jnp.arange(1.0, 1.0 + traj.x.size).reshape(traj.x.shape) / traj.x.size
    return jnp.sum(w * traj.x**2) + 0.1 * jnp.sum(traj.v[-1] ** 2)


def _args():
    x0 = jnp.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.05], [0.9, 0.0]])
    v0 = jnp.array([[0.0, 0.0], [0.0, 0.3], [0.2, 0.0], [0.0, -0.4]])
    return (jnp.array([40.0, 50.0, 60.0, 20.0]), jnp.array(0.7), jnp.array([1.0, 0.5, 0.7, 0.9]), x0, v0)


@pytest.mark.parametrize("solver", [jp.SymplecticEuler(), jp.VelocityVerlet(), diffrax.Tsit5()],
                         ids=["symplectic_euler", "velocity_verlet", "tsit5"])
def test_gradient_matches_finite_differences(x64, solver):
    args = _args()
    both = value_and_derivative(lambda *a: _loss(*a, solver), argnums=tuple(range(5)))
    grads = both(*args)[1]
    # Central differences of a float64 loss L at a step eps carry rounding errors of about
    # 1e-16 |L| / eps: at eps = 1e-6 they reach 2e-8 on the stiffness, above the tolerance
    # below. A step of 1e-4 of each value (at least 1e-4) puts them at 1e-10 or below, with
    # the truncation error (eps^2 f''' / 6) smaller still.
    for wrt, name in enumerate(["stiffness", "damping", "mass", "x0", "v0"]):
        eps = 1e-4 * np.maximum(np.abs(np.asarray(args[wrt])), 1.0)
        fd = central_difference(lambda a: both(*args[:wrt], a, *args[wrt + 1 :])[0], args[wrt], eps=eps)
        assert np.all(np.isfinite(grads[wrt])), name
        np.testing.assert_allclose(grads[wrt], fd, rtol=1e-6, atol=1e-8 * np.max(np.abs(fd)), err_msg=name)


def test_jit_vmap_grad_through_simulate():
    # Float32 (the default): a batch of stiffnesses, each gradient through its own simulation.
    args = _args()
    loss = lambda k: _loss(k * jnp.ones(4), *args[1:], jp.VelocityVerlet())
    ks = jnp.array([30.0, 45.0, 60.0])
    batched = jax.jit(jax.vmap(jax.value_and_grad(loss)))(ks)
    unbatched = value_and_derivative(loss)
    for i, k in enumerate(ks):
        value, grad = unbatched(k)
        np.testing.assert_allclose(batched[0][i], value, rtol=1e-5)
        np.testing.assert_allclose(batched[1][i], grad, rtol=1e-4)
    # and the same derivative by finite differences of the float32 losses, at float32 precision
    fd = (unbatched(ks[1] + 0.5)[0] - unbatched(ks[1] - 0.5)[0]) / 1.0
    np.testing.assert_allclose(batched[1][1], fd, rtol=2e-2)


def test_gradient_wrt_whole_system_pytree(x64):
    # eqx.filter_grad with respect to the System itself: every float leaf gets its derivative.
    p, system = jp.scenes.rope(n=5, stiffness=80.0, damping=0.5, drag=0.1)

    def value(sys):
        return jnp.sum(jp.simulate(sys, p, t1=0.5, dt=5e-3, solver=jp.VelocityVerlet()).x[-1, :, 1])

    both = eqx.filter_jit(eqx.filter_value_and_grad(value))
    loss = lambda sys: both(sys)[0]
    g = both(system)[1]
    for where, step in [(lambda s: s.forces[1].stiffness, 1e-4), (lambda s: s.forces[1].damping, 1e-6),
                        (lambda s: s.forces[2].k, 1e-6), (lambda s: s.forces[0].g, jnp.array([0.0, 1e-5]))]:
        shifted = lambda e: eqx.tree_at(where, system, where(system) + e)
        fd = (loss(shifted(step)) - loss(shifted(-step))) / 2
        np.testing.assert_allclose(jnp.sum(where(g) * step), fd, rtol=1e-6)


@pytest.mark.parametrize("adjoint", ["recursive", "direct", "backsolve", "forward"])
def test_every_adjoint_matches_finite_differences(x64, adjoint):
    # d(loss)/d(stiffness, damping) by each of diffrax's adjoints through simulate.
    p, system = jp.scenes.rope(n=4, stiffness=80.0, damping=0.5, drag=0.1)
    tight = diffrax.PIDController(rtol=1e-10, atol=1e-10)
    adj = {"recursive": diffrax.RecursiveCheckpointAdjoint(), "direct": diffrax.DirectAdjoint(),
           "backsolve": diffrax.BacksolveAdjoint(solver=diffrax.Tsit5(), stepsize_controller=tight),
           "forward": diffrax.ForwardMode()}[adjoint]

    def loss(theta, adj):
        s = eqx.tree_at(lambda s: (s.forces[1].stiffness, s.forces[1].damping), system, (theta[0], theta[1]))
        traj = jp.simulate(s, p, t1=0.5, dt=1e-3, solver=diffrax.Tsit5(), stepsize_controller=tight,
                           adjoint=adj, saveat=jnp.array([0.25, 0.5]))
        return jnp.sum(traj.x[..., 1] ** 2)

    theta = jnp.array([80.0, 0.5])
    both = value_and_derivative(lambda t: loss(t, adj), forward=adjoint == "forward")
    grad = both(theta)[1]
    fd = central_difference(lambda t: both(t)[0], theta, eps=1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_backsolve_with_a_fixed_step_solver_needs_its_own_solver():
    p, system = jp.scenes.rope(n=3)
    with pytest.raises(ValueError, match="BacksolveAdjoint"):
        jp.simulate(system, p, t1=0.1, dt=1e-3, adjoint=diffrax.BacksolveAdjoint())


def test_jitted_gradient_of_a_long_fixed_step_rollout(x64):
    # 9e4 steps: the default step budget must be computed from t1/dt inside jit too, and the
    # jitted gradient must equal finite differences.
    def loss(v):
        p = jp.Particles(jnp.array([[1.0]]), jnp.array([[v]]))
        s = jp.System([jp.Gravity(jnp.array([-9.81])), jp.Springs(jnp.array([[0, 0]]), 0.0)],
                      colliders=[jp.Plane(jnp.zeros(1), jnp.array([1.0]), stiffness=1e4, damping=30.0, damping_width=1e-2)])
        return jp.simulate(s, p, t1=0.9, dt=1e-5, solver=jp.VelocityVerlet()).x[-1, 0, 0]
    g = jax.jit(jax.grad(loss))(0.05)
    fd = (loss(0.05 + 1e-6) - loss(0.05 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_an_overflowing_reverse_gradient_raises_instead_of_returning_nan():
    # A bounded motion whose sensitivities explode: the force sin(1e20 x) stays in [-1, 1] but
    # its derivative is 1e20, so the adjoint overflows float32 within a few steps. (A hanging
    # cloth does the same over seconds: experiments/long_rollout_gradients.py --scene cloth.) The gradient must
    # not come back as a silent NaN; with throw=False it is returned as a value.

    field = jp.ForceField(lambda x, t: jnp.sin(1e20 * x))
    p = jp.Particles(jnp.array([[0.1, 0.2]]))

    def loss(x0, throw=True):
        traj = jp.simulate(jp.System([field]), eqx.tree_at(lambda q: q.x, p, x0), t1=0.01, dt=1e-3, throw=throw)
        return jnp.sum(traj.x[-1])

    assert np.isfinite(float(loss(p.x)))
    with pytest.raises(Exception, match="reverse-mode gradient became non-finite"):
        jax.block_until_ready(jax.jit(jax.grad(loss))(p.x))
    assert not np.all(np.isfinite(jax.jit(jax.grad(lambda x: loss(x, throw=False)))(p.x)))
