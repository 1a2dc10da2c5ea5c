"""Exact, event-located impacts: integrate to each impact, reset the velocity, continue."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._colliders.base import AbstractCollider
from ._particles import Particles
from ._simulate import _error_if_kept, _saveat
from ._system import System
from ._trajectory import Trajectory
from ._validation import concrete


def simulate_exact(
    system: System,
    particles: Particles,
    t1,
    dt=None,
    *,
    t0=0.0,
    saveat=None,
    max_impacts: int = 8,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    root_finder=None,
    throw: bool = True,
) -> Trajectory:
    r"""Simulate with exact point–collider impacts: the lecture's restitution law applied at the
    exact moment of contact, found by a root finder.

    Between impacts the system's forces (not its colliders' soft contact) are integrated by
    `diffrax.diffeqsolve` with a `diffrax.Event` per (particle, collider) pair that fires when the
    signed distance crosses zero downwards. At an impact the velocity is reset,
    $v' = v_T - k_r v_N$ ($k_r$ the collider's `restitution`), and integration continues from
    there, inside one `lax.scan` over at most `max_impacts` segments.

    Gradients flow through the impact times by the implicit function theorem (the root find is
    differentiated implicitly: $\partial t^*/\partial\theta = -(\nabla d\cdot\partial x/\partial\theta)
    / (\nabla d\cdot v)$) and through the reset, so e.g. the derivative of a bounce's apex with
    respect to the drop height or $k_r$ is exact.

    **Arguments:** as [`jaxparticles.simulate`][], plus

    - `max_impacts`: the most impacts (segments) simulated. Reaching it before `t1` is an error
        (or, with `throw=False`, the trajectory stops there and `result` says so): a ball with
        $k_r < 1$ bounces infinitely often in finite time, so resting contact needs the soft
        model or [`jaxparticles.HardContactEuler`][].
    - `solver`: default `diffrax.Tsit5()`; `stepsize_controller`: default
        `diffrax.PIDController(rtol=1e-8, atol=1e-8)`; `root_finder`: default
        `optimistix.Newton` with tolerances 1e-10 (float64) or 1e-5 (float32).

    **Returns:** a [`jaxparticles.Trajectory`][] whose `impacts` holds the impact times `(K,)`
    (`inf` for the unused ones).
    """
    if not isinstance(system, System) or not isinstance(particles, Particles):
        raise ValueError("simulate_exact: expected a jaxparticles.System and jaxparticles.Particles")
    colliders = [c for c in system.colliders if isinstance(c, AbstractCollider)]
    if not colliders:
        raise ValueError("simulate_exact: the system has no colliders, so there are no impacts to locate; use simulate")
    if int(max_impacts) < 1:
        raise ValueError(f"simulate_exact: max_impacts must be >= 1, got {max_impacts}")
    solver = diffrax.Tsit5() if solver is None else solver
    controller = diffrax.PIDController(rtol=1e-8, atol=1e-8) if stepsize_controller is None else stepsize_controller
    x0 = system.check(particles)
    if root_finder is None:  # as tight as the dtype allows
        tol = 1e-10 if x0.dtype == jnp.float64 else 1e-5
        root_finder = optx.Newton(rtol=tol, atol=tol)
    ts = _saveat(jnp.asarray([t1]) if saveat is None else saveat, t0, t1, x0.dtype).subs.ts
    free = particles.free
    args = (particles.m, free)
    term = diffrax.ODETerm(System(forces=system.forces).vector_field)
    n = particles.n
    pairs = [(i, c) for c in range(len(colliders)) for i in range(n)]
    free_now = concrete(free) if particles.pinned is None else concrete(particles.pinned)
    if free_now is not None and particles.pinned is not None:
        pairs = [(i, c) for i, c in pairs if not free_now[i]]

    def cond(i, c):
        return lambda t, y, args, **kw: colliders[c].signed_distance(y[0][i])

    event = diffrax.Event(tuple(cond(i, c) for i, c in pairs), root_finder=root_finder,
                          direction=tuple(False for _ in pairs))

    dtype = x0.dtype
    t_end = jnp.asarray(t1, dtype)

    def segment(carry, _):
        t, x, v, xs, vs, done = carry
        sol = diffrax.diffeqsolve(
            term, solver, t, t_end, dt, (x, v), args=args,
            saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, t, t_end)), diffrax.SubSaveAt(t1=True)]),
            stepsize_controller=controller,
            event=event, max_steps=4096, throw=False,
        )
        (saved_x, saved_v), (end_x, end_v) = sol.ys
        t_stop = sol.ts[1][-1]
        xe, ve = end_x[-1], end_v[-1]
        valid = (ts >= t) & (ts <= t_stop) & ~done
        xs = jnp.where(valid[:, None, None], saved_x, xs)
        vs = jnp.where(valid[:, None, None], saved_v, vs)
        impact = (sol.result == diffrax.RESULTS.event_occurred) & ~done
        # Reset every pair whose event fired: v' = v_T - k_r v_N for the particle at its collider.
        for (i, c), fired in zip(pairs, sol.event_mask):
            col = colliders[c]
            nrm = col.normal(xe[i])
            vn = jnp.dot(nrm, ve[i])
            hit = impact & fired & (vn < 0)
            ve = ve.at[i].set(jnp.where(hit, ve[i] - (1.0 + col.contact.restitution) * vn * nrm, ve[i]))
        failed = ~done & ~impact & (sol.result != diffrax.RESULTS.successful)
        new_done = done | ~impact
        return (jnp.where(done, t, t_stop), xe, ve, xs, vs, new_done), (jnp.where(impact, t_stop, jnp.inf), failed, sol.result)

    xs0 = jnp.full((ts.shape[0],) + x0.shape, jnp.inf, dtype)
    init = (jnp.asarray(t0, dtype), x0, particles.v, xs0, xs0, jnp.asarray(False))
    (_, _, _, xs, vs, done), (impacts, failed, seg_results) = jax.lax.scan(segment, init, None, length=int(max_impacts))
    # Too many impacts reads as an exhausted step budget; a failed segment keeps its own result.
    result = diffrax.RESULTS.where(done, diffrax.RESULTS.successful, diffrax.RESULTS.max_steps_reached)
    first_failure = jax.tree_util.tree_map(lambda a: a[jnp.argmax(failed)], seg_results)
    result = diffrax.RESULTS.where(jnp.any(failed), first_failure, result)
    traj = Trajectory(ts=ts, x=xs, v=vs, result=result, num_steps=jnp.sum(jnp.isfinite(impacts)), impacts=impacts)
    if throw:
        msgs = (
            f"jaxparticles.simulate_exact: more than max_impacts={int(max_impacts)} impacts before t1; raise "
            "max_impacts, or use the soft model or HardContactEuler for resting contact",
            "jaxparticles.simulate_exact: a segment between impacts failed (step budget or solver error); "
            "loosen the tolerances or shorten t1; throw=False returns the failure in Trajectory.result",
        )
        x = _error_if_kept(traj.x, ~done | jnp.any(failed), jnp.where(jnp.any(failed), 1, 0), msgs)
        traj = eqx.tree_at(lambda tr: tr.x, traj, x)
    return traj
