"""`simulate`: particles and a system in, a `Trajectory` out, through `diffrax.diffeqsolve`.

Every way of simulating goes through the one path here: validation (`_setup`), the system's
prepared vector field (`System.prepare`), one of three solves — the whole interval at once, in
chunks with neighbour lists rebuilt between them, or in segments between exact impacts — and the
same failure checks (`jaxparticles._failure`).
"""

import math
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx

from . import _failure
from ._constraints import inverse_masses
from ._colliders.base import AbstractCollider
from ._forces.base import AbstractPotential
from ._contact_model import AbstractContactModel, ExactImpacts, HardContact, SoftContact, tolerance_for
from ._neighbors import NeighborList
from ._particles import Particles
from ._solver.base import AbstractPartitionedSolver
from ._solver.hard_contact import HardContactEuler
from ._solver.projected import ProjectedSolver
from ._solver.symplectic_euler import SymplecticEuler
from ._system import System
from ._trajectory import Trajectory
from ._validation import as_float, concrete

_ADAPTIVE_MAX_STEPS = 16**4
# The adaptive budget of each segment between exact impacts: a reverse pass stores checkpoints
# for the budget of every segment, so it is kept smaller than a whole solve's.
_SEGMENT_MAX_STEPS = 4096
# The default adjoint stores a checkpoint at every fixed step when they take at most this much
# ((x, v) per step, per solve: per batch element under vmap); else diffrax's ~sqrt(2n).
_EVERY_STEP_BYTES = 64 * 2**20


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
    contact: AbstractContactModel | None = None,
    rebuild_every: int | None = None,
    project: bool | None = None,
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
        is the state (with `rebuild_every` or exact impacts: `SaveAt(ts=...)` or `SaveAt(t1=True)`).
        Default `None`: the final state only.
    - `stepsize_controller`: default `diffrax.ConstantStepSize()`; e.g.
        `diffrax.PIDController(rtol=1e-6, atol=1e-8)` with an adaptive solver.
    - `adjoint`: how gradients are taken. Default: `diffrax.RecursiveCheckpointAdjoint` with a
        checkpoint at every step when the steps are fixed and those checkpoints (the state
        `(x, v)` times `max_steps`) take at most 64 MiB — the fastest reverse pass — else
        diffrax's default (about `sqrt(2 n)` checkpoints for `n` steps, less memory, slower).
        `RecursiveCheckpointAdjoint(checkpoints=k)` bounds memory to `k` states; with fixed steps
        any `k` from `n` up is raised to `max_steps` (equinox's every-step fast path). Use
        `diffrax.ForwardMode()` for `jax.jvp`/`jax.jacfwd`.
    - `max_steps`: the step budget of each diffrax solve (the whole interval, one segment
        between impacts, or one chunk between rebuilds). Default: enough for `(t1 - t0)/dt`
        fixed steps (when those are concrete), otherwise 65536 (4096 per segment between
        exact impacts). Called eagerly, `simulate` compiles one program per step budget (and
        per Python-number `t0`, `t1`, `dt`): to sweep step sizes or horizons without
        recompiling, pass the times as arrays and one `max_steps` that covers the longest run.
    - `throw`: if `True` (default) a failure raises an error saying what happened and what to
        change — also under `jax.jit`, `jax.vmap`, `jax.grad` and `jax.jacfwd`; if `False` it is
        returned as `Trajectory.result` and `Trajectory.lost_pairs` (errors as values).
    - `contact`: the contact model for every collider: [`jaxparticles.SoftContact`][]
        (default; differentiable soft contact in the vector field), [`jaxparticles.HardContact`][]
        (velocity resets on a symplectic-Euler step) or [`jaxparticles.ExactImpacts`][]
        (event-located impacts).
    - `rebuild_every`: bring every [`jaxparticles.NeighborList`][] in the system up to date
        every this many fixed steps (rebuilt when a particle has moved more than `skin / 4`
        since its last build). `(t1 - t0)/dt` must be a whole number of such chunks. Default
        `None`: the lists stay as built. Either way, a list that overflowed or went stale (a
        particle more than `skin / 2` from where it was built, at a saved state or a rebuild)
        is a failure, never silently missed pairs.
    - `project`: whether each fixed step's end is projected back onto the system's hard
        constraints ([`jaxparticles.ProjectedSolver`][]: positions onto $C = 0$, velocities onto
        $\dot C = 0$). Default `None`: projected wherever the system has hard constraints and
        the steps are fixed (every fixed-step solver, the hard contact model's step too), so
        that a *hard* constraint holds to the projection's precision instead of drifting by
        the solver's truncation error (millimetres over seconds for symplectic Euler at 1 ms;
        the constraints guide has a table per solver); adaptive steps are not projected (their
        error control bounds the drift). `False`: never (the multipliers' feedback alone pulls
        drift back); `True`: as the default, but a `ValueError` where steps are adaptive. A
        `ProjectedSolver` passed is used as it is.

    **Returns:** a [`jaxparticles.Trajectory`][] with `ts` `(T,)`, `x` and `v` `(T, N, d)`.

    Works under `jax.jit`, `jax.vmap` and `jax.grad` (with respect to the system's parameters,
    the masses and the initial state).
    """
    s = _setup(system, particles, t0, t1, dt, solver, saveat, stepsize_controller, adjoint, max_steps, contact,
               rebuild_every, project)
    # Prepared now, while what is concrete is known (`specialize`); then solved as one program.
    field = system.prepare(s.solver, s.adjoint, colliders=isinstance(s.contact, SoftContact))
    solver = s.solver
    if isinstance(s.contact, HardContact):
        solver = HardContactEuler(tuple(c.specialize() for c in system.colliders), s.contact.distance_tol,
                                  s.contact.velocity_tol)
    if s.project:
        solver = ProjectedSolver(solver)
    events = _impact_events(system, particles) if isinstance(s.contact, ExactImpacts) else None
    return _run(s, field, solver, particles, events, throw)


@eqx.filter_jit
def _run(s, field, solver, particles, events, throw):
    """The solve and its failure checks, compiled as one program (called eagerly, the checks would
    otherwise compile operation by operation; inside a user's `jit` this is inlined)."""
    y0 = (s.x0, particles.v)
    args = (particles.m, particles.free)
    if throw:
        field, solver, y0, args = _failure.cotangents_checked((field, solver, y0, args))
    if events is not None:
        out = _solve_impacts(s, field, solver, y0, args, *events)
    elif s.rebuild_every is not None:
        out = _solve_chunks(s, field, solver, y0, args)
    else:
        out = _solve_whole(s, field, solver, y0, args, particles)
    return _finish(out, s, throw)


def _impact_events(system, particles):
    """The colliders whose impacts are located, and the `(particle, collider)` index pairs that
    can impact (static: pinned particles, known from concrete `pinned`, never do)."""
    colliders = tuple(c for c in system.colliders if isinstance(c, AbstractCollider))
    pairs = [(i, c) for c in range(len(colliders)) for i in range(particles.x.shape[0])]
    free = concrete(particles.free)
    if free is not None:
        pairs = [(i, c) for i, c in pairs if free[i] > 0]
    return colliders, tuple(pairs)


class _Setup(NamedTuple):
    """What `simulate` was asked for, validated, with its defaults filled in."""

    x0: jax.Array
    t0: object
    t1: object
    dt: object
    solver: diffrax.AbstractSolver
    controller: diffrax.AbstractStepSizeController
    adjoint: diffrax.AbstractAdjoint
    max_steps: int
    saveat: diffrax.SaveAt
    ts: jax.Array | None  # the save times, for the segmented solves (None: t1 only)
    # (t1 - t0)/dt for chunks between rebuilds, else None: it is part of the compiled program's
    # static key, so a new traced dt or t1 with the same max_steps reuses the program.
    n: float | None
    contact: AbstractContactModel
    rebuild_every: int | None
    neighbors: bool  # whether the system holds neighbour lists
    # The multi-particle energies whose Hessians an implicit step takes as they are (named in a
    # conjugate-gradient breakdown's message).
    indefinite: tuple[str, ...] = ()
    project: bool = False  # whether the solver is wrapped in a ProjectedSolver


def _setup(system, particles, t0, t1, dt, solver, saveat, controller, adjoint, max_steps, contact, rebuild_every,
           project=None):
    if not isinstance(system, System):
        raise ValueError(f"simulate: system must be a jaxparticles.System, got {type(system).__name__}")
    if not isinstance(particles, Particles):
        raise ValueError(f"simulate: particles must be jaxparticles.Particles, got {type(particles).__name__}")
    if solver is not None and not isinstance(solver, diffrax.AbstractSolver):
        raise ValueError(f"simulate: solver must be a diffrax.AbstractSolver, got {type(solver).__name__}")
    contact = _contact_model(contact, solver)
    exact = isinstance(contact, ExactImpacts)
    if isinstance(contact, HardContact):
        solver = SymplecticEuler()  # (the hard step replaces it; kept for the checks below)
    if solver is None:
        solver = diffrax.Tsit5() if exact else SymplecticEuler()
    given_controller = controller
    if controller is None and exact:
        # Step-size tolerances the state's precision can meet: float32 carries ~7 digits.
        tol = _exact_step_tolerance(jnp.result_type(particles.x))
        controller = diffrax.PIDController(rtol=tol, atol=tol)
    elif controller is None:
        controller = diffrax.ConstantStepSize()
    if not isinstance(controller, diffrax.AbstractStepSizeController):
        raise ValueError(f"simulate: stepsize_controller must be a diffrax.AbstractStepSizeController, got {type(controller).__name__}")
    given_adjoint = adjoint is not None
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if not isinstance(adjoint, diffrax.AbstractAdjoint):
        raise ValueError(f"simulate: adjoint must be a diffrax.AbstractAdjoint, got {type(adjoint).__name__}")
    if isinstance(adjoint, diffrax.BacksolveAdjoint) and isinstance(solver, AbstractPartitionedSolver) and "solver" not in adjoint.kwargs:
        raise ValueError(
            f"simulate: diffrax.BacksolveAdjoint solves the adjoint equation backwards with the forward "
            f"solver by default, but {type(solver).__name__} needs a (position, velocity) state; pass "
            "the adjoint its own solver: diffrax.BacksolveAdjoint(solver=diffrax.Tsit5())"
        )
    fixed = isinstance(controller, diffrax.ConstantStepSize)
    partitioned = isinstance(solver, AbstractPartitionedSolver)
    if partitioned and exact and given_controller is None:
        raise ValueError(
            f"simulate: contact=ExactImpacts() locates impacts with an adaptive step size by default, but "
            f"{type(solver).__name__} takes fixed steps (it has no error estimate); use an adaptive diffrax solver "
            "(the default, diffrax.Tsit5()), or pass stepsize_controller=diffrax.ConstantStepSize() to locate "
            "impacts within fixed steps (to first order in dt)"
        )
    if partitioned and not isinstance(controller, (diffrax.ConstantStepSize, diffrax.StepTo)):
        raise ValueError(
            f"simulate: {type(solver).__name__} takes fixed steps (it has no error estimate); use the "
            "default constant step size, or an adaptive diffrax solver such as diffrax.Tsit5() with "
            f"stepsize_controller={type(controller).__name__}"
        )
    if fixed and dt is None:
        raise ValueError("simulate: dt is required with a fixed step size (the default controller)")
    t0_, t1_, dt_ = concrete(t0), concrete(t1), concrete(dt) if dt is not None else None
    for name, value in (("t0", t0_), ("t1", t1_), ("dt", dt_)):
        if value is not None and (np.ndim(value) != 0 or not np.isfinite(value)):
            raise ValueError(f"simulate: {name} must be a finite scalar, got {value}")
    if t0_ is not None and t1_ is not None and not float(t1_) > float(t0_):
        raise ValueError(f"simulate: t1 must be greater than t0, got t0={float(t0_)}, t1={float(t1_)}")
    if dt_ is not None and not float(dt_) > 0:
        raise ValueError(f"simulate: dt must be > 0, got {float(dt_)}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1):
        raise ValueError(f"simulate: max_steps must be a positive integer, got {max_steps!r}")

    x0 = system.check(particles)
    for i, h in enumerate(system.constraints):
        h.warn_if_violated(particles.x, particles.v, i)
    neighbors = bool(_neighbor_lists(system))
    n = _fixed_step_count(fixed, t0_, t1_, dt_)
    if rebuild_every is not None:
        _check_rebuild(rebuild_every, neighbors, fixed, n, exact, max_steps)
        steps = rebuild_every
    else:
        steps = n
    if exact:
        if not any(isinstance(c, AbstractCollider) for c in system.colliders):
            raise ValueError("simulate: contact=ExactImpacts() locates impacts on colliders, but the system has none")
    _check_split_solver(solver, system, rebuild_every is not None or exact)
    if max_steps is None:
        adaptive = _SEGMENT_MAX_STEPS if exact else _ADAPTIVE_MAX_STEPS
        max_steps = adaptive if steps is None else max(int(math.ceil(steps * (1 + 1e-6))) + 1, 1)
    max_steps = int(max_steps)
    adjoint = _checkpointed_adjoint(adjoint, given_adjoint, steps, max_steps, 2 * x0.size * x0.dtype.itemsize)
    saveat, ts = _saveat(saveat, t0, t1, x0.dtype, segmented=exact or rebuild_every is not None)
    n = n if rebuild_every is not None else None
    indefinite = _energies_taken_as_they_are(system) if getattr(solver, "implicit", False) else ()
    project = _projects(project, system, solver, controller, exact)
    return _Setup(x0, t0, t1, dt, solver, controller, adjoint, max_steps, saveat, ts, n, contact, rebuild_every, neighbors,
                  indefinite, project)


def _projects(project, system, solver, controller, exact) -> bool:
    """Whether `simulate` wraps its solver in a `ProjectedSolver` (see `simulate`'s `project`)."""
    if project is not None and not isinstance(project, bool):
        raise ValueError(f"simulate: project must be True, False or None, got {project!r}")
    if project is False or not system.constraints or isinstance(solver, ProjectedSolver):
        return False
    fixed = isinstance(controller, (diffrax.ConstantStepSize, diffrax.StepTo))
    if project and (exact or not fixed):
        raise ValueError("simulate: project=True projects each fixed step onto the hard constraints; with adaptive "
                         "steps (or exact impacts) the error control bounds the drift instead: use fixed steps or "
                         "leave project out")
    return fixed and not exact


def _energies_taken_as_they_are(system) -> tuple[str, ...]:
    """The type names of `system`'s potentials whose Hessians an implicit step takes as they are,
    possibly indefinite (`AbstractPotential.definite_hessian` false)."""
    names = [type(f).__name__ for f in system.forces if isinstance(f, AbstractPotential) and not f.definite_hessian]
    return tuple(dict.fromkeys(names))


def _exact_step_tolerance(dtype) -> float:
    """The default step-size controller's rtol and atol between exact impacts: 1e-8 in float64,
    1e-5 in float32 (about 80 eps: a float32 state cannot be held to 1e-8)."""
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def _contact_model(contact, solver):
    if isinstance(solver, HardContactEuler):
        # `solver=HardContactEuler(...)` is the hard contact model chosen through the solver.
        if contact is not None and not isinstance(contact, HardContact):
            raise ValueError(f"simulate: solver=HardContactEuler() is the hard contact model, but contact={type(contact).__name__}() "
                             "was also given; choose one: contact=jaxparticles.HardContact()")
        if solver.colliders is not None:
            raise ValueError("simulate: HardContactEuler(colliders=...) is for diffrax.diffeqsolve; simulate uses the "
                             "system's colliders (contact=jaxparticles.HardContact())")
        return HardContact(solver.distance_tol, solver.velocity_tol)
    if contact is None:
        return SoftContact()
    if not isinstance(contact, AbstractContactModel):
        raise ValueError(f"simulate: contact must be jaxparticles.SoftContact(), HardContact() or ExactImpacts(), "
                         f"got {type(contact).__name__}")
    if isinstance(contact, HardContact) and solver is not None:
        raise ValueError(f"simulate: contact=HardContact() takes its own symplectic-Euler step; leave solver= out "
                         f"(got {type(solver).__name__})")
    return contact


def _check_rebuild(every, neighbors, fixed, n, exact, max_steps):
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"simulate: rebuild_every must be a positive integer number of steps, got {every!r}")
    if not neighbors:
        raise ValueError("simulate: rebuild_every= rebuilds neighbour lists, but the system holds none")
    if exact:
        raise ValueError("simulate: rebuild_every= is not supported with contact=ExactImpacts() (its segments end at "
                         "impacts, not at rebuilds)")
    if not fixed or n is None:
        raise ValueError("simulate: rebuild_every= needs fixed steps (the default constant step size) and concrete "
                         "t0, t1 and dt")
    chunks = round(n / every)
    if chunks < 1 or abs(chunks * every - n) > 1e-6 * max(n, 1.0):
        raise ValueError(f"simulate: rebuild_every={every}: (t1 - t0)/dt = {n:g} steps is not a whole number of "
                         f"chunks of {every} steps")
    if max_steps is not None and max_steps < every:
        raise ValueError(f"simulate: max_steps={max_steps} is less than the {every} steps of one chunk between rebuilds")


def _check_split_solver(solver, system, segmented):
    structure = solver.term_structure
    if not isinstance(structure, (tuple, list)):
        return
    # A split solver: one term sees only the velocity, the other only the position.
    if len(structure) != 2:
        raise ValueError(f"simulate: solver {type(solver).__name__} expects {len(structure)} terms; a particle system has one (or a position/velocity pair)")
    if segmented:
        raise ValueError(f"simulate: {type(solver).__name__} (a split solver) is not supported with rebuild_every= or "
                         "exact impacts; use jaxparticles.SymplecticEuler() or jaxparticles.VelocityVerlet()")
    if system.velocity_dependent:
        names = sorted({type(f).__name__ for f in system.forces + system.colliders if f.velocity_dependent})
        raise ValueError(
            f"simulate: {type(solver).__name__} updates velocities from positions alone, so it "
            f"would silently drop the velocity-dependent forces of this system ({', '.join(names)}: "
            "drag, damping, friction). Use jaxparticles.SymplecticEuler() or "
            "jaxparticles.VelocityVerlet() instead, which see the velocity."
        )


def _terms(field, solver, particles):
    if isinstance(solver.term_structure, (tuple, list)):
        zero_v = jnp.zeros_like(particles.v)
        return (
            diffrax.ODETerm(lambda t, v, args: v),
            diffrax.ODETerm(lambda t, x, args: field.acceleration(t, x, zero_v, *args)),
        )
    return diffrax.ODETerm(field)


def _saveat(saveat, t0, t1, dtype, segmented):
    """The `diffrax.SaveAt` of a whole-interval solve, and the save times `(T,)` of a segmented
    one (`None`: the end only)."""
    if saveat is None:
        return diffrax.SaveAt(t1=True), None
    if isinstance(saveat, diffrax.SaveAt):
        if not segmented:
            return saveat, None
        sub = saveat.subs
        if isinstance(sub, diffrax.SubSaveAt) and not (sub.t0 or sub.steps or saveat.dense) and sub.fn is diffrax.SaveAt(t1=True).subs.fn:
            if sub.ts is None and sub.t1:
                return diffrax.SaveAt(t1=True), None
            if sub.ts is not None and not sub.t1:
                saveat = sub.ts
            else:
                saveat = None
        else:
            saveat = None
        if saveat is None:
            raise ValueError("simulate: with rebuild_every= or exact impacts, saveat must be times (T,), "
                             "diffrax.SaveAt(ts=...) or diffrax.SaveAt(t1=True)")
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
    return diffrax.SaveAt(ts=ts), ts


def _fixed_step_count(fixed, t0, t1, dt):
    """`(t1 - t0)/dt` (a float) for fixed steps with concrete times, else None."""
    if fixed and all(v is not None for v in (t0, t1, dt)):
        return (float(t1) - float(t0)) / float(dt)
    return None


def _checkpointed_adjoint(adjoint, given, n, max_steps, state_bytes):
    """The adjoint to solve with. Fixed steps (`n` known) can take equinox's fast path for a
    checkpointed loop, which exists only for `checkpoints == max_steps` (with even one fewer,
    its backward pass re-runs every step's forward and its checkpoint bookkeeping). So the
    default (`given` False) stores every step when that takes at most `_EVERY_STEP_BYTES`, and a
    `RecursiveCheckpointAdjoint` asked for at least `n` checkpoints gets exactly `max_steps`
    (a step or two more)."""
    if n is None or not isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint):
        return adjoint
    if given:
        every_step = adjoint.checkpoints is not None and math.ceil(n * (1 - 1e-6)) <= adjoint.checkpoints < max_steps
    else:
        every_step = max_steps * state_bytes <= _EVERY_STEP_BYTES
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=max_steps) if every_step else adjoint


# -- the three solves -------------------------------------------------------------------------


class _Solved(NamedTuple):
    ts: jax.Array
    x: jax.Array
    v: jax.Array
    result: diffrax.RESULTS
    num_steps: jax.Array
    impacts: jax.Array | None = None
    lost_pairs: jax.Array | None = None  # neighbour lists overflowed or went stale
    too_many_impacts: jax.Array | None = None


def _neighbor_lists(tree):
    is_nl = lambda node: isinstance(node, NeighborList)
    return [n for n in jtu.tree_leaves(tree, is_leaf=is_nl) if is_nl(n)]


def _stale(lists, xs):
    """Whether any list overflowed, or any of the positions `xs` `(T, N, d)` lies more than
    `skin / 2` from where its list was built (a pair could have been missed). A list that holds
    every pair of its particles cannot miss one."""
    bad = jnp.zeros((), bool)
    for nl in lists:
        n = nl.reference.shape[0]
        moved = jax.vmap(nl.needs_rebuild)(xs) & jnp.all(jnp.isfinite(xs), axis=(1, 2))
        bad = bad | nl.overflow | (jnp.any(moved) & (nl.count < n * (n - 1) // 2))
    return bad


def _solve_whole(s, field, solver, y0, args, particles):
    sol = diffrax.diffeqsolve(
        _terms(field, solver, particles), solver, s.t0, s.t1, s.dt, y0, args=args, saveat=s.saveat,
        stepsize_controller=s.controller, adjoint=s.adjoint, max_steps=s.max_steps, throw=False,
    )
    xs, vs = sol.ys
    lists = _neighbor_lists(field)
    lost = _stale(lists, xs) if lists else None
    return _Solved(sol.ts, xs, vs, sol.result, sol.stats["num_steps"], lost_pairs=lost)


def _keep_saved(ts, start, first, saved, kept):
    """Each save time takes the state of the last segment that started at or before it: a
    segment's saves replace the kept ones at the times `>= start` (all of them for the first
    segment)."""
    valid = (ts >= start) | first
    return jax.tree.map(lambda new, old: jnp.where(valid[:, None, None], new, old), saved, kept)


def _solve_chunks(s, field, solver, y0, args):
    """`(t1 - t0)/dt` fixed steps in chunks of `rebuild_every`, each neighbour list brought up to
    date before each chunk."""
    every = s.rebuild_every
    n_chunks = round(s.n / every)
    dtype = y0[0].dtype
    length = every * s.dt
    ts = jnp.asarray([s.t1], dtype) if s.ts is None else s.ts
    where = _neighbor_lists

    def chunk(carry, k):
        x, v, xs, vs, lists, lost, result, steps = carry
        # Rebuilt at a quarter of the skin, so a chunk has the other quarter to move in.
        lists = [nl.update(x, 0.25 * nl.skin) for nl in lists]
        f = eqx.tree_at(where, field, lists)
        start = s.t0 + k * length
        # Every chunk integrates over the same concrete interval [0, every * dt] (exactly `every`
        # steps; traced start times would round into an extra step now and then), with the
        # vector field evaluated at the true time start + t.
        term = diffrax.ODETerm(f.shifted(start))
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, length, s.dt, (x, v), args=args,
            saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=jnp.clip(ts - start, 0.0, length)), diffrax.SubSaveAt(t1=True)]),
            adjoint=s.adjoint, max_steps=s.max_steps, throw=False,
        )
        (saved_x, saved_v), (end_x, end_v) = sol.ys
        xs, vs = _keep_saved(ts, start, k == 0, (saved_x, saved_v), (xs, vs))
        # A particle further than skin/2 from where its list was built may have met one the
        # list does not hold: the chunk was too long for the skin (never silently).
        lost = lost | _stale(lists, jnp.concatenate([saved_x, end_x]))
        result = diffrax.RESULTS.where(result == diffrax.RESULTS.successful, sol.result, result)
        return (end_x[-1], end_v[-1], xs, vs, lists, lost, result, steps + sol.stats["num_steps"]), None

    blank = jnp.zeros((ts.shape[0],) + y0[0].shape, dtype)
    init = (*y0, blank, blank, where(field), jnp.zeros((), bool), diffrax.RESULTS.successful, jnp.zeros((), jnp.int32))
    (_, _, xs, vs, _, lost, result, steps), _ = jax.lax.scan(chunk, init, jnp.arange(n_chunks))
    return _Solved(ts, xs, vs, result, steps, lost_pairs=lost)


def _solve_impacts(s, field, solver, y0, args, colliders, pairs):
    """Segments between exact impacts: each solve stops at the first impact (a `diffrax.Event`
    per `(particle, collider)` of `pairs`), the impacting velocities are reset, and the next
    segment starts."""
    x0 = y0[0]
    dtype = x0.dtype
    root_finder = s.contact.root_finder
    if root_finder is None:  # as tight as the dtype allows
        tol = tolerance_for(dtype)
        root_finder = optx.Newton(rtol=tol, atol=tol)

    def cond(i, c):
        return lambda t, y, args, **kw: colliders[c].signed_distance(y[0][i])

    event = diffrax.Event(tuple(cond(i, c) for i, c in pairs), root_finder=root_finder,
                          direction=tuple(False for _ in pairs))
    ts = jnp.asarray([s.t1], dtype) if s.ts is None else s.ts
    t_end = jnp.asarray(s.t1, dtype)
    term = diffrax.ODETerm(field)

    def segment(carry, k):
        t, x, v, xs, vs, done, result, steps = carry
        sol = diffrax.diffeqsolve(
            term, solver, t, t_end, s.dt, (x, v), args=args,
            saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, t, t_end)), diffrax.SubSaveAt(t1=True)]),
            stepsize_controller=s.controller, adjoint=s.adjoint, event=event, max_steps=s.max_steps, throw=False,
        )
        (saved_x, saved_v), (end_x, end_v) = sol.ys
        t_stop = sol.ts[1][-1]
        xe, ve = end_x[-1], end_v[-1]
        kept = _keep_saved(ts, t, k == 0, (saved_x, saved_v), (xs, vs))
        xs, vs = jax.tree.map(lambda new, old: jnp.where(done, old, new), kept, (xs, vs))
        # A state that became non-finite ends the solve (its events can no longer be trusted).
        broken = ~done & ~(jnp.all(jnp.isfinite(xe)) & jnp.all(jnp.isfinite(ve)))
        impact = (sol.result == diffrax.RESULTS.event_occurred) & ~done & ~broken
        # Reset every pair whose event fired: v' = v_T - k_r v_N for the particle at its collider.
        active = jnp.zeros((len(colliders), x0.shape[0]), bool)
        for (i, c), fired in zip(pairs, sol.event_mask):
            col = colliders[c]
            nrm = col.normal(xe[i])
            vn = jnp.dot(nrm, ve[i])
            hit = impact & fired & (vn < 0)
            ve = ve.at[i].set(jnp.where(hit, ve[i] - (1.0 + col.contact.restitution) * vn * nrm, ve[i]))
            active = active.at[c, i].set(hit)
        if field.constraints is not None:
            # The hard constraints' impulses with the impacts': a body of rods bounces as a body.
            normals = jnp.stack([jax.vmap(col.normal)(xe) for col in colliders])
            ve = field.constraints.contact_impulse(xe, ve, inverse_masses(*args, dtype), normals, active)
        failed = ~done & ~impact & (sol.result != diffrax.RESULTS.successful)
        result = diffrax.RESULTS.where(failed, sol.result, result)
        result = diffrax.RESULTS.where(broken & ~failed, diffrax.RESULTS.nonfinite, result)
        steps = steps + jnp.where(done, 0, sol.stats["num_steps"])
        new = (jnp.where(done, t, t_stop), xe, ve, xs, vs, done | ~impact, result, steps)
        return new, jnp.where(impact, t_stop, jnp.inf)

    blank = jnp.full((ts.shape[0],) + x0.shape, jnp.inf, dtype)
    init = (jnp.asarray(s.t0, dtype), *y0, blank, blank, jnp.asarray(False), diffrax.RESULTS.successful,
            jnp.zeros((), jnp.int32))
    (_, _, _, xs, vs, done, result, steps), impacts = jax.lax.scan(segment, init, jnp.arange(s.contact.max_impacts))
    too_many = ~done & (result == diffrax.RESULTS.successful)
    # Too many impacts reads as an exhausted step budget; a failed segment keeps its own result.
    result = diffrax.RESULTS.where(too_many, diffrax.RESULTS.max_steps_reached, result)
    lists = _neighbor_lists(field)
    lost = _stale(lists, xs) if lists else None
    return _Solved(ts, xs, vs, result, steps, impacts=impacts, lost_pairs=lost, too_many_impacts=too_many)


# -- one way to report failures -----------------------------------------------------------------


def _finish(out: _Solved, s: _Setup, throw: bool) -> Trajectory:
    finite_t = jnp.isfinite(out.ts)[:, None, None]
    nonfinite = jnp.any(finite_t & ~(jnp.isfinite(out.x) & jnp.isfinite(out.v)))
    if out.too_many_impacts is not None:
        # A segment that did not reach t1 leaves its later saves unset (inf): not a state failure.
        nonfinite = nonfinite & ~out.too_many_impacts
    result = diffrax.RESULTS.where(nonfinite & (out.result == diffrax.RESULTS.successful), diffrax.RESULTS.nonfinite,
                                   out.result)
    lost = jnp.zeros((), bool) if out.lost_pairs is None else out.lost_pairs
    traj = Trajectory(ts=out.ts, x=out.x, v=out.v, result=result, num_steps=out.num_steps, impacts=out.impacts,
                      lost_pairs=lost, indefinite_energies=s.indefinite)
    if not throw:
        return traj
    conditions = []
    if out.lost_pairs is not None:
        conditions.append((out.lost_pairs, _failure.LOST_PAIRS))
    if out.too_many_impacts is not None:
        conditions.append((out.too_many_impacts, f"more than max_impacts={s.contact.max_impacts} impacts before t1; "
                           "raise ExactImpacts(max_impacts=), or use SoftContact() or HardContact() for resting contact"))
    # (A non-finite state is already in `result` as diffrax's `nonfinite`.)
    conditions += _failure.diffrax_conditions(result, s.max_steps, s.indefinite)
    x, v = _failure.checked((traj.x, traj.v), conditions)
    return eqx.tree_at(lambda t: (t.x, t.v), traj, (x, v))


# -- the contact model or the rebuilding chosen by name -----------------------------------------


def simulate_exact(system: System, particles: Particles, t1, dt=None, *, max_impacts: int = 8, root_finder=None,
                   **kwargs) -> Trajectory:
    r"""`simulate(system, particles, t1, dt, contact=ExactImpacts(max_impacts, root_finder), ...)`:
    exact, event-located point–collider impacts (see [`jaxparticles.ExactImpacts`][]). Takes
    every other argument of [`jaxparticles.simulate`][]. `Trajectory.impacts` holds the impact
    times `(max_impacts,)` (`inf` for the unused ones)."""
    if "contact" in kwargs:
        raise ValueError("simulate_exact: contact= is ExactImpacts(); use simulate(..., contact=) for another model")
    return simulate(system, particles, t1, dt, contact=ExactImpacts(max_impacts, root_finder), **kwargs)


def simulate_rebuilding(system: System, particles: Particles, t1, dt, *, chunk: int = 50, t0=0.0, saveat=None,
                        **kwargs) -> Trajectory:
    r"""`simulate(system, particles, t1, dt, rebuild_every=chunk, ...)`, saving by default at
    the end of each chunk of `chunk` steps (`ts` the chunk ends): every
    [`jaxparticles.NeighborList`][] in `system` is brought up to date before each chunk. Choose
    `skin` so that a particle moves less than `skin / 4` within one chunk:
    `chunk * dt * max speed < skin / 4`. Takes every other argument of
    [`jaxparticles.simulate`][]."""
    if "rebuild_every" in kwargs:
        raise ValueError("simulate_rebuilding: rebuild_every= is chunk=")
    if saveat is None:
        n = _fixed_step_count(True, concrete(t0), concrete(t1), concrete(dt))
        if n is None:
            raise ValueError("simulate_rebuilding: t0, t1 and dt must be concrete")
        chunks = max(round(n / chunk), 1)
        saveat = float(t0) + (np.arange(chunks) + 1) * (chunk * float(dt))
        saveat = np.minimum(saveat, float(t1))
    return simulate(system, particles, t1, dt, t0=t0, saveat=saveat, rebuild_every=chunk, **kwargs)
