"""A system: the forces and colliders acting on particles, and the one place forces are derived."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from ._forces.base import AbstractDirectForce, AbstractDissipation, AbstractForce, AbstractPotential
from ._hessian import AutodiffHessian, Linearisation
from ._particles import Particles, kinetic_energy
from ._solver.base import AbstractPartitionedSolver

# Solvers that only evaluate the vector field, never its Jacobian (a whitelist: implicit and
# any future Jacobian-using solvers must see a vector field that supports `jax.jvp`), besides
# the partitioned solvers that say they are explicit.
_EXPLICIT_SOLVERS = (diffrax.AbstractERK, diffrax.Euler, diffrax.SemiImplicitEuler, diffrax.ReversibleHeun)


def _explicit(solver) -> bool:
    if isinstance(solver, AbstractPartitionedSolver):
        return not solver.implicit
    return isinstance(solver, _EXPLICIT_SOLVERS)
# Adjoints that differentiate in reverse mode only. (Not BacksolveAdjoint: its own solver may
# be implicit, and would take `jax.jvp` of the vector field's vjp.)
_REVERSE_ONLY_ADJOINTS = (diffrax.RecursiveCheckpointAdjoint,)


def derive_force(forces, x, v, m, t, *, reverse_mode: bool = False) -> Float[Array, "N d"]:
    r"""The total force $f = -\partial U/\partial x - \partial D/\partial v + F_\text{direct}$
    `(N, d)` of `forces` on positions `x` and velocities `v` `(N, d)` with masses `m` `(N,)` at
    time `t`: the one place forces are derived.

    A force whose `force_kernel` organises its own gradient (pair and grid interactions) adds
    that; every other force contributes to one `jax.grad` of the summed potential energies, one
    of the summed dissipations, and its direct force."""
    kernels = [g.force_kernel() for g in forces]
    rest = [g for g, k in zip(forces, kernels) if k is None]
    potentials = [g for g in rest if isinstance(g, AbstractPotential)]
    dissipations = [g for g in rest if isinstance(g, AbstractDissipation)]
    f = jnp.zeros_like(x)
    if potentials:
        f = f - jax.grad(lambda x: sum(g.potential_energy(x, m, t) for g in potentials))(x)
    if dissipations:
        f = f - jax.grad(lambda v: sum(g.dissipation(x, v, m, t) for g in dissipations))(v)
    for g in rest:
        if isinstance(g, AbstractDirectForce):
            f = f + g.direct_force(x, v, m, t)
    for kernel in kernels:
        if kernel is not None:
            f = f + kernel(x, v, t, reverse_mode=reverse_mode)
    return f


def linearise(forces, x, v, m, t) -> Linearisation:
    r"""`forces` linearised at positions `x`, velocities `v` `(N, d)`, masses `m` `(N,)`, time
    `t`, for an implicit step: symmetric positive semi-definite approximations of the stiffness
    $\partial^2 U/\partial x^2$ and damping $\partial^2 D/\partial v^2$. A force's own
    `hessian` where it has one (pair and grid interactions: per-pair blocks, projected), the
    exact Hessians of the other potentials' and dissipations' summed energies (`jax.linearize`);
    direct forces are not in it (see `jaxparticles._hessian`)."""
    parts, potentials, dissipations = [], [], []
    for g in forces:
        h = g.hessian(x, v, t)
        if h is not None:
            parts.append(h)
            continue
        if isinstance(g, AbstractPotential):
            potentials.append(g)
        if isinstance(g, AbstractDissipation):
            dissipations.append(g)
    if potentials or dissipations:
        parts.append(AutodiffHessian.build(potentials, dissipations, x, v, m, t))
    return Linearisation(tuple(parts))


# `System`'s evaluations, each compiled as one program (called eagerly, op-by-op dispatch would
# compile every operation of every force separately); inside a user's `jit` they are inlined.
@eqx.filter_jit
def _force(field, x, v, m, t):
    return field.force(x, v, m, t)


@eqx.filter_jit
def _potential_energy(forces, x, m, t):
    return sum((f.potential_energy(x, m, t) for f in forces if isinstance(f, AbstractPotential)), jnp.zeros((), x.dtype))


@eqx.filter_jit
def _dissipation(forces, x, v, m, t):
    return sum((f.dissipation(x, v, m, t) for f in forces if isinstance(f, AbstractDissipation)), jnp.zeros((), x.dtype))


class VectorField(eqx.Module):
    r"""The phase-space vector field $(\dot x, \dot v) = (v, f/m)$ of a set of forces, prepared for
    one solve by [`jaxparticles.System.prepare`][]: a diffrax vector field `(t, y, args)` with
    `y = (x, v)` and `args = (m, free)`."""

    # None when empty: an empty tuple inside the vector field's pytree breaks
    # diffrax.BacksolveAdjoint (`eqx.tree_at` on its solver state rejects `()`).
    forces: tuple[AbstractForce, ...] | None
    # Whether pair and grid forces carry their hand-organised reverse rule (no forward mode).
    reverse_mode: bool = eqx.field(static=True)

    @property
    def velocity_dependent(self) -> bool:
        """Whether any force may depend on velocity."""
        return any(g.velocity_dependent for g in self.forces or ())

    def force(self, x, v, m, t) -> Float[Array, "N d"]:
        """Total force (N) `(N, d)`; see `derive_force`."""
        return derive_force(self.forces or (), x, v, m, t, reverse_mode=self.reverse_mode)

    def linearise(self, x, v, m, t) -> Linearisation:
        """The forces linearised at `(x, v, t)` for an implicit step; see `linearise`."""
        return linearise(self.forces or (), x, v, m, t)

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) `(N, d)`, zero where `free` `(N,)` is 0."""
        return self.force(x, v, m, t) * (free / m)[:, None]

    def __call__(self, t, y, args):
        x, v = y
        m, free = args
        return v, self.acceleration(t, x, v, m, free)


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

    # None when empty (see `VectorField.forces`).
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
        return any(f.velocity_dependent for f in self._all)

    def check(self, p: Particles) -> Float[Array, "N d"]:
        """Check every force against `p` (index ranges, dimensions); see `AbstractForce.check`.

        Raises `ValueError` for concrete bad input; returns `p.x`, wrapped in run-time checks when
        the force fields are traced."""
        x = p.x
        for f in self._all:
            x = f.check(x)
        return x

    def prepare(self, solver: diffrax.AbstractSolver | None = None, adjoint: diffrax.AbstractAdjoint | None = None,
                *, colliders: bool = True) -> VectorField:
        """The vector field for a solve with `solver` and `adjoint`: every force
        [`specialize`d][jaxparticles.AbstractForce.specialize] (what is concrete now kept
        static, before the solve traces every leaf), and, when the adjoint is reverse-only
        (`diffrax.RecursiveCheckpointAdjoint`) and the solver never differentiates the vector
        field (an explicit one), pair and grid forces with their faster hand-organised reverse
        rules. `colliders=False` leaves the colliders' soft contact out (the hard and exact
        contact models handle them themselves)."""
        reverse = isinstance(adjoint, _REVERSE_ONLY_ADJOINTS) and _explicit(solver)
        forces = self._all if colliders else self.forces
        return VectorField(tuple(f.specialize() for f in forces) or None, reverse)

    # -- what the system's state has -------------------------------------------------------------

    def _field(self) -> VectorField:
        return VectorField(self._all or None, False)

    def force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        """Total force (N) on each particle of `p` at time `t` (s), shape `(N, d)`.

        Pinned particles are included (the load their pins carry); they do not move under it."""
        x = self.check(p)
        return _force(self._field(), x, p.v, p.m, jnp.asarray(t, x.dtype))

    def potential_energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total potential energy (J) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return _potential_energy(self._all, x, p.m, jnp.asarray(t, x.dtype))

    def dissipation(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total Rayleigh dissipation function `D` (W/2) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return _dissipation(self._all, x, p.v, p.m, jnp.asarray(t, x.dtype))

    def energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total mechanical energy, kinetic plus potential (J), of `p` at time `t`."""
        return kinetic_energy(p) + self.potential_energy(p, t)

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) for state `(x, v)` `(N, d)`, masses `m` `(N,)`; zero where `free` is 0."""
        return self._field().acceleration(t, x, v, m, free)

    def vector_field(self, t, y, args):
        r"""The phase-space derivative $(\dot x, \dot v) = (v, f/m)$ as a diffrax vector field.

        **Arguments:**

        - `t`: time (s).
        - `y`: the state `(x, v)`, each `(N, d)`.
        - `args`: `(m, free)`: masses `(N,)` and the free mask `(N,)` (`Particles.free`).

        Use with `diffrax.ODETerm(system.vector_field)` and `args=(p.m, p.free)`.
        """
        return self._field()(t, y, args)
