"""`simulate`: particles and a system in, a `Trajectory` out, through `diffrax.diffeqsolve`."""

import functools
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._particles import Particles
from ._solver.base import AbstractPartitionedSolver
from ._solver.hard_contact import HardContactEuler
from ._solver.symplectic_euler import SymplecticEuler
from ._system import System, is_velocity_dependent
from ._trajectory import Trajectory
from ._validation import as_float, concrete

_ADAPTIVE_MAX_STEPS = 16**4
# The default adjoint stores a checkpoint at every fixed step when they take at most this much
# ((x, v) per step, per solve: per batch element under vmap); else diffrax's ~sqrt(2n).
_EVERY_STEP_BYTES = 64 * 2**20
# (Not BacksolveAdjoint: its own solver may be implicit, and would take jax.jvp of the
# vector-field's vjp.)
_REVERSE_ONLY_ADJOINTS = (diffrax.RecursiveCheckpointAdjoint,)
# Solvers that only evaluate the vector field (a whitelist: implicit and any future
# Jacobian-using solvers must see a vector field that supports jax.jvp).
_EXPLICIT_SOLVERS = (AbstractPartitionedSolver, diffrax.AbstractERK, diffrax.Euler, diffrax.SemiImplicitEuler, diffrax.ReversibleHeun)


def simulate(
    system: System,
    particles: Particles,
    t1,
    dt=None,
    *,
    t0=0.0,
    solver: diffrax.AbstractSolver | None = None,
    saveat=None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    max_steps: int | None = None,
    throw: bool = True,
) -> Trajectory:
    r"""Integrate $\dot x = v$, $\dot v = f(x, v, t)/m$ from `t0` to `t1` with diffrax.

    **Arguments:**

    - `system`: the [`jaxparticles.System`][] of forces and colliders.
    - `particles`: the initial [`jaxparticles.Particles`][] (pinned particles stay pinned).
    - `t1`: end time (s).
    - `dt`: the step (s): fixed with the default constant step size, the initial step with an
        adaptive `stepsize_controller` (may then be `None` for diffrax to choose).
    - `t0`: start time (s). Default 0.
    - `solver`: any diffrax ODE solver — explicit (`diffrax.Tsit5()`), adaptive with a
        controller, implicit for stiff springs (`diffrax.Kvaerno5()`) — or
        [`jaxparticles.SymplecticEuler`][] (default) / [`jaxparticles.VelocityVerlet`][].
        `diffrax.SemiImplicitEuler` is refused for systems with velocity-dependent forces: its
        velocity update cannot see the velocity and would silently drop drag and damping.
    - `saveat`: times to save at, `(T,)` in `[t0, t1]`, or a `diffrax.SaveAt` whose saved value
        is the state. Default `None`: the final state only.
    - `stepsize_controller`: default `diffrax.ConstantStepSize()`; e.g.
        `diffrax.PIDController(rtol=1e-6, atol=1e-8)` with an adaptive solver.
    - `adjoint`: how gradients are taken. Default: `diffrax.RecursiveCheckpointAdjoint` with a
        checkpoint at every step when the steps are fixed and those checkpoints (the state
        `(x, v)` times `max_steps`) take at most 64 MiB — the fastest reverse pass — else
        diffrax's default (about `sqrt(2 n)` checkpoints for `n` steps, less memory, ~1.6x
        slower). `RecursiveCheckpointAdjoint(checkpoints=k)` bounds memory to `k` states; with
        fixed steps any `k` from `n` up is raised to `max_steps` (equinox's every-step fast
        path). Use `diffrax.ForwardMode()` for `jax.jvp`/`jax.jacfwd`.
    - `max_steps`: step budget. Default: enough for `(t1 - t0)/dt` fixed steps (when those are
        concrete), otherwise 65536.
    - `throw`: if `True` (default) a failed solve raises an error saying what happened and what
        to change; if `False` the failure is returned as `Trajectory.result` (errors as values).

    **Returns:** a [`jaxparticles.Trajectory`][] with `ts` `(T,)`, `x` and `v` `(T, N, d)`.

    Works under `jax.jit`, `jax.vmap` and `jax.grad` (with respect to the system's parameters,
    the masses and the initial state).
    """
    if not isinstance(system, System):
        raise ValueError(f"simulate: system must be a jaxparticles.System, got {type(system).__name__}")
    if not isinstance(particles, Particles):
        raise ValueError(f"simulate: particles must be jaxparticles.Particles, got {type(particles).__name__}")
    solver = SymplecticEuler() if solver is None else solver
    if not isinstance(solver, diffrax.AbstractSolver):
        raise ValueError(f"simulate: solver must be a diffrax.AbstractSolver, got {type(solver).__name__}")
    controller = diffrax.ConstantStepSize() if stepsize_controller is None else stepsize_controller
    default_adjoint = adjoint is None
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if isinstance(adjoint, diffrax.BacksolveAdjoint) and isinstance(solver, AbstractPartitionedSolver) and "solver" not in adjoint.kwargs:
        raise ValueError(
            f"simulate: diffrax.BacksolveAdjoint solves the adjoint equation backwards with the forward "
            f"solver by default, but {type(solver).__name__} needs a (position, velocity) state; pass "
            "the adjoint its own solver: diffrax.BacksolveAdjoint(solver=diffrax.Tsit5())"
        )
    fixed = isinstance(controller, diffrax.ConstantStepSize)
    if isinstance(solver, AbstractPartitionedSolver) and not isinstance(controller, (diffrax.ConstantStepSize, diffrax.StepTo)):
        raise ValueError(
            f"simulate: {type(solver).__name__} takes fixed steps (it has no error estimate); use the "
            "default constant step size, or an adaptive diffrax solver such as diffrax.Tsit5() with "
            f"stepsize_controller={type(controller).__name__}"
        )
    if fixed and dt is None:
        raise ValueError("simulate: dt is required with a fixed step size (the default controller)")
    t0_, t1_, dt_ = concrete(t0), concrete(t1), concrete(dt) if dt is not None else None
    for name, value in (("t0", t0_), ("t1", t1_), ("dt", dt_)):
        if value is not None and not np.all(np.isfinite(value)):
            raise ValueError(f"simulate: {name} must be finite, got {value}")
    if t0_ is not None and t1_ is not None and not float(t1_) > float(t0_):
        raise ValueError(f"simulate: t1 must be greater than t0, got t0={float(t0_)}, t1={float(t1_)}")
    if dt_ is not None and not float(dt_) > 0:
        raise ValueError(f"simulate: dt must be > 0, got {float(dt_)}")

    x0 = system.check(particles)
    system = system._specialized()
    if isinstance(solver, HardContactEuler):
        # The lecture's hard model replaces the colliders' soft forces by velocity resets.
        if solver.colliders is None:
            solver = HardContactEuler(system.colliders, solver.distance_tol, solver.velocity_tol)
        system = System(forces=system.forces)
    if isinstance(adjoint, _REVERSE_ONLY_ADJOINTS) and isinstance(solver, _EXPLICIT_SOLVERS):
        # These adjoints have no forward mode anyway, and these solvers never differentiate the
        # vector field (implicit ones take its Jacobian with jax.jvp): pair forces may carry
        # their faster, hand-organised reverse-mode rule (see System._for_reverse_mode).
        system = system._for_reverse_mode()
    y0 = (x0, particles.v)
    args = (particles.m, particles.free)
    if throw:
        system, y0, args = _check_cotangents((system, y0, args))
    terms = _terms(system, solver, particles)
    saveat = _saveat(saveat, t0, t1, x0.dtype)
    n = _fixed_step_count(fixed, t0, t1, dt)
    if max_steps is None:
        max_steps = _default_max_steps(n)
    adjoint = _checkpointed_adjoint(adjoint, not default_adjoint, n, max_steps, 2 * x0.size * x0.dtype.itemsize)

    sol = diffrax.diffeqsolve(
        terms, solver, t0, t1, dt, y0, args=args,
        saveat=saveat, stepsize_controller=controller, adjoint=adjoint, max_steps=max_steps, throw=False,
    )
    xs, vs = sol.ys
    traj = Trajectory(ts=sol.ts, x=xs, v=vs, result=sol.result, num_steps=sol.stats["num_steps"])
    if throw:
        traj = _raise_on_failure(traj, max_steps)
    return traj


def _terms(system, solver, particles):
    structure = solver.term_structure
    if isinstance(structure, (tuple, list)):
        # A split solver: one term sees only the velocity, the other only the position.
        if len(structure) != 2:
            raise ValueError(f"simulate: solver {type(solver).__name__} expects {len(structure)} terms; a particle system has one (or a position/velocity pair)")
        if system.velocity_dependent:
            names = sorted({type(f).__name__ for f in system.forces + system.colliders if is_velocity_dependent(f)})
            raise ValueError(
                f"simulate: {type(solver).__name__} updates velocities from positions alone, so it "
                f"would silently drop the velocity-dependent forces of this system ({', '.join(names)}: "
                "drag, damping, friction). Use jaxparticles.SymplecticEuler() or "
                "jaxparticles.VelocityVerlet() instead, which see the velocity."
            )
        zero_v = jnp.zeros_like(particles.v)
        return (
            diffrax.ODETerm(lambda t, v, args: v),
            diffrax.ODETerm(lambda t, x, args: system.acceleration(t, x, zero_v, *args)),
        )
    return diffrax.ODETerm(system.vector_field)


def _saveat(saveat, t0, t1, dtype):
    if saveat is None:
        return diffrax.SaveAt(t1=True)
    if isinstance(saveat, diffrax.SaveAt):
        return saveat
    raw, t0_, t1_ = concrete(saveat), concrete(t0), concrete(t1)
    # In the state's dtype: float32 save times in a float64 solve cost the gradient ~1e-4.
    ts = as_float(saveat, "simulate: saveat").astype(dtype)
    if ts.ndim != 1 or ts.shape[0] == 0:
        raise ValueError(f"simulate: saveat must be a 1-D array of times or a diffrax.SaveAt, got shape {ts.shape}")
    if raw is not None and t0_ is not None and t1_ is not None:
        a, lo, hi = raw.astype(float), float(t0_), float(t1_)
        tol = 1e-6 * max(abs(lo), abs(hi), 1.0)
        if a.min() < lo - tol or a.max() > hi + tol:
            raise ValueError(f"simulate: saveat times must lie in [t0, t1] = [{lo}, {hi}], got [{a.min()}, {a.max()}]")
        if np.any(np.diff(a) < 0):
            raise ValueError("simulate: saveat times must be non-decreasing")
        ts = jnp.clip(ts, lo, hi)
    return diffrax.SaveAt(ts=ts)


def _fixed_step_count(fixed, t0, t1, dt):
    """`(t1 - t0)/dt` (a float) for fixed steps with concrete times, else None."""
    values = [concrete(a) for a in (t0, t1, dt)]
    if fixed and all(v is not None for v in values):
        return (float(values[1]) - float(values[0])) / float(values[2])
    return None


def _default_max_steps(n):
    return _ADAPTIVE_MAX_STEPS if n is None else max(int(math.ceil(n * (1 + 1e-6))) + 1, 1)


def _checkpointed_adjoint(adjoint, given, n, max_steps, state_bytes):
    """The adjoint to solve with. Fixed steps (`n` known) can take equinox's fast path for a
    checkpointed loop, which exists only for `checkpoints == max_steps` (with even one fewer,
    its backward pass re-runs every step's forward and its checkpoint bookkeeping: measured 5.0x
    a forward pass against 3.7x, 16k-particle cloth). So the default (`given` False) stores
    every step when that takes at most `_EVERY_STEP_BYTES`, and a `RecursiveCheckpointAdjoint`
    asked for at least `n` checkpoints gets exactly `max_steps` (a step or two more)."""
    if n is None or not isinstance(max_steps, int) or not isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint):
        return adjoint
    if given:
        every_step = adjoint.checkpoints is not None and math.ceil(n * (1 - 1e-6)) <= adjoint.checkpoints < max_steps
    else:
        every_step = max_steps * state_bytes <= _EVERY_STEP_BYTES
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=max_steps) if every_step else adjoint


_HINTS = {
    "max_steps_reached": "the solver used its whole step budget (max_steps={max_steps}) before "
    "reaching t1. Pass a larger max_steps=, a larger dt, or looser tolerances for an adaptive solver.",
    "dt_min_reached": "the adaptive step size fell below the controller's dtmin: the system is too "
    "stiff for this solver here. Use an implicit solver (diffrax.Kvaerno5()), a smaller stiffness, "
    "or a lower dtmin.",
    "nonlinear_max_steps_reached": "an implicit solver's root finder did not converge. Use a smaller "
    "dt, or pass the solver a root_finder with looser rtol/atol (e.g. diffrax.VeryChord(rtol=1e-8, atol=1e-8)).",
    "nonlinear_divergence": "an implicit solver's root finder diverged. Use a smaller dt, a Newton root finder "
    "(root_finder=optimistix.Newton(rtol=1e-8, atol=1e-8)), or an "
    "adaptive stepsize_controller so that diverging steps are retried smaller.",
}
_NONFINITE = (
    "the state became non-finite (NaN or inf) during the solve. The step is most likely too large "
    "for the stiffest spring or contact: explicit solvers need roughly dt < 2*sqrt(m/k) (and "
    "dt < m/k_d for damping). Reduce dt, or use an implicit solver such as diffrax.Kvaerno5() with "
    "an adaptive stepsize_controller."
)


def _messages(max_steps):
    """One message per diffrax result code, then one for a non-finite state."""
    names = {int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()}
    msgs = []
    for i, text in enumerate(diffrax.RESULTS._index_to_message):
        hint = _HINTS.get(names.get(i, ""))
        body = hint.format(max_steps=max_steps) if hint else f"the solve failed: {text}"
        msgs.append(f"jaxparticles.simulate: {body}")
    return msgs + [f"jaxparticles.simulate: {_NONFINITE}"]


def _raise_on_failure(traj: Trajectory, max_steps) -> Trajectory:
    finite_t = jnp.isfinite(traj.ts)[:, None, None]
    nonfinite = jnp.any(finite_t & ~(jnp.isfinite(traj.x) & jnp.isfinite(traj.v)))
    failed = traj.result != diffrax.RESULTS.successful
    msgs = _messages(max_steps)
    index = jnp.where(failed, traj.result._value, len(msgs) - 1)
    x = _error_if_kept(traj.x, failed | nonfinite, index, tuple(msgs))
    return eqx.tree_at(lambda t: t.x, traj, x)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _error_if_kept(x, pred, index, msgs):
    """`eqx.branched_error_if` that also survives `jax.jit(jax.grad(...))` and `jit(jacfwd)`.

    Under a jitted derivative the forward value of `x` is often not needed, and XLA removes the
    check with it: a failed solve would then return a silent, meaningless gradient. Here the
    tangent reads the checked value, so the check always runs (in both AD modes)."""
    return eqx.branched_error_if(x, pred, index, msgs)


@_error_if_kept.defjvp
def _error_if_kept_jvp(msgs, primals, tangents):
    x, pred, index = primals
    tx = tangents[0]
    checked = eqx.branched_error_if(x, pred, index, msgs)
    # A factor (1 + 0 * checked) is needed by both the tangent and its transpose, so neither
    # mode can drop the check; 0 * c is not folded for floats (it is NaN for an infinite c).
    keep = 1.0 + 0.0 * jax.lax.stop_gradient(checked.reshape(-1)[0])
    return checked, tx * keep.astype(tx.dtype)


_NONFINITE_GRADIENT = (
    "jaxparticles.simulate: the reverse-mode gradient became non-finite (NaN or inf) inside the "
    "solve, while the motion itself is finite. Most often the sensitivities grow exponentially "
    "over the horizon (chaotic or unstable linearised dynamics, e.g. compressed springs' "
    "transverse modes) and overflow: use a shorter time window, float64 "
    "(jax.config.update('jax_enable_x64', True)), or forward mode for a few parameters "
    "(adjoint=diffrax.ForwardMode() with jax.jacfwd)."
)


def _check_cotangents(tree):
    """The identity on `tree`, but in reverse mode the cotangent reaching each floating leaf is
    checked to be finite (raising `_NONFINITE_GRADIENT`). Forward mode passes through unchanged."""
    dynamic, static = eqx.partition(tree, eqx.is_inexact_array)
    return eqx.combine(jax.tree.map(_cotangent_checked, dynamic), static)


@jax.custom_jvp
def _cotangent_checked(x):
    return x


@_cotangent_checked.defjvp
def _cotangent_checked_jvp(primals, tangents):
    # The tangent map is the identity, written as a linear solve whose *transpose* (what
    # reverse mode runs) checks its input: the only place a cotangent can be inspected without
    # a custom_vjp, which would break jax.jacfwd.
    (x,), (t,) = primals, tangents

    def transpose_solve(_, b):
        return eqx.error_if(b, ~jnp.all(jnp.isfinite(b)), _NONFINITE_GRADIENT)

    t = jax.lax.custom_linear_solve(lambda v: v, t, solve=lambda _, b: b, transpose_solve=transpose_solve)
    return x, t
