"""A system: the forces and colliders acting on particles, and the one place forces are derived."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float, Scalar

from . import _constraints
from ._constraints import HardConstraint
from ._forces.base import AbstractDirectForce, AbstractDissipation, AbstractForce, AbstractPotential
from ._hessian import AutodiffHessian, Linearisation
from ._particles import Particles, kinetic_energy
from ._solver.base import evaluates_only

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


def linearise(forces, x, v, m, t, *, reverse_mode: bool = False) -> Linearisation:
    r"""`forces` linearised at positions `x`, velocities `v` `(N, d)`, masses `m` `(N,)`, time
    `t`, for an implicit step: symmetric positive semi-definite approximations of the stiffness
    $\partial^2 U/\partial x^2$ and damping $\partial^2 D/\partial v^2$. A force's own
    `hessian` where it has one (pair and grid interactions: per-pair blocks, projected), the
    exact Hessians of the other potentials' and dissipations' summed energies (`jax.linearize`);
    direct forces are not in it (see `jaxparticles._hessian`). With `reverse_mode`, pair and
    grid interactions' blocks carry their reverse rules (no forward mode)."""
    parts, potentials, dissipations = [], [], []
    for g in forces:
        h = g.hessian(x, v, t, reverse_mode=reverse_mode)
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


def _inverse_masses(x, m, free):
    """`W`'s diagonal `(N,)` (1/kg): `1/m` on free particles, 0 on pinned ones."""
    return jnp.asarray(free, x.dtype) / m


def _constraints_on(field, x, v, m, free, f):
    """The hard constraints' force `(N, d)` (N) against the applied forces `f`."""
    w = _inverse_masses(x, m, free)
    return _constraints.constraint_force(field.constraints, field.constraint_solver, x, v, f, w)


@eqx.filter_jit
def _constraint_force(field, x, v, m, free, t):
    if not field.constraints:
        return jnp.zeros_like(x)
    return _constraints_on(field, x, v, m, free, field.force(x, v, m, t))


# Also a compiled-program boundary inside a solve: diffrax and optimistix trace a step, and so
# the forces, several times (to find which parts of their state are traced, then in their
# loops), and `grad` again; a jitted force is traced once for all of them.
@eqx.filter_jit
def _total_force(field, x, v, m, free, t):
    f = field.force(x, v, m, t)
    return f + _constraints_on(field, x, v, m, free, f) if field.constraints else f


@eqx.filter_jit
def _acceleration(field, x, v, m, free, t):
    w = _inverse_masses(x, m, free)
    f = field.force(x, v, m, t)
    if not field.constraints:
        return f * w[:, None]
    return f * w[:, None] + _constraints.constraint_acceleration(field.constraints, field.constraint_solver, x, v, f, w)


@eqx.filter_jit
def _multipliers(field, x, v, m, free, t):
    if not field.constraints:
        return ()
    w = _inverse_masses(x, m, free)
    return _constraints.multipliers(field.constraints, field.constraint_solver, x, v, field.force(x, v, m, t), w)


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
    # Whether pair and grid forces and their linearisations' blocks carry their hand-organised
    # reverse rules (no forward mode).
    reverse_mode: bool = eqx.field(static=True)
    # Hard constraints (None when there are none) and the lineax solver of their multipliers.
    constraints: tuple[HardConstraint, ...] | None = None
    constraint_solver: object = eqx.field(static=True, default=None)

    @property
    def velocity_dependent(self) -> bool:
        """Whether any force may depend on velocity."""
        return any(g.velocity_dependent for g in self.forces or ())

    def force(self, x, v, m, t) -> Float[Array, "N d"]:
        """Total force (N) `(N, d)`; see `derive_force`."""
        return derive_force(self.forces or (), x, v, m, t, reverse_mode=self.reverse_mode)

    def linearise(self, x, v, m, t) -> Linearisation:
        """The forces linearised at `(x, v, t)` for an implicit step; see `linearise`."""
        return linearise(self.forces or (), x, v, m, t, reverse_mode=self.reverse_mode)

    def total_force(self, x, v, m, free, t) -> Float[Array, "N d"]:
        r"""The applied forces plus the hard constraints' force $J^\top \lambda$ (N) `(N, d)`;
        `free` `(N,)` (1 free, 0 pinned: a pinned particle has infinite mass for the
        multipliers)."""
        return _total_force(self, x, v, m, free, t)

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) `(N, d)` of the applied and constraint forces, zero where `free` `(N,)`
        is 0."""
        return _acceleration(self, x, v, m, free, t)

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
    - `constraints`: a sequence of [`jaxparticles.HardConstraint`][]s, held by Lagrange
        multipliers (Witkin's constrained dynamics; see `jaxparticles._constraints`). Their
        force is part of the vector field, so every solver and contact model sees it. Default:
        none.
    - `constraint_solver`: the lineax solver of the multipliers' system $J W J^\top \lambda = b$.
        Default `None`: `lineax.SVD()` (dense; a least-squares, minimum-norm $\lambda$ for
        redundant constraints) up to 128 scalar constraints; beyond them matrix-free:
        `lineax.CG` at sqrt(eps) relative tolerance, preconditioned by `J W Jᵀ`'s own band,
        for one constraint object that is a chain (rows that share particles at most 8 apart,
        as a rope's links); else `lineax.LSMR` (eps^(3/4) tolerances, at most 1e-6) on the
        factor $J W^{1/2}$: the least-squares, minimum-norm $\lambda$, also for redundant
        constraints that cannot all hold. A `lineax.LSMR` passed is used on the factor too.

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
        return VectorField(tuple(f.specialize() for f in forces) or None, reverse, self._constraints,
                           self.constraint_solver)

    # -- what the system's state has -------------------------------------------------------------

    def _field(self) -> VectorField:
        return VectorField(self._all or None, False, self._constraints, self.constraint_solver)

    def force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        """Total force (N) on each particle of `p` at time `t` (s), shape `(N, d)`.

        Pinned particles are included (the load their pins carry); they do not move under it."""
        x = self.check(p)
        return _force(self._field(), x, p.v, p.m, jnp.asarray(t, x.dtype))

    def constraint_force(self, p: Particles, t: Scalar = 0.0) -> Float[Array, "N d"]:
        r"""The hard constraints' force $\hat Q = J^\top \lambda$ (N) on each particle of `p` at
        time `t` (s), `(N, d)`: what holds the constraints against the applied forces
        ([`jaxparticles.System.force`][]). Zeros without constraints."""
        x = self.check(p)
        return _constraint_force(self._field(), x, p.v, p.m, p.free, jnp.asarray(t, x.dtype))

    def multipliers(self, p: Particles, t: Scalar = 0.0) -> tuple[Array, ...]:
        r"""The Lagrange multipliers $\lambda$ of `p` at time `t` (s), one array per
        [`jaxparticles.HardConstraint`][], shaped like its `values` (`(M, ...)` for `(M, k)`
        indices). Units: N per unit of `c`. A constraint's force on its particles is
        $\lambda\, \partial c/\partial x$: for a `Distance` rod $\lambda = -T$, with $T$ (N) its
        tension (the pull on the first particle is $\lambda \hat u$, $\hat u$ pointing from
        the second particle to the first)."""
        x = self.check(p)
        return _multipliers(self._field(), x, p.v, p.m, p.free, jnp.asarray(t, x.dtype))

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
