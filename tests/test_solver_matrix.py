"""Every solver with every driver option of `jp.simulate`: each combination either gives the
same motion as the run without the option, where the option should change nothing, or is
refused at set-up with a `ValueError` saying what is unsupported and why. Never a silently
dropped force, constraint or impulse.

The scene (float32, 2-d): four soft spheres (radius 5 cm, 10³ N/m) of 0.1 kg on a neighbour list
that holds every pair (so a rebuilt list holds the same pairs), under gravity, thrown down onto a
floor, two of them joined by a rigid rod (`jp.HardConstraint`) that the spheres' overlap pushes
against. One program per solver runs it to a traced end time for a traced sphere stiffness (the
baseline every option is compared with); each option adds one program.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

X0 = jnp.array([[0.0, 0.07], [0.08, 0.1], [0.16, 0.07], [0.3, 0.2]])
V0 = jnp.array([[0.3, -1.0], [0.3, -1.0], [-0.3, -1.0], [0.0, 0.0]])  # the rod's ends together: ċ = 0
ROD = float(np.linalg.norm(np.asarray(X0[0] - X0[1])))
DT, T1, STEPS = 1e-3, 0.05, 50
P = jp.Particles(X0, V0, m=0.1)
LIST = jp.neighbor_list(X0, 0.1, skin=1.0)  # every pair of the four, however they move here


def scene(k=1e3, rod=True, floor_contact=None):
    floor = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=1e3, damping=1.0, restitution=0.5)
    constraints = [jp.HardConstraint(jp.Distance(ROD), [0, 1])] if rod else []
    return jp.System([jp.Gravity(jnp.array([0.0, -9.81])), jp.SoftSpheres(LIST, 0.05, k)], colliders=[floor],
                     constraints=constraints)


SOLVERS = {
    "symplectic-euler": jp.SymplecticEuler(),
    "velocity-verlet": jp.VelocityVerlet(),
    "hard-contact-euler": jp.HardContactEuler(),
    "implicit-euler": jp.ImplicitEuler(),
    "implicit-midpoint": jp.ImplicitMidpoint(),
    "projected": jp.ProjectedSolver(jp.SymplecticEuler()),
    "tsit5-fixed": diffrax.Tsit5(),
}
IDS = list(SOLVERS)


def _run(solver, k, t1, **kwargs):
    return jp.simulate(scene(k), P, t1, DT, solver=solver, max_steps=STEPS + 1, **kwargs)


# The baseline: one compiled program per solver for every end time and stiffness (traced).
_baseline = {name: jax.jit(lambda k, t1, s=s: _run(s, k, t1).x[-1]) for name, s in SOLVERS.items()}


def _final(name, k=1e3, t1=T1):
    return np.asarray(_baseline[name](jnp.asarray(k, jnp.float32), jnp.asarray(t1, jnp.float32)))


def _rod_error(x):
    return abs(float(np.linalg.norm(x[0] - x[1])) - ROD)


@pytest.mark.parametrize("name", IDS)
def test_baseline_holds_the_rod_and_follows_the_reference(name):
    # The rod is held (every fixed step projected by default) and the motion is the physics: an
    # adaptive Tsit5 at tight tolerances (float64) of the same soft-contact scene is the
    # reference, which first-order solvers follow to O(dt). The hard contact model resets
    # velocities instead of a penalty: its floor contact is checked in the contact tests below.
    x = _final(name)
    assert _rod_error(x) < 1e-6
    if name == "hard-contact-euler":
        assert np.all(x[:, 1] > -1e-4)  # nothing below the floor
        return
    with jax.enable_x64(True):
        ref = jp.simulate(scene(), P, T1, DT, solver=diffrax.Tsit5(), max_steps=10_000,
                          stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-10)).x[-1]
    # First order: symplectic Euler to 3 mm; backward Euler, which also damps the contact's
    # rebound numerically (a fraction ω²h²/2 a step, ω = 100 rad/s), to 1 cm; second order to 0.5 mm.
    atol = {"symplectic-euler": 3e-3, "projected": 3e-3, "implicit-euler": 1e-2}.get(name, 5e-4)
    np.testing.assert_allclose(x, ref, atol=atol)


@pytest.mark.parametrize("name", IDS)
def test_rebuild_every_with_a_list_of_the_same_pairs_changes_nothing(name):
    # Chunks of 10 steps with the list rebuilt between them: the same pairs, so the same motion
    # (to the rounding of pairs summed in another order), the rod's multipliers and the hard
    # contact's impulses included.
    chunked = _run(SOLVERS[name], 1e3, T1, rebuild_every=10)
    np.testing.assert_allclose(chunked.x[-1], _final(name), atol=2e-6)


@pytest.mark.parametrize("name", IDS)
def test_saveat_saves_the_states_the_runs_to_those_times_end_in(name):
    ts = jnp.array([0.02, T1])
    traj = _run(SOLVERS[name], 1e3, T1, saveat=ts)
    np.testing.assert_allclose(traj.x[0], _final(name, t1=0.02), atol=1e-6)
    np.testing.assert_allclose(traj.x[1], _final(name), atol=1e-6)


@pytest.mark.parametrize("name", IDS)
def test_a_batch_under_vmap_equals_each_run_alone(name):
    ks = jnp.array([1e3, 3e3])
    batch = jax.vmap(lambda k: _run(SOLVERS[name], k, T1).x[-1])(ks)
    for b, k in enumerate((1e3, 3e3)):
        np.testing.assert_allclose(batch[b], _final(name, k=k), atol=1e-6)


@pytest.mark.parametrize("name", IDS)
def test_the_hard_contact_model_is_its_own_step_or_refused(name):
    # contact=HardContact() is HardContactEuler's symplectic-Euler step: with it, a ball dropped
    # from rest leaves the floor at restitution times its impact speed (to the step's
    # resolution of the impact); any other solver is refused, saying why.
    ball = jp.Particles(jnp.array([[0.0, 0.5]]), m=1.0)
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81]))],
                       colliders=[jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=0.5)])
    if name != "hard-contact-euler":
        with pytest.raises(ValueError, match="contact=HardContact\\(\\) takes its own symplectic-Euler step"):
            jp.simulate(system, ball, 0.4, DT, solver=SOLVERS[name], contact=jp.HardContact())
        return
    traj = jp.simulate(system, ball, 0.4, DT, contact=jp.HardContact())
    impact = np.sqrt(2 * 9.81 * 0.5)
    v = float(traj.v[-1, 0, 1])
    t_after = 0.4 - np.sqrt(2 * 0.5 / 9.81)
    np.testing.assert_allclose(v, 0.5 * impact - 9.81 * t_after, atol=0.02)


@pytest.mark.parametrize("name", IDS)
def test_exact_impacts_are_located_or_refused(name):
    # A ball dropped from 0.5 m onto a floor of restitution 0.5: the impact at sqrt(2 h / g).
    # Adaptive Tsit5 (the default with exact impacts) locates it to the root finder's
    # tolerance; fixed-step solvers need fixed steps asked for (then to O(dt)); the hard contact
    # step is another contact model, and a fixed-step solver with the default adaptive controller
    # is refused, saying why.
    ball = jp.Particles(jnp.array([[0.0, 0.5]]), m=1.0)
    system = jp.System([jp.Gravity(jnp.array([0.0, -9.81]))],
                       colliders=[jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), restitution=0.5)])
    solver = SOLVERS[name]
    t_hit = np.sqrt(2 * 0.5 / 9.81)
    if name == "hard-contact-euler":
        with pytest.raises(ValueError, match="HardContactEuler\\(\\) is the hard contact model"):
            jp.simulate(system, ball, 0.4, DT, solver=solver, contact=jp.ExactImpacts())
        return
    if name == "tsit5-fixed":
        traj = jp.simulate(system, ball, 0.4, DT, solver=solver, contact=jp.ExactImpacts())
        np.testing.assert_allclose(traj.impacts[0], t_hit, rtol=1e-5)
        return
    with pytest.raises(ValueError, match="locates impacts with an adaptive step size by default"):
        jp.simulate(system, ball, 0.4, DT, solver=solver, contact=jp.ExactImpacts())
    traj = jp.simulate(system, ball, 0.4, 1e-2, solver=solver, contact=jp.ExactImpacts(),
                       stepsize_controller=diffrax.ConstantStepSize())
    assert abs(float(traj.impacts[0]) - t_hit) < 1e-2
    assert float(traj.v[-1, 0, 1]) > 0  # it bounced


def test_the_hard_contact_model_keeps_a_rod_through_rebuilds():
    # A 4 x 4 lattice of soft spheres on a neighbour list falls onto the floor with one rigid
    # rod between two of them, under the hard contact model: with the list rebuilt every 10
    # steps the rod's impulses are applied as without rebuilds (a chunked solve once dropped
    # them, and the rod collapsed from 0.1 m to 5 mm).
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), indexing="ij"), -1).reshape(-1, 2) * 0.1
    x = jnp.asarray(np.c_[g[:, 0], np.zeros(16), g[:, 1] + 0.06], jnp.float32)
    nl = jp.neighbor_list(x, 0.1, skin=0.2)
    system = jp.System([jp.Gravity(jnp.array([0.0, 0.0, -9.81])), jp.SoftSpheres(nl, 0.05, 1e3)],
                       colliders=[jp.Plane(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))],
                       constraints=[jp.HardConstraint(jp.Distance(0.1), [[0, 1]])])
    p = jp.Particles(x, m=0.1)
    plain = jp.simulate(system, p, 0.2, 1e-3, contact=jp.HardContact())
    rebuilt = jp.simulate(system, p, 0.2, 1e-3, contact=jp.HardContact(), rebuild_every=10)
    np.testing.assert_allclose(rebuilt.x[-1], plain.x[-1], atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.norm(rebuilt.x[-1, 0] - rebuilt.x[-1, 1]), 0.1, atol=1e-6)


def test_the_implicit_midpoint_rule_fails_loudly_where_stiff_contact_starts_within_a_step():
    # A 12 x 12 cloth of 1e5 N/m laid flat 0.6 m above a ball of 1e4 N/m, at 1/60 s: the
    # midpoint rule's correction diverges the frame the cloth lands, and the energy it would
    # gain is more than the fall supplies: the solve fails there, with the state left at the
    # last good step (still the free fall's speed), raised with throw=True. Backward Euler
    # drapes it: bounded speeds, no particle deep in the ball.
    p, system = jp.scenes.cloth(12, 12, mass=0.5, stiffness=1e5, damping=1.0)
    x = np.asarray(p.x)
    p = jp.Particles(jnp.asarray(np.stack([x[:, 0] - 0.5, x[:, 2] + 0.5, np.full(len(x), 0.6)], 1)), m=p.m)
    system = jp.System(system.forces, colliders=[jp.Sphere(jnp.zeros(3), 0.3, stiffness=1e4)])
    ts = jnp.linspace(0.0, 1.0, 61)
    midpoint = jp.simulate(system, p, 1.0, 1 / 60, solver=jp.ImplicitMidpoint(), saveat=ts, throw=False)
    assert midpoint.result == diffrax.RESULTS.nonlinear_divergence
    assert "energy" in midpoint.message
    speed = np.max(np.linalg.norm(np.asarray(midpoint.v), axis=-1), axis=1)
    saved = np.isfinite(speed)
    assert 10 < saved.sum() < 30  # it fell for a while, then stopped where it failed
    assert speed[saved].max() < np.sqrt(2 * 9.81 * 0.6)
    with pytest.raises(Exception, match="energy"):
        jp.simulate(system, p, 1.0, 1 / 60, solver=jp.ImplicitMidpoint(), saveat=ts).x.block_until_ready()
    euler = jp.simulate(system, p, 1.0, 1 / 60, solver=jp.ImplicitEuler(), saveat=ts)
    assert np.all(np.isfinite(euler.x))
    assert np.max(np.linalg.norm(np.asarray(euler.v[-1]), axis=-1)) < 1.0  # settling on the ball
    assert np.min(np.linalg.norm(np.asarray(euler.x[-1]), axis=-1)) > 0.25


def test_backward_euler_corrections_converge_or_the_step_fails():
    # ImplicitEuler(iterations=k) adds simplified-Newton corrections towards the exact backward
    # Euler step: on a hanging rope at 1/60 s they converge, each run nearer Newton's exact
    # step; where stiff contact starts within a step (the cloth on the ball) they diverge, and
    # the step fails rather than returning their result.
    p, system = jp.scenes.rope(10, stiffness=500.0)
    run = lambda solver: np.asarray(jp.simulate(system, p, 1.0, 1 / 60, solver=solver).x[-1])
    exact = run(jp.ImplicitEuler(newton=True))
    errors = [np.abs(run(jp.ImplicitEuler(iterations=k)) - exact).max() for k in (1, 3)]
    assert errors[1] < 0.1 * errors[0]
    cloth, springs = jp.scenes.cloth(12, 12, mass=0.5, stiffness=1e5, damping=1.0)
    x = np.asarray(cloth.x)
    cloth = jp.Particles(jnp.asarray(np.stack([x[:, 0] - 0.5, x[:, 2] + 0.5, np.full(len(x), 0.6)], 1)), m=cloth.m)
    system = jp.System(springs.forces, colliders=[jp.Sphere(jnp.zeros(3), 0.3, stiffness=1e4)])
    traj = jp.simulate(system, cloth, 1.0, 1 / 60, solver=jp.ImplicitEuler(iterations=2), throw=False)
    assert traj.result == diffrax.RESULTS.nonlinear_divergence
