"""Every way of simulating reports a failure the same way: it raises under `jit`, under
`jit(grad)`, under `jit(jacfwd)` and under `vmap`, or, with `throw=False`, comes back as a value.
Never a silent NaN or a meaningless gradient."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

G = jnp.array([0.0, -9.81])
X = jnp.array([[0.0, 0.5], [0.02, 0.52], [0.0, 0.54]])  # three particles, all within 0.05 m

# How each path is chosen: the contact model, or neighbour lists rebuilt between chunks.
PATHS = {
    "soft": dict(),
    "hard": dict(contact=jp.HardContact()),
    "exact": dict(contact=jp.ExactImpacts(max_impacts=8), solver=jp.SymplecticEuler(),
                  stepsize_controller=diffrax.ConstantStepSize()),
    "rebuild": dict(rebuild_every=10),
}


def _system(k, capacity=None):
    """Gravity, springs of stiffness `k` (built from the traced parameter), a ground plane and,
    with a `capacity`, soft spheres on a neighbour list of that many pairs."""
    forces = [jp.Gravity(G), jp.Springs(jnp.array([[0, 1], [1, 2]]), k, 0.1, 0.03)]
    if capacity is not None:
        nl = jp.neighbor_list(X, 0.1, skin=0.1, capacity=capacity, lower=[-1.0, -1.0], upper=[1.0, 1.0])
        forces.append(jp.SoftSpheres(nl, 0.01, 100.0))
    return jp.System(forces, colliders=[jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=1e3)])


# Each failure: the parameter k, the simulate arguments that make it fail, and the message.
FAILURES = {
    "step budget": (50.0, dict(t1=0.1, dt=1e-3, max_steps=5), "step budget"),
    "non-finite state": (1e7, dict(t1=0.5, dt=1e-2), "non-finite"),
    "overflowed neighbour list": (50.0, dict(t1=0.1, dt=1e-3, capacity=1), "contact pairs may have been lost"),
}


def _case(path, failure):
    k, kwargs, message = FAILURES[failure]
    kwargs = dict(kwargs)
    capacity = kwargs.pop("capacity", 16 if path == "rebuild" else None)
    kwargs = dict(PATHS[path], **kwargs)
    if path == "exact" and failure == "step budget":
        # Exact impacts' own budget: more impacts than max_impacts (three particles falling
        # 0.5 m each reach the ground at about 0.32 s: three impacts against a budget of two).
        kwargs.update(contact=jp.ExactImpacts(max_impacts=2), t1=0.5, dt=1e-3)
        kwargs.pop("max_steps")
        message = "max_impacts"
    if path == "exact" and failure == "non-finite state":
        # Events see the blow-up first: the root find of an impact time on an exploding state
        # fails (diffrax's nonlinear_max_steps_reached), or the state becomes non-finite.
        message = "non-finite|root finder .*did not converge|root finder diverged"

    def run(k, **extra):
        return jp.simulate(_system(k, capacity), jp.Particles(X), **kwargs, **extra)

    return k, run, message


# Fixed chunks of `rebuild_every` steps cannot exhaust a step budget: `max_steps` with
# `rebuild_every` is a ValueError at set-up (test_bad_choices_... below), not a run-time failure.
CASES = [(p, f) for p in PATHS for f in FAILURES if (p, f) != ("rebuild", "step budget")]
# Every failure goes through the one check (`jaxparticles._failure.checked`), so each path is
# tried under every transformation for one failure, and under jit for the others (each of which
# also comes back as a value with throw=False, below).
EVERY_MODE = {("soft", "step budget"), ("hard", "non-finite state"), ("exact", "step budget"),
              ("rebuild", "overflowed neighbour list")}


@pytest.mark.parametrize("path, failure", CASES)
def test_failure_raises_under_jit_grad_jacfwd_and_vmap(path, failure):
    k, run, message = _case(path, failure)
    loss = lambda k, **kw: jnp.sum(run(k, **kw).x[-1])
    calls = {
        "jit": jax.jit(lambda k: run(k).x),
        "jit(grad)": jax.jit(jax.grad(loss)),
        "jit(jacfwd)": jax.jit(jax.jacfwd(lambda k: loss(k, adjoint=diffrax.ForwardMode()))),
        "vmap": jax.vmap(lambda k: run(k).x),
    }
    if (path, failure) not in EVERY_MODE:
        calls = {"jit": calls["jit"]}
    for name, call in calls.items():
        arg = jnp.array([k, k]) if name == "vmap" else jnp.asarray(k)
        with pytest.raises(Exception, match=message):
            jax.block_until_ready(call(arg))


@pytest.mark.parametrize("path, failure", CASES)
def test_failure_is_a_value_with_throw_false(path, failure):
    k, run, _ = _case(path, failure)
    traj = jax.jit(lambda k: run(k, throw=False))(jnp.asarray(k))
    assert not bool(traj.succeeded)
    if failure == "overflowed neighbour list":
        assert bool(traj.lost_pairs)
    elif failure == "non-finite state" and path == "exact":
        assert any(traj.result == getattr(diffrax.RESULTS, name)
                   for name in ("nonfinite", "nonlinear_max_steps_reached", "nonlinear_divergence"))
    elif failure == "non-finite state":
        assert traj.result == diffrax.RESULTS.nonfinite
        assert not np.all(np.isfinite(traj.x))
    else:
        assert traj.result == diffrax.RESULTS.max_steps_reached


@pytest.mark.parametrize("path", PATHS)
def test_every_path_succeeds_and_agrees_where_nothing_touches(path):
    # The same free fall (no contact, a fixed list that stays valid) on every path: the
    # closed form x(t) = x0 + g t^2 / 2, and a successful result.
    p = jp.Particles(X + jnp.array([0.0, 5.0]))
    nl = jp.neighbor_list(p.x, 0.1, skin=0.4, lower=[-1.0, 4.0], upper=[1.0, 6.0])
    system = jp.System([jp.Gravity(G), jp.SoftSpheres(nl, 0.001, 1.0)], colliders=[jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]))])
    traj = jp.simulate(system, p, t1=0.2, dt=1e-3, saveat=jnp.array([0.1, 0.2]), **{**PATHS[path], "solver": None} if path == "exact" else PATHS[path])
    assert bool(traj.succeeded) and traj.x.shape == (2, 3, 2)
    tol = 1e-2 if path != "exact" else 1e-5  # first-order steps against an adaptive Tsit5
    np.testing.assert_allclose(traj.x[:, :, 1], p.x[None, :, 1] + 0.5 * G[1] * np.array([0.1, 0.2])[:, None] ** 2, atol=tol)
    assert int(traj.num_steps) >= 1 if path == "exact" else int(traj.num_steps) == 200


def test_bad_choices_of_contact_model_and_rebuilding_raise_value_errors_naming_them():
    p = jp.Particles(X)
    system = _system(50.0)
    with_lists = _system(50.0, capacity=16)
    cases = [
        (lambda: jp.ExactImpacts(max_impacts=0), "ExactImpacts.max_impacts"),
        (lambda: jp.HardContact(distance_tol=-1.0), "HardContact.distance_tol"),
        (lambda: jp.simulate(system, p, t1=0.1, dt=1e-3, contact="hard"), "contact"),
        (lambda: jp.simulate(system, p, t1=0.1, dt=1e-3, contact=jp.HardContact(), solver=jp.VelocityVerlet()), "solver"),
        (lambda: jp.simulate(jp.System([jp.Gravity(G)]), p, t1=0.1, dt=1e-3, contact=jp.ExactImpacts()), "ExactImpacts"),
        (lambda: jp.simulate(system, p, t1=0.1, dt=1e-3, rebuild_every=10), "rebuild_every"),
        (lambda: jp.simulate(with_lists, p, t1=0.1, dt=1e-3, rebuild_every=30), "rebuild_every"),
        (lambda: jp.simulate(with_lists, p, t1=0.1, dt=1e-3, rebuild_every=0), "rebuild_every"),
        (lambda: jp.simulate(with_lists, p, t1=0.1, dt=1e-3, rebuild_every=10, contact=jp.ExactImpacts()), "rebuild_every"),
        (lambda: jp.simulate(with_lists, p, t1=0.1, dt=1e-3, rebuild_every=10, max_steps=5), "max_steps"),
        (lambda: jp.simulate(system, p, t1=0.1, dt=1e-3, contact=jp.ExactImpacts(), saveat=diffrax.SaveAt(steps=True)), "saveat"),
        (lambda: jp.simulate(system, p, t1=0.1, dt=1e-3, max_steps=0), "max_steps"),
        (lambda: jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stifness=1.0), "stifness"),
    ]
    for build, field in cases:
        with pytest.raises(ValueError, match=field):
            build()


def test_an_implicit_step_whose_matrix_is_not_finite_fails_and_says_why():
    # U = sum |x_i|^1.5 over the coordinates: its force is finite everywhere (0 at the origin),
    # its Hessian 0.75 |x|^-1/2 is not (inf * 0 = NaN in its products at the origin). With a
    # particle starting there, the first implicit step's matrix and right-hand side are not
    # finite: the conjugate gradients stop at their start, and the step fails with a message
    # naming the cause, never a step of zero velocity change reported as a success (the other
    # particle, under gravity and a finite force, would not move either).
    system = jp.System([jp.Gravity(G), jp.Potential(lambda x, t: jnp.sum(jnp.abs(x) ** 1.5))])
    p = jp.Particles(jnp.array([[0.0, 0.0], [0.3, 0.2]]))
    assert bool(jnp.all(jnp.isfinite(system.force(p))))
    traj = jp.simulate(system, p, t1=0.1, dt=0.05, solver=jp.ImplicitEuler(), throw=False)
    assert not bool(traj.succeeded)
    assert traj.result == diffrax.RESULTS.breakdown
    assert "NaN or inf in that matrix" in traj.message
