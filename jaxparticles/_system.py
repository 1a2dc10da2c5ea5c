"""A system: the forces and colliders acting on particles, and the one place forces are derived."""

import functools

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
    # Whether pair forces carry the hand-organised reverse-mode rule (`_pair_force_reverse`):
    # set by `simulate` for a reverse-only adjoint with an explicit solver, never by users (it
    # rules out jax.jvp).
    _reverse_pairs: bool = eqx.field(static=True)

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
        self._reverse_pairs = False

    def _for_reverse_mode(self) -> "System":
        """The same system, with pair forces whose reverse-mode derivative is organised by hand
        (`_pair_force_reverse`): faster gradients through `simulate`, but no forward mode.
        Only for solves whose adjoint is reverse-only anyway (`diffrax.RecursiveCheckpointAdjoint`)
        and whose solver never differentiates the vector field (explicit ones)."""
        new = System(self.forces, self.colliders)
        object.__setattr__(new, "_reverse_pairs", True)
        return new

    def _specialized(self) -> "System":
        """The same system, each force `_specialized` (what is concrete now, kept static); set up
        by `simulate` before the solve, where every leaf becomes traced."""
        new = System([f._specialized() for f in self.forces], [c._specialized() for c in self.colliders])
        object.__setattr__(new, "_reverse_pairs", self._reverse_pairs)
        return new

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
            f = f + (_pair_force_reverse(g, x, v, t) if self._reverse_pairs else _pair_force(g, x, v, t))
        for g in grid:
            f = f + (_grid_force_reverse(g, x, v, t) if self._reverse_pairs else _grid_force(g, x, v, t))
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


def _pair_gradients(g, l, l_dot, t, *family):
    """Each pair's `∂e/∂l + ∂δ/∂l̇` (its contribution to the force), shaped like `l`: for a pair
    interaction `(S, d)`; for a grid interaction's offset family `k` (`family = (k,)`),
    `(d, *region)`."""
    grad_l = jax.grad(lambda l: jnp.sum(g.pair_energy(*family, l, t)))(l)
    if is_velocity_dependent(g):
        grad_l = grad_l + jax.grad(lambda l_dot: jnp.sum(g.pair_dissipation(*family, l, l_dot, t)))(l_dot)
    return grad_l


def _by_component(g) -> bool:
    """Whether `System` evaluates the pair interaction `g` components-first: with its
    `incidence` tables (`Springs` builds them from concrete pairs), per-pair values are laid out
    `(d, S)`, each component a contiguous row. On XLA:CPU, per-component gathers, pair terms
    evaluated one pair at a time under `jax.vmap` along the rows, and per-particle sums over
    rows made `simulate` 1.27-1.38x faster and its gradient 1.15x faster than the same work
    on `(S, d)` rows (16k-particle cloth; 1.11x forward at 262k; in-process A/B)."""
    return getattr(g, "incidence", None) is not None


def _differences(g, a):
    """`a[i] - a[j]` for every pair `(i, j)` of `g`: `(d, S)` components-first (see
    `_by_component`), else `(S, d)`."""
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    if _by_component(g):
        return jnp.stack([a[:, k][i] - a[:, k][j] for k in range(a.shape[1])])
    return a[i] - a[j]


def _per_pair_axes(g):
    """`jax.vmap` axes of the force `g` over its pairs: 0 for the arrays with one entry per
    pair (leading axis of length `S`, e.g. per-spring stiffness), None for shared ones."""
    s = g.pairs.shape[0]
    return jax.tree.map(lambda a: 0 if eqx.is_array(a) and a.ndim >= 1 and a.shape[0] == s else None, g)


def _pair_terms(g, l, l_dot, t):
    """`_pair_gradients` of `g` at separations `l` and relative velocities `l_dot`, laid out as
    `_differences` gives them; components-first, one pair at a time under `jax.vmap`."""
    if not _by_component(g):
        return _pair_gradients(g, l, l_dot, t)
    one = lambda g, l, l_dot: _pair_gradients(g, l[None], l_dot[None], t)[0]
    return jax.vmap(one, in_axes=(_per_pair_axes(g), 1, 1), out_axes=1)(g, l, l_dot)


def _add_to_particles(g, a, n):
    """`f_j += a_s`, `f_i -= a_s` for every pair `s = (i, j)` of `g`, into `n` particles, from
    per-pair values laid out as `_differences` gives them (components-first, also as a sequence
    of rows).

    With the force's `incidence` tables each particle gathers its own pairs; otherwise two
    scalar segment sums per component (faster here than one over the concatenated ends, and far
    faster than a row scatter)."""
    if _by_component(g):
        return g.incidence.accumulate_by_component(a, n)
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    return jnp.stack([jax.ops.segment_sum(a[:, k], j, n) - jax.ops.segment_sum(a[:, k], i, n) for k in range(a.shape[1])], axis=1)


def _pair_force(g, x, v, t):
    """`-∂(U + D)/∂(x, v)` of a pair interaction: per-pair gradients with respect to each pair's
    own separation and relative velocity, then added into the particles per component."""
    return _add_to_particles(g, _pair_terms(g, _differences(g, x), _differences(g, v), t), x.shape[0])


def _with_reverse_rule(plain, pullback):
    """`plain(g, x, v, t)` as a `jax.custom_vjp` whose reverse pass is
    `pullback(arrays, static, x, v, t, c)` → cotangents of `(arrays, x, v, t)`, where `arrays`,
    `static` partition the force `g` (its arrays are differentiated, integer ones get float0)."""

    @functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
    def rule(static, arrays, x, v, t):
        return plain(eqx.combine(arrays, static), x, v, t)

    def forward(static, arrays, x, v, t):
        return rule(static, arrays, x, v, t), (arrays, x, v, t)

    def backward(static, residuals, c):
        arrays, x, v, t = residuals
        return pullback(arrays, static, x, v, t, c)

    rule.defvjp(forward, backward)

    def apply(g, x, v, t):
        arrays, static = eqx.partition(g, eqx.is_array)
        return rule(static, arrays, x, v, t)

    return apply


def _computed_once(a):
    """`a` itself where finite (a non-finite value becomes NaN), written as the elementwise
    division `a / (1 + 0 a)`. XLA:CPU does not copy a division into the fusions that consume it
    when they read each element several times (gathers), so `a` and whatever produced it are
    computed once into a buffer. (`jax.lax.optimization_barrier` would say so directly, but
    XLA:CPU removes it before fusing.) Without it, the pair path's reverse pass evaluated the
    force's cotangent (from the solver's state cotangents and the masses) again at every read of
    a particle's value, one per pair it is in (~12 in a cloth): with it the gradient of a 100-step
    rollout of a 16k-particle cloth was 1.08x faster (in-process A/B)."""
    return a / (1.0 + 0.0 * a)


def _pair_pullback(arrays, static, x, v, t, c):
    g = eqx.combine(arrays, static)
    local = lambda arrays, l, l_dot, t: _pair_terms(eqx.combine(arrays, static), l, l_dot, t)
    _, pullback = jax.vjp(local, arrays, _differences(g, x), _differences(g, v), t)
    c_arrays, c_l, c_l_dot, c_t = pullback(-_differences(g, _computed_once(c)))
    # l = x_i - x_j: x_i receives +c_l, x_j receives -c_l (the force's scatter, negated).
    # Both cotangents added in one `_add_to_particles`, as `2d` components: with incidence tables
    # that is one pass over the tables (faster than two), given as `2d` rows (see
    # `PairIncidence.accumulate_by_component`); otherwise the same segment sums.
    n, d = x.shape
    both = [*c_l, *c_l_dot] if _by_component(g) else jnp.concatenate([c_l, c_l_dot], axis=1)
    both = -_add_to_particles(g, both, n)
    return c_arrays, both[:, :d], both[:, d:], c_t


_pair_force_reverse = _with_reverse_rule(_pair_force, _pair_pullback)
_pair_force_reverse.__doc__ = """`_pair_force`, with its reverse-mode derivative organised by hand (`jax.custom_vjp`).

The derivative is still `jax`'s: the cotangent `c` of the force is gathered at each pair's
ends (`c_j - c_i`), pulled back through the pair's own gradient with `jax.vjp` (elementwise,
no indexing), and added into `x`, `v` the same way as the force (`_add_to_particles`).
`jax.vjp` of `_pair_force` itself transposes the gathers `x[pairs]` into row scatters and
the component slices into pads, which on XLA:CPU made the backward pass ~6x the forward.
A `custom_vjp` has no forward mode, so `simulate` uses it only with a reverse-only adjoint
and an explicit solver."""


def _grid_scatter(g, grads, like, nodes=False):
    """`F[q] -= a`, `F[q + o] += a` for every family's per-pair values `a` `(d, *region)`, on a
    grid shaped like `like`: `(d, *shape)`, or with `nodes` the `_to_nodes` layout. In-place
    adds into shifted slices."""
    F = jnp.zeros_like(like)
    for off, a_k in zip(g.offsets, grads):
        a, b = grid_region(g.shape, off)
        if nodes:
            a, b, a_k = _at_nodes(a), _at_nodes(b), jnp.moveaxis(a_k, 0, 1)
        else:
            a, b = (slice(None),) + a, (slice(None),) + b
        F = F.at[a].add(-a_k).at[b].add(a_k)
    return F


def _to_nodes(g, x):
    """`(N, d)` particle values as a grid with the components second, `(shape[0], d, *shape[1:])`.

    XLA:CPU splits each kernel over its threads along the outermost axis: components first,
    `(d, *shape)`, that is the 3 components, 2:1 on two threads. With the grid's first axis
    outermost the forward grid path was 1.17-1.20x faster on a 262k-particle cloth and
    1.0-1.07x on a 16k one (the same values bit for bit; in-process A/B)."""
    return jnp.moveaxis(x.reshape(*g.shape, x.shape[1]), -1, 1)


def _at_nodes(region):
    """The slices `region` of the grid (`grid_region`) as an index of the `_to_nodes` layout."""
    return (region[0], slice(None)) + tuple(region[1:])


def _node_separations(g, X):
    """`g.separations` on the `_to_nodes` layout `X`, each given as `(d, *region)` (a view: XLA
    computes it in the nodes layout)."""
    out = []
    for off in g.offsets:
        a, b = grid_region(g.shape, off)
        out.append(jnp.moveaxis(X[_at_nodes(a)] - X[_at_nodes(b)], 1, 0))
    return out


def _grid_force(g, x, v, t):
    """`-∂(U + D)/∂(x, v)` of a grid interaction: per-pair gradients with respect to each pair's
    own separation, added into the two shifted slices of a force grid (in place, `_to_nodes`
    layout), then back to `(N, d)`. (`jax.grad` of the slices themselves gives a sum of pads,
    which XLA:CPU fused into one slow loop: 3-5x slower. So did a sum of zero-padded per-pair
    values written out, or of slices of them computed on a padded grid: 1.7-2.9x slower.)"""
    X, V = _to_nodes(g, x), _to_nodes(g, v)
    pairs = zip(_node_separations(g, X), _node_separations(g, V))
    grads = [_pair_gradients(g, l, l_dot, t, k) for k, (l, l_dot) in enumerate(pairs)]
    F = _grid_scatter(g, grads, X, nodes=True)
    return jnp.moveaxis(F, 1, -1).reshape(x.shape)


def _grid_pullback(arrays, static, x, v, t, c):
    # Components first, `(d, *shape)`: the `_to_nodes` layout here made the gradient of a
    # 100-step rollout 1.31x slower at 16k particles and 1.09x at 262k.
    g = eqx.combine(arrays, static)
    X, V, C = g.to_grid(x), g.to_grid(v), g.to_grid(c)

    def local(arrays, ls, l_dots, t):
        g = eqx.combine(arrays, static)
        return [_pair_gradients(g, l, l_dot, t, k) for k, (l, l_dot) in enumerate(zip(ls, l_dots))]

    _, pullback = jax.vjp(local, arrays, g.separations(X), g.separations(V), t)
    # The force adds -a at q and +a at q + o, so each pair's cotangent is C[q + o] - C[q].
    c_arrays, c_l, c_l_dot, c_t = pullback([-s for s in g.separations(C)])
    # l = X[q] - X[q + o]: q receives +c_l, q + o receives -c_l (the force's scatter, negated).
    n, d = x.shape
    back = lambda c_k: (-_grid_scatter(g, c_k, X)).reshape(d, n).T
    return c_arrays, back(c_l), back(c_l_dot), c_t


# `_grid_force` with its reverse-mode derivative organised by hand, as `_pair_force_reverse`: the
# cotangent grid is read at each pair's two nodes (slices), pulled back through the pair's own
# gradient with `jax.vjp`, and added into shifted slices again.
_grid_force_reverse = _with_reverse_rule(_grid_force, _grid_pullback)
