"""A system: the forces and colliders acting on particles, and the one place forces are derived."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from ._forces.base import (
    AbstractDirectForce,
    AbstractDissipation,
    AbstractForce,
    AbstractGridInteraction,
    AbstractPairInteraction,
    AbstractPotential,
    grid_region,
)
from ._forces.field import ForceField
from ._particles import Particles


def is_velocity_dependent(force: AbstractForce) -> bool:
    """Whether `force` may depend on velocity: dissipations and direct forces (but a
    `ForceField`, which is `fn(x, t)`)."""
    return isinstance(force, (AbstractDissipation, AbstractDirectForce)) and not isinstance(force, ForceField)


class System(eqx.Module):
    r"""The forces (and colliders) acting on a set of particles.

    Every force is derived here, and only here, from what the force objects declare:

    $$f = -\frac{\partial U}{\partial x} - \frac{\partial D}{\partial v} + F_\text{direct},$$

    with $U$ the summed potential energies, $D$ the summed dissipation functions and
    $F_\text{direct}$ the summed direct forces. Both gradients are taken with `jax.grad`.

    **Arguments:**

    - `forces`: a sequence of [`jaxparticles.AbstractForce`][]s, e.g. `Gravity`, `Drag`,
        `Springs`, `ForceField`, `Potential`, `Constraint`.
    - `colliders`: a sequence of colliders. A collider contributes through the same interface as
        a force (a contact energy, a damping/friction dissipation). Default: none.

    A `System` is a pytree: its float fields (stiffness, damping, g, …) are leaves that
    `jax.grad`, `jax.vmap` and optimisers see; index arrays ride along as integer leaves.
    """

    # Stored as None when empty: an empty tuple inside the vector field's pytree breaks
    # diffrax.BacksolveAdjoint (diffrax 0.7: `eqx.tree_at` on its solver state rejects `()`).
    _forces: tuple[AbstractForce, ...] | None
    _colliders: tuple[AbstractForce, ...] | None

    def __init__(self, forces=(), colliders=()):
        forces = (forces,) if isinstance(forces, AbstractForce) else tuple(forces)
        colliders = (colliders,) if isinstance(colliders, AbstractForce) else tuple(colliders)
        for field, items in (("forces", forces), ("colliders", colliders)):
            for i, f in enumerate(items):
                if not isinstance(f, AbstractForce):
                    raise ValueError(
                        f"System.{field}[{i}]: expected a jaxparticles force (an AbstractForce), "
                        f"got {type(f).__name__}"
                    )
        self._forces, self._colliders = forces or None, colliders or None

    @property
    def forces(self) -> tuple[AbstractForce, ...]:
        """The forces, a tuple."""
        return self._forces or ()

    @property
    def colliders(self) -> tuple[AbstractForce, ...]:
        """The colliders, a tuple."""
        return self._colliders or ()

    @property
    def _all(self):
        return self.forces + self.colliders

    @property
    def velocity_dependent(self) -> bool:
        """Whether any force may depend on velocity (dissipations, user direct forces).

        A solver that updates velocities without seeing them (`diffrax.SemiImplicitEuler`)
        would silently drop such a force."""
        return any(is_velocity_dependent(f) for f in self._all)

    def check(self, p: Particles) -> Float[Array, "N d"]:
        """Check every force against `p` (index ranges, dimensions); see `AbstractForce.check`.

        Raises `ValueError` for concrete bad input; returns `p.x`, wrapped in run-time checks when
        the force fields are traced."""
        x = p.x
        for f in self._all:
            x = f.check(x)
        return x

    # -- the one place forces are derived -------------------------------------------------------

    def _potential(self, x, m, t):
        return sum((f.potential_energy(x, m, t) for f in self._all if isinstance(f, AbstractPotential)), jnp.zeros((), x.dtype))

    def _dissipation(self, x, v, m, t):
        return sum((f.dissipation(x, v, m, t) for f in self._all if isinstance(f, AbstractDissipation)), jnp.zeros((), x.dtype))

    def _force(self, x, v, m, t):
        pair = [g for g in self._all if isinstance(g, AbstractPairInteraction)]
        grid = [g for g in self._all if isinstance(g, AbstractGridInteraction)]
        rest = [g for g in self._all if not isinstance(g, (AbstractPairInteraction, AbstractGridInteraction))]
        f = jnp.zeros_like(x)
        if any(isinstance(g, AbstractPotential) for g in rest):
            potential = lambda x: sum(g.potential_energy(x, m, t) for g in rest if isinstance(g, AbstractPotential))
            f = f - jax.grad(potential)(x)
        if any(isinstance(g, AbstractDissipation) for g in rest):
            dissipation = lambda v: sum(g.dissipation(x, v, m, t) for g in rest if isinstance(g, AbstractDissipation))
            f = f - jax.grad(dissipation)(v)
        for g in rest:
            if isinstance(g, AbstractDirectForce):
                f = f + g.direct_force(x, v, m, t)
        for g in pair:
            f = f + _pair_force(g, x, v, t)
        for g in grid:
            f = f + _grid_force(g, x, v, t)
        return f

    # -- public ---------------------------------------------------------------------------------

    def force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        """Total force (N) on each particle of `p` at time `t` (s), shape `(N, d)`.

        Pinned particles are included (the load their pins carry); they do not move under it."""
        x = self.check(p)
        return self._force(x, p.v, p.m, jnp.asarray(t, x.dtype))

    def potential_energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total potential energy (J) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return self._potential(x, p.m, jnp.asarray(t, x.dtype))

    def dissipation(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total Rayleigh dissipation function `D` (W/2) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return self._dissipation(x, p.v, p.m, jnp.asarray(t, x.dtype))

    def energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total mechanical energy, kinetic plus potential (J), of `p` at time `t`."""
        from ._particles import kinetic_energy

        return kinetic_energy(p) + self.potential_energy(p, t)

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) for state `(x, v)` `(N, d)`, masses `m` `(N,)`; zero where `free` is 0."""
        return self._force(x, v, m, t) * (free / m)[:, None]

    def vector_field(self, t, y, args):
        r"""The phase-space derivative $(\dot x, \dot v) = (v, f/m)$ as a diffrax vector field.

        **Arguments:**

        - `t`: time (s).
        - `y`: the state `(x, v)`, each `(N, d)`.
        - `args`: `(m, free)`: masses `(N,)` and the free mask `(N,)` (`Particles.free`).

        Use with `diffrax.ODETerm(system.vector_field)` and `args=(p.m, p.free)`.
        """
        x, v = y
        m, free = args
        return v, self.acceleration(t, x, v, m, free)


def _pair_force(g, x, v, t):
    """`-∂(U + D)/∂(x, v)` of a pair interaction: per-pair gradients with respect to each pair's
    own separation and relative velocity, then scalar scatters per component."""
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    l, l_dot = x[i] - x[j], v[i] - v[j]
    grad_l = jax.grad(lambda l: jnp.sum(g.pair_energy(l, t)))(l)
    if is_velocity_dependent(g):
        grad_l = grad_l + jax.grad(lambda l_dot: jnp.sum(g.pair_dissipation(l, l_dot, t)))(l_dot)
    n = x.shape[0]
    # Two scalar segment sums per component (faster here than one over the concatenated ends).
    return jnp.stack([jax.ops.segment_sum(grad_l[:, k], j, n) - jax.ops.segment_sum(grad_l[:, k], i, n) for k in range(x.shape[1])], axis=1)


def _grid_force(g, x, v, t):
    """`-∂(U + D)/∂(x, v)` of a grid interaction: per-pair gradients with respect to each pair's
    own separation, added into the two shifted slices of a `(d, *shape)` force grid (in place),
    then back to `(N, d)`. (`jax.grad` of the slices themselves gives a sum of pads, which
    XLA:CPU fused into one slow loop: 3-5x slower.)"""
    X, V = g.to_grid(x), g.to_grid(v)
    F = jnp.zeros_like(X)
    damped = is_velocity_dependent(g)
    for k, (off, l, l_dot) in enumerate(zip(g.offsets, g.separations(X), g.separations(V))):
        grad_l = jax.grad(lambda l: jnp.sum(g.pair_energy(k, l, t)))(l)
        if damped:
            grad_l = grad_l + jax.grad(lambda l_dot: jnp.sum(g.pair_dissipation(k, l, l_dot, t)))(l_dot)
        a, b = grid_region(g.shape, off)
        F = F.at[(slice(None),) + a].add(-grad_l).at[(slice(None),) + b].add(grad_l)
    return F.reshape(x.shape[1], x.shape[0]).T
