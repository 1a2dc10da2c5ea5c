"""A system: the forces, colliders and hard constraints acting on particles."""

import diffrax
import equinox as eqx
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float, Scalar

from ._constraints import ConstraintSet, HardConstraint
from ._forces.base import AbstractForce
from ._particles import Particles, kinetic_energy
from ._solver.base import evaluates_only
from ._vector_field import VectorField, dissipation, potential_energy

# Adjoints that differentiate in reverse mode only. (Not BacksolveAdjoint: its own solver may
# be implicit, and would take `jax.jvp` of the vector field's vjp.)
_REVERSE_ONLY_ADJOINTS = (diffrax.RecursiveCheckpointAdjoint,)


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
    - `constraints`: a sequence of [`jaxparticles.HardConstraint`][]s, held by Lagrange
        multipliers (Witkin's constrained dynamics; see `jaxparticles._constraints`). Their
        force is part of the vector field, so every solver and contact model sees it. Default:
        none.
    - `constraint_solver`: the lineax solver of the multipliers' system $J W J^\top \lambda = b$.
        Default `None`: `lineax.SVD()` (dense; a least-squares, minimum-norm $\lambda$ for
        redundant constraints) up to 128 scalar constraints; beyond them matrix-free:
        `lineax.CG` at sqrt(eps) relative tolerance, preconditioned by `J W Jᵀ`'s own band,
        for one constraint object that is a chain (rows that share particles at most 8 apart,
        as a rope's links: a rope is never redundant); else `lineax.LSMR` (eps^(3/4)
        tolerances, at most 1e-6) on the factor $J W^{1/2}$: the least-squares, minimum-norm
        $\lambda$, also for redundant constraints that cannot all hold (a flat braced sheet
        bending out of its plane). Iterative solves take at most 10 iterations per scalar
        constraint. A `lineax.LSMR` passed is used on the factor too; a `lineax.CG` passed is
        preconditioned by the band where there is one. The constraints guide gives the reasons.

    A `System` is a pytree: its float fields (stiffness, damping, g, …) are leaves that
    `jax.grad`, `jax.vmap` and optimisers see; index arrays ride along as integer leaves.
    """

    # None when empty (see `VectorField.forces`).
    _forces: tuple[AbstractForce, ...] | None
    _colliders: tuple[AbstractForce, ...] | None
    _constraints: tuple[HardConstraint, ...] | None
    constraint_solver: object = eqx.field(static=True)

    def __init__(self, forces=(), colliders=(), constraints=(), constraint_solver=None):
        forces = (forces,) if isinstance(forces, AbstractForce) else tuple(forces)
        colliders = (colliders,) if isinstance(colliders, AbstractForce) else tuple(colliders)
        constraints = (constraints,) if isinstance(constraints, HardConstraint) else tuple(constraints)
        for field, items in (("forces", forces), ("colliders", colliders)):
            for i, f in enumerate(items):
                if not isinstance(f, AbstractForce):
                    raise ValueError(
                        f"System.{field}[{i}]: expected a jaxparticles force (an AbstractForce), "
                        f"got {type(f).__name__}"
                    )
        for i, h in enumerate(constraints):
            if not isinstance(h, HardConstraint):
                raise ValueError(f"System.constraints[{i}]: expected a jaxparticles.HardConstraint, got "
                                 f"{type(h).__name__} (a penalty jaxparticles.Constraint is a force: "
                                 "put it in forces)")
        if constraint_solver is not None and not isinstance(constraint_solver, lx.AbstractLinearSolver):
            raise ValueError(f"System.constraint_solver: expected a lineax solver, got {type(constraint_solver).__name__}")
        self._forces, self._colliders = forces or None, colliders or None
        self._constraints, self.constraint_solver = constraints or None, constraint_solver

    @property
    def forces(self) -> tuple[AbstractForce, ...]:
        """The forces, a tuple."""
        return self._forces or ()

    @property
    def colliders(self) -> tuple[AbstractForce, ...]:
        """The colliders, a tuple."""
        return self._colliders or ()

    @property
    def constraints(self) -> tuple[HardConstraint, ...]:
        """The hard constraints, a tuple."""
        return self._constraints or ()

    @property
    def _all(self):
        return self.forces + self.colliders

    @property
    def velocity_dependent(self) -> bool:
        """Whether any force may depend on velocity (dissipations, user direct forces).

        A solver that updates velocities without seeing them (`diffrax.SemiImplicitEuler`)
        would silently drop such a force). Hard constraints are: their force depends on velocity."""
        return bool(self.constraints) or any(f.velocity_dependent for f in self._all)

    def check(self, p: Particles) -> Float[Array, "N d"]:
        """Check every force against `p` (index ranges, dimensions); see `AbstractForce.check`.

        Raises `ValueError` for concrete bad input; returns `p.x`, wrapped in run-time checks when
        the force fields are traced."""
        x = p.x
        for f in self._all:
            x = f.check(x)
        for h in self.constraints:
            x = h.check(x)
            if p.pinned is not None:
                h.check_consistent(x, p.pinned)
        return x

    def prepare(self, solver: diffrax.AbstractSolver | None = None, adjoint: diffrax.AbstractAdjoint | None = None,
                *, colliders: bool = True) -> VectorField:
        """The vector field for a solve with `solver` and `adjoint`: every force
        [`specialize`d][jaxparticles.AbstractForce.specialize] (what is concrete now kept
        static, before the solve traces every leaf), and, when the adjoint is reverse-only
        (`diffrax.RecursiveCheckpointAdjoint`) and the solver never differentiates the vector
        field (an explicit one, or an implicit step's linearised solve), pair and grid forces
        and their linearisations' blocks with their faster hand-organised reverse rules. `colliders=False` leaves the colliders' soft contact out (the hard and exact
        contact models handle them themselves)."""
        reverse = isinstance(adjoint, _REVERSE_ONLY_ADJOINTS) and evaluates_only(solver)
        forces = self._all if colliders else self.forces
        return VectorField(tuple(f.specialize() for f in forces) or None, reverse, self._constraint_set())

    # -- what the system's state has -------------------------------------------------------------

    def _constraint_set(self) -> ConstraintSet | None:
        return None if self._constraints is None else ConstraintSet(self._constraints, self.constraint_solver)

    def _field(self) -> VectorField:
        return VectorField(self._all or None, False, self._constraint_set())

    def force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        """Total force (N) on each particle of `p` at time `t` (s), shape `(N, d)`.

        Pinned particles are included (the load their pins carry); they do not move under it."""
        x = self.check(p)
        return self._field().force(x, p.v, p.m, jnp.asarray(t, x.dtype))

    def constraint_force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        r"""The hard constraints' force $\hat Q = J^\top \lambda$ (N) on each particle of `p` at
        time `t` (s), `(N, d)`: what holds the constraints against the applied forces
        ([`jaxparticles.System.force`][]). Zeros without constraints."""
        x = self.check(p)
        return self._field().constraint_force(x, p.v, p.m, p.free, jnp.asarray(t, x.dtype))

    def multipliers(self, p: Particles, t: Scalar = 0.0) -> tuple[Array, ...]:
        r"""The Lagrange multipliers $\lambda$ of `p` at time `t` (s), one array per
        [`jaxparticles.HardConstraint`][], shaped like its `values` (`(M, ...)` for `(M, k)`
        indices). Units: N per unit of `c`. A constraint's force on its particles is
        $\lambda\, \partial c/\partial x$: for a `Distance` rod $\lambda = -T$, with $T$ (N) its
        tension (the pull on the first particle is $\lambda \hat u$, $\hat u$ pointing from
        the second particle to the first)."""
        x = self.check(p)
        return self._field().multipliers(x, p.v, p.m, p.free, jnp.asarray(t, x.dtype))

    def potential_energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total potential energy (J) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return potential_energy(self._all, x, p.m, jnp.asarray(t, x.dtype))

    def dissipation(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total Rayleigh dissipation function `D` (W/2) of `p` at time `t`, a scalar."""
        x = self.check(p)
        return dissipation(self._all, x, p.v, p.m, jnp.asarray(t, x.dtype))

    def energy(self, p: Particles, t: Scalar = 0.0) -> Scalar:
        """Total mechanical energy, kinetic plus potential (J), of `p` at time `t`."""
        return kinetic_energy(p) + self.potential_energy(p, t)

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) for state `(x, v)` `(N, d)`, masses `m` `(N,)`; zero where `free` is 0."""
        return self._field().acceleration(t, x, v, m, free)

    @property
    def vector_field(self) -> VectorField:
        r"""The phase-space derivative $(\dot x, \dot v) = (v, f/m)$ as a diffrax vector field
        (a [`jaxparticles.VectorField`][]), called as `system.vector_field(t, y, args)`:

        - `t`: time (s).
        - `y`: the state `(x, v)`, each `(N, d)`.
        - `args`: `(m, free)`: masses `(N,)` and the free mask `(N,)` (`Particles.free`).

        Use with `diffrax.ODETerm(system.vector_field)` and `args=(p.m, p.free)`; for a solve
        with a given solver and adjoint, `system.prepare(solver, adjoint)` is the same field
        with each force specialised for it.
        """
        return self._field()
