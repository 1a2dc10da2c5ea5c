"""Bad input raises ValueError naming the field; coincident particles stay finite."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

X2 = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])


@pytest.mark.parametrize("kwargs, field", [
    (dict(x=jnp.zeros(3)), "Particles.x"),
    (dict(x=jnp.zeros((3, 4))), "Particles.x"),
    (dict(x=X2, v=jnp.zeros((2, 2))), "Particles.v"),
    (dict(x=X2, m=jnp.array([1.0, 0.0, 1.0])), "Particles.m"),
    (dict(x=X2, m=jnp.array([1.0, -2.0, 1.0])), "Particles.m"),
    (dict(x=X2, m=jnp.ones(4)), "Particles.m"),
    (dict(x=X2.at[1, 0].set(jnp.nan)), "Particles.x"),
    (dict(x=X2, v=jnp.full((3, 2), jnp.inf)), "Particles.v"),
    (dict(x=X2, m=jnp.array([1.0, jnp.nan, 1.0])), "Particles.m"),
    (dict(x=X2, pinned=[3]), "Particles.pinned"),
    (dict(x=X2, pinned=[-1]), "Particles.pinned"),
    (dict(x=X2, pinned=jnp.array([True, False])), "Particles.pinned"),
])
def test_bad_particles(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        jp.Particles(**kwargs)


@pytest.mark.parametrize("make, field", [
    (lambda: jp.Springs(jnp.array([0, 1]), 1.0), "Springs.pairs"),
    (lambda: jp.Springs(jnp.array([[0, -1]]), 1.0), "Springs.pairs"),
    (lambda: jp.Springs(jnp.array([[0.5, 1.0]]), 1.0), "Springs.pairs"),
    (lambda: jp.Springs(jnp.array([[0, 1]]), -1.0), "Springs.stiffness"),
    (lambda: jp.Springs(jnp.array([[0, 1]]), jnp.nan), "Springs.stiffness"),
    (lambda: jp.Springs(jnp.array([[0, 1], [1, 2]]), jnp.ones(3)), "Springs.stiffness"),
    (lambda: jp.Springs(jnp.array([[0, 1]]), 1.0, damping=-0.1), "Springs.damping"),
    (lambda: jp.Springs(jnp.array([[0, 1]]), 1.0, rest_length=-1.0), "Springs.rest_length"),
    (lambda: jp.Gravity(jnp.zeros((2, 2))), "Gravity.g"),
    (lambda: jp.Gravity(jnp.array([0.0, jnp.inf])), "Gravity.g"),
    (lambda: jp.Drag(-1.0), "Drag.k"),
    (lambda: jp.Drag(jnp.ones((2, 2))), "Drag.k"),
    (lambda: jp.Constraint(jp.Coincidence(), jnp.array([[-1, 0]]), 1.0), "Constraint.indices"),
    (lambda: jp.Constraint(jp.Coincidence(), jnp.array([0, 1]), -3.0), "Constraint.stiffness"),
    (lambda: jp.Constraint(jp.Coincidence(), jnp.array([[0, 1], [1, 2]]), jnp.ones(3)), "Constraint.stiffness"),
    (lambda: jp.Distance(-1.0), "Distance.r"),
    (lambda: jp.ForceField(3.0), "ForceField.fn"),
    (lambda: jp.Potential(None), "Potential.fn"),
    (lambda: jp.System([jp.Drag(1.0), "gravity"]), r"System.forces\[1\]"),
])
def test_bad_forces(make, field):
    with pytest.raises(ValueError, match=field.replace("Springs.", r"Springs\.")):
        make()


@pytest.mark.parametrize("force, field", [
    (jp.Springs(jnp.array([[0, 3]]), 1.0), "Springs.pairs"),
    (jp.Constraint(jp.Coincidence(), jnp.array([0, 5]), 1.0), "Constraint.indices"),
    (jp.Gravity(jnp.array([0.0, 0.0, -9.81])), "Gravity.g"),
    (jp.Drag(jnp.ones(4)), "Drag.k"),
])
def test_force_incompatible_with_particles(force, field):
    # Index ranges and dimensions are checked against the particles the force acts on (JAX
    # would otherwise clamp index 3 to 2 and silently act on the wrong particle).
    p = jp.Particles(X2)
    system = jp.System([force])
    with pytest.raises(ValueError, match=field):
        system.force(p)
    with pytest.raises(ValueError, match=field):
        jp.simulate(system, p, t1=0.1, dt=0.01)


def test_traced_out_of_range_index_fails_at_run_time():
    p = jp.Particles(X2)
    run = jax.jit(lambda pairs: jp.simulate(jp.System([jp.Springs(pairs, 1.0)]), p, t1=0.1, dt=0.01).x)
    run(jnp.array([[0, 2]]))  # in range: fine
    with pytest.raises(Exception, match="Springs.pairs"):
        jax.block_until_ready(run(jnp.array([[0, 3]])))


def test_bad_simulate_arguments():
    p = jp.Particles(X2)
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81]))])
    with pytest.raises(ValueError, match="dt"):
        jp.simulate(system, p, t1=1.0)
    with pytest.raises(ValueError, match="dt"):
        jp.simulate(system, p, t1=1.0, dt=-0.1)
    with pytest.raises(ValueError, match="t1"):
        jp.simulate(system, p, t1=0.0, dt=0.1)
    with pytest.raises(ValueError, match="saveat"):
        jp.simulate(system, p, t1=1.0, dt=0.1, saveat=jnp.array([0.5, 2.0]))
    with pytest.raises(ValueError, match="saveat"):
        jp.simulate(system, p, t1=1.0, dt=0.1, saveat=jnp.array([0.5, 0.2]))
    with pytest.raises(ValueError, match="solver"):
        jp.simulate(system, p, t1=1.0, dt=0.1, solver="tsit5")
    with pytest.raises(ValueError, match="particles"):
        jp.simulate(system, X2, t1=1.0, dt=0.1)


def test_semi_implicit_euler_is_refused_with_velocity_dependent_forces():
    p = jp.Particles(X2)
    for force in [jp.Drag(0.1), jp.Springs(jnp.array([[0, 1]]), 1.0, 0.5, 1.0)]:
        with pytest.raises(ValueError, match="SymplecticEuler"):
            jp.simulate(jp.System([jp.Gravity(jnp.array([0.0, -9.81])), force]), p, t1=1.0, dt=0.01,
                        solver=diffrax.SemiImplicitEuler())


def test_semi_implicit_euler_is_accepted_without_velocity_forces(x64):
    # With position-only forces diffrax's split solver is exact to its own definition:
    # x_{n+1} = x_n + h v_n, v_{n+1} = v_n + h a(x_{n+1}), here with a(x) = g - 4x (m = 1).
    x0, v0 = np.asarray(X2), np.array([[0.0, 1.0], [0.5, 0.0], [0.0, 0.0]])
    g = np.array([0.0, -9.81])
    system = jp.System([jp.Gravity(g), jp.Potential(lambda x, t: 2.0 * jnp.sum(x**2))])
    traj = jp.simulate(system, jp.Particles(x0, v0), t1=1.0, dt=0.01, solver=diffrax.SemiImplicitEuler())
    x, v = x0.copy(), v0.copy()
    for _ in range(100):
        x = x + 0.01 * v
        v = v + 0.01 * (g - 4.0 * x)
    np.testing.assert_allclose(traj.x[-1], x, rtol=1e-10)
    np.testing.assert_allclose(traj.v[-1], v, rtol=1e-10)


def test_failed_solves_raise_helpful_errors():
    p = jp.Particles(X2)
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81]))])
    with pytest.raises(Exception, match="max_steps"):
        jp.simulate(system, p, t1=1.0, dt=0.01, max_steps=10)
    stiff = jp.System([jp.Springs(jnp.array([[0, 1], [1, 2]]), 1e6, 0.0, 0.5)])
    with pytest.raises(Exception, match="non-finite"):
        jp.simulate(stiff, p, t1=1.0, dt=0.01)
    # errors as values: throw=False reports the failure instead
    traj = jp.simulate(system, p, t1=1.0, dt=0.01, max_steps=10, throw=False)
    assert traj.result == diffrax.RESULTS.max_steps_reached


def test_coincident_particles_give_finite_forces_and_gradients():
    # Two particles at the same point joined by a spring of rest length 0.5 and a zero-length
    # spring, plus a distance constraint: the direction is undefined, every value must be finite.
    x = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    v = jnp.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    system = jp.System([jp.Springs(jnp.array([[0, 1], [0, 1], [1, 2]]), 10.0, 1.0, jnp.array([0.5, 0.0, 1.0])),
                        jp.Constraint(jp.Distance(0.3), jnp.array([0, 1]), 5.0, 0.5)])
    p = jp.Particles(x, v)
    assert np.all(np.isfinite(system.force(p)))
    assert np.isfinite(system.potential_energy(p))

    def loss(x, k):
        s = jp.System([jp.Springs(jnp.array([[0, 1], [0, 1], [1, 2]]), k, 1.0, jnp.array([0.5, 0.0, 1.0])),
                       jp.Constraint(jp.Distance(0.3), jnp.array([0, 1]), 5.0, 0.5)])
        return jnp.sum(jp.simulate(s, jp.Particles(x, v), t1=0.2, dt=1e-3).x[-1] ** 2) + jnp.sum(s.force(jp.Particles(x, v)))

    gx, gk = jax.jit(jax.grad(loss, argnums=(0, 1)))(x, 10.0)
    assert np.all(np.isfinite(gx)) and np.isfinite(gk)
    # the force's own Jacobian at the coincident point
    jac = jax.jit(jax.jacfwd(lambda x: system.force(jp.Particles(x, v))))(x)
    assert np.all(np.isfinite(jac))
    # and a zero-length spring is the linear spring f = -k l away from coincidence
    q = jp.Particles(jnp.array([[0.0, 0.0], [0.3, -0.4]]))
    f = jp.System([jp.Springs(jnp.array([[0, 1]]), 10.0)]).force(q)
    np.testing.assert_allclose(f[0], -10.0 * (q.x[0] - q.x[1]), rtol=1e-6)


def test_validation_runs_inside_jit():
    # Inside jax.jit even constants are tracers once converted; checks read the raw input.
    @jax.jit
    def build(k):
        return jp.System([jp.Springs(jnp.array([[0, 1]]), -1.0)]).force(jp.Particles(X2))
    with pytest.raises(ValueError, match="Springs.stiffness"):
        build(1.0)

    @jax.jit
    def out_of_range(k):
        return jp.System([jp.Springs([[0, 3]], k)]).force(jp.Particles(X2))
    with pytest.raises(ValueError, match="Springs.pairs"):
        out_of_range(1.0)


def test_failures_are_raised_under_jitted_derivatives():
    # XLA would remove an unused forward check under jit(grad); the failure must still raise,
    # never return a silent, meaningless gradient.
    p, system = jp.scenes.rope(n=4)

    def loss(k, **kw):
        s = eqx.tree_at(lambda s: s.forces[1].stiffness, system, k)
        return jnp.sum(jp.simulate(s, p, t1=1.0, dt=1e-3, max_steps=100, **kw).x)

    for f in (jax.jit(jax.grad(loss)), jax.jit(jax.jacfwd(lambda k: loss(k, adjoint=diffrax.ForwardMode())))):
        with pytest.raises(Exception, match="step budget"):
            jax.block_until_ready(f(100.0))
