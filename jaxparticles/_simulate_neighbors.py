"""`simulate_rebuilding`: a simulation whose neighbour lists are kept valid between chunks."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu

from ._neighbors import NeighborList
from ._particles import Particles
from ._solver.symplectic_euler import SymplecticEuler
from ._trajectory import Trajectory


def _is_nl(node):
    return isinstance(node, NeighborList)


def simulate_rebuilding(system, particles: Particles, t1, dt, *, chunk: int = 50, t0=0.0, **simulate_kwargs) -> Trajectory:
    r"""A fixed-step simulation in chunks of `chunk` steps of `dt` (s), with every
    [`jaxparticles.NeighborList`][] in `system` brought up to date before each chunk
    (rebuilt when a particle has moved more than `skin / 4` since the last build), so no contact
    pair is missed. Raises (also under `jit`) if a list overflowed its capacities at any rebuild, or a
    particle moved more than `skin / 2` within one chunk (the list could then miss a pair).

    `t1 - t0` must be a whole number of chunks of `chunk * dt`. Returns a
    [`jaxparticles.Trajectory`][] of the states at the end of each chunk (`ts` the chunk ends).
    Choose `skin` so that a particle moves less than `skin / 4` within one chunk:
    `chunk * dt * max speed < skin / 4`. Takes `solver=` (default
    [`jaxparticles.SymplecticEuler`][]; [`jaxparticles.VelocityVerlet`][] or an explicit diffrax
    solver) and `adjoint=`; gradients flow through the chunks.
    """
    n_chunks = round((float(t1) - float(t0)) / (chunk * float(dt)))
    if n_chunks < 1 or abs(n_chunks * chunk * float(dt) - (float(t1) - float(t0))) > 1e-9 * max(1.0, abs(float(t1))):
        raise ValueError(f"simulate_rebuilding: t1 - t0 = {float(t1) - float(t0)} is not a whole number of chunks of chunk * dt = {chunk * float(dt)}")

    solver = simulate_kwargs.pop("solver", None) or SymplecticEuler()
    adjoint = simulate_kwargs.pop("adjoint", None) or diffrax.RecursiveCheckpointAdjoint()
    if simulate_kwargs:
        raise ValueError(f"simulate_rebuilding: unexpected arguments {sorted(simulate_kwargs)} (it takes solver= and adjoint=)")
    if isinstance(getattr(solver, "term_structure", None), (tuple, list)):
        raise ValueError("simulate_rebuilding: split solvers (diffrax.SemiImplicitEuler) are not supported; use "
                         "jaxparticles.SymplecticEuler() or jaxparticles.VelocityVerlet()")
    system.check(particles)
    where = lambda s: [n for n in jtu.tree_leaves(s, is_leaf=_is_nl) if _is_nl(n)]
    lists = where(system)

    def step(carry, k):
        x, v, lists, overflow = carry
        # Rebuilt at a quarter of the skin, so a chunk has the other quarter to move in.
        lists = [n.update(x, 0.25 * n.skin) for n in lists]
        sys = eqx.tree_at(where, system, lists) if lists else system
        for n in lists:
            overflow = overflow | n.overflow
        start = t0 + k * chunk * dt
        # Every chunk integrates over the same concrete interval [0, chunk * dt] (exactly
        # `chunk` steps; traced start times would round into an extra step now and then), with
        # the vector field evaluated at the true time start + t.
        term = diffrax.ODETerm(lambda t, y, args: sys.vector_field(t + start, y, args))
        sol = diffrax.diffeqsolve(term, solver, 0.0, chunk * dt, dt, (x, v), args=(particles.m, particles.free),
                                  saveat=diffrax.SaveAt(t1=True), adjoint=adjoint, max_steps=chunk + 1, throw=False)
        traj = Trajectory(ts=sol.ts, x=sol.ys[0], v=sol.ys[1], result=sol.result, num_steps=sol.stats["num_steps"])
        # A particle that went further than skin/2 from where its list was built may have met
        # one the list does not hold: the chunk was too long for the skin (never silently).
        for n in lists:
            overflow = overflow | n.needs_rebuild(traj.x[-1])
        ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(traj.x[-1])) & jnp.all(jnp.isfinite(traj.v[-1]))
        return (traj.x[-1], traj.v[-1], lists, overflow), (traj.x[-1], traj.v[-1], traj.num_steps, ok)

    init = (particles.x, particles.v, lists, jnp.zeros((), bool))
    (_, _, _, overflow), (xs, vs, steps, ok) = jax.lax.scan(step, init, jnp.arange(n_chunks))
    xs = eqx.error_if(xs, ~jnp.all(ok), "simulate_rebuilding: a chunk failed or the state became non-finite; "
                      "reduce dt (explicit steps need dt < 2 sqrt(m/k) for the stiffest spring or contact)")
    xs = eqx.error_if(xs, overflow, "simulate_rebuilding: contact pairs may have been lost: a neighbour list "
                      "overflowed its capacities, or a particle moved more than skin/2 within one chunk. Build the "
                      "list with jaxparticles.neighbor_list(..., skin=, capacity=, cell_capacity=) larger, or use a "
                      "smaller chunk")
    ts = t0 + (jnp.arange(n_chunks) + 1) * chunk * dt
    return Trajectory(ts=ts.astype(xs.dtype), x=xs, v=vs, result=diffrax.RESULTS.successful, num_steps=jnp.sum(steps))
