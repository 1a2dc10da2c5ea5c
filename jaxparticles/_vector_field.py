r"""The phase-space vector field $(\dot x, \dot v) = (v, f/m)$: the one place forces are derived.

`derive_force` sums what the force objects declare (energies, dissipations, direct forces) into
$f = -\partial U/\partial x - \partial D/\partial v + F_\text{direct}$; `linearise` gives an
implicit step its positive semi-definite stiffness and damping; `VectorField` holds a prepared
system's forces and hard constraints (one `ConstraintSet`) and evaluates them, each evaluation
compiled as one program. The solvers and [`jaxparticles.System`][] both import this module; it
imports neither.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from ._constraints import ConstraintSet, inverse_masses
from ._forces.base import AbstractDirectForce, AbstractDissipation, AbstractForce, AbstractPotential
from ._hessian import AutodiffHessian, Linearisation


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


# The field's evaluations, each compiled as one program (called eagerly, op-by-op dispatch would
# compile every operation of every force separately); inside a user's `jit` they are inlined.
# Also a compiled-program boundary inside a solve: diffrax and optimistix trace a step, and so
# the forces, several times (to find which parts of their state are traced, then in their
# loops), and `grad` again; a jitted force is traced once for all of them. Each takes the time
# already shifted by the field's `time_offset`.
@eqx.filter_jit
def _force(field, x, v, m, t):
    return derive_force(field.forces or (), x, v, m, t, reverse_mode=field.reverse_mode)


@eqx.filter_jit
def _constraint_force(field, x, v, m, free, t):
    if field.constraints is None:
        return jnp.zeros_like(x)
    return field.constraints.force(x, v, _force(field, x, v, m, t), inverse_masses(m, free, x.dtype))


@eqx.filter_jit
def _total_force(field, x, v, m, free, t):
    f = _force(field, x, v, m, t)
    if field.constraints is None:
        return f
    return f + field.constraints.force(x, v, f, inverse_masses(m, free, x.dtype))


@eqx.filter_jit
def _acceleration(field, x, v, m, free, t):
    w = inverse_masses(m, free, x.dtype)
    f = _force(field, x, v, m, t)
    if field.constraints is None:
        return f * w[:, None]
    return f * w[:, None] + field.constraints.acceleration(x, v, f, w)


@eqx.filter_jit
def _multipliers(field, x, v, m, free, t):
    if field.constraints is None:
        return ()
    return field.constraints.multipliers(x, v, _force(field, x, v, m, t), inverse_masses(m, free, x.dtype))


@eqx.filter_jit
def potential_energy(forces, x, m, t) -> Scalar:
    """The summed potential energy (J) of `forces` at positions `x` `(N, d)`, masses `m` `(N,)`,
    time `t`."""
    return sum((f.potential_energy(x, m, t) for f in forces if isinstance(f, AbstractPotential)), jnp.zeros((), x.dtype))


@eqx.filter_jit
def dissipation(forces, x, v, m, t) -> Scalar:
    """The summed Rayleigh dissipation function (W/2) of `forces` at `(x, v)` `(N, d)`, masses
    `m` `(N,)`, time `t`."""
    return sum((f.dissipation(x, v, m, t) for f in forces if isinstance(f, AbstractDissipation)), jnp.zeros((), x.dtype))


class VectorField(eqx.Module):
    r"""The phase-space vector field $(\dot x, \dot v) = (v, f/m)$ of a set of forces and hard
    constraints, prepared for one solve by [`jaxparticles.System.prepare`][]: a diffrax vector
    field `(t, y, args)` with `y = (x, v)` `(N, d)` each and `args = (m, free)` `(N,)` each
    (masses in kg; `free` 1 for a free particle, 0 for a pinned one).

    Every solver that needs more than the field's values (a linearisation, the hard
    constraints) takes it from its term: `diffrax.ODETerm(field)`.

    **Fields:**

    - `forces`: the forces (colliders' soft contact among them), or `None` for none.
    - `reverse_mode`: whether pair and grid forces and their linearisations' blocks carry their
        hand-organised reverse rules (no forward mode).
    - `constraints`: the hard constraints and their multiplier solve, a
        `jaxparticles._constraints.ConstraintSet`, or `None`.
    - `time_offset`: seconds added to the solver's time before the forces see it (`None`: 0);
        a solve over `[0, T]` of a field with offset `s` is the motion over `[s, s + T]`.
    """

    # None when empty: an empty tuple inside the vector field's pytree breaks
    # diffrax.BacksolveAdjoint (`eqx.tree_at` on its solver state rejects `()`).
    forces: tuple[AbstractForce, ...] | None
    reverse_mode: bool = eqx.field(static=True)
    constraints: ConstraintSet | None = None
    time_offset: Array | None = None

    def __check_init__(self):
        if self.constraints is not None and not isinstance(self.constraints, ConstraintSet):
            raise ValueError(f"VectorField.constraints: expected ConstraintSet or None, got "
                             f"{type(self.constraints).__name__}")

    def _t(self, t):
        return t if self.time_offset is None else t + self.time_offset

    def shifted(self, offset) -> "VectorField":
        """This field with `offset` (s) added to its `time_offset`."""
        total = offset if self.time_offset is None else self.time_offset + offset
        return eqx.tree_at(lambda f: f.time_offset, self, total, is_leaf=lambda n: n is None)

    @property
    def velocity_dependent(self) -> bool:
        """Whether any force may depend on velocity."""
        return any(g.velocity_dependent for g in self.forces or ())

    def force(self, x, v, m, t) -> Float[Array, "N d"]:
        """The applied force (N) `(N, d)` on positions and velocities `(N, d)`, masses `(N,)`,
        at time `t` (s); see `derive_force`."""
        return _force(self, x, v, m, self._t(t))

    def linearise(self, x, v, m, t) -> Linearisation:
        """The forces linearised at `(x, v, t)` for an implicit step; see `linearise`."""
        return linearise(self.forces or (), x, v, m, self._t(t), reverse_mode=self.reverse_mode)

    def constraint_force(self, x, v, m, free, t) -> Float[Array, "N d"]:
        r"""The hard constraints' force $J^\top \lambda$ (N) `(N, d)` against the applied
        forces; zeros without constraints."""
        return _constraint_force(self, x, v, m, free, self._t(t))

    def total_force(self, x, v, m, free, t) -> Float[Array, "N d"]:
        r"""The applied forces plus the hard constraints' force $J^\top \lambda$ (N) `(N, d)`;
        `free` `(N,)` (1 free, 0 pinned: a pinned particle has infinite mass for the
        multipliers)."""
        return _total_force(self, x, v, m, free, self._t(t))

    def multipliers(self, x, v, m, free, t) -> tuple[Array, ...]:
        r"""The hard constraints' Lagrange multipliers, one array per constraint; `()` without
        constraints."""
        return _multipliers(self, x, v, m, free, self._t(t))

    def potential_energy(self, x, m, t) -> Scalar:
        """The forces' summed potential energy (J) at positions `x` `(N, d)`, time `t` (s)."""
        return potential_energy(self.forces or (), x, m, self._t(t))

    def direct_power(self, x, v, m, t) -> Scalar:
        r"""The power (W) of the direct forces (those declared neither by an energy nor by a
        dissipation, e.g. `ForceField`), $\sum_i F_i \cdot v_i$: what they can supply beyond the
        energies."""
        direct = [g for g in self.forces or () if isinstance(g, AbstractDirectForce)]
        t = self._t(t)
        return sum((jnp.sum(g.direct_force(x, v, m, t) * v) for g in direct), jnp.zeros((), x.dtype))

    def acceleration(self, t, x, v, m, free) -> Float[Array, "N d"]:
        """`f/m` (m/s²) `(N, d)` of the applied and constraint forces, zero where `free` `(N,)`
        is 0."""
        return _acceleration(self, x, v, m, free, self._t(t))

    def __call__(self, t, y, args):
        x, v = y
        m, free = args
        return v, self.acceleration(t, x, v, m, free)


def innermost_vector_field(terms):
    """The vector field of the term inside diffrax's own term wrappers (`diffrax.WrapTerm` and
    the like hold the user's term as `.term`), or `None` for a term without one."""
    term = terms
    while isinstance(term, diffrax.AbstractTerm) and hasattr(term, "term"):
        term = term.term
    return getattr(term, "vector_field", None)


def field_of(terms, solver) -> VectorField:
    """The `VectorField` of diffrax `terms`, for a solver that needs more than its values (a
    linearisation, the hard constraints); `solver` names itself in the error for any other
    vector field."""
    vf = innermost_vector_field(terms)
    if isinstance(vf, VectorField):
        return vf
    raise ValueError(
        f"{type(solver).__name__}: needs a jaxparticles vector field, got a term whose vector field is "
        f"{type(vf).__name__}; use jaxparticles.simulate, or diffrax.ODETerm(system.prepare(solver))")
