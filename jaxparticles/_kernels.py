"""How pair and grid interactions' forces are derived fast on CPU, with their reverse rules.

A pair interaction declares one energy and one dissipation per pair, functions of the pair's
separation `l = x_i - x_j` and relative velocity `l_dot = v_i - v_j`. Its force is still
`-∂U/∂x - ∂D/∂v`, derived with `jax.grad`, but organised so that XLA:CPU runs it fast:

1. each pair's own gradient `∂e/∂l + ∂δ/∂l_dot` (elementwise, no indexing), then
2. one addition of those per-pair values into the particles (`f_i -= g`, `f_j += g`).

`jax.grad` of the summed energy of `x[pairs]` gives the same numbers, but transposes the gather
into a row scatter, which is slower on XLA:CPU (the benchmarks page measures it). The reverse-mode rules below
(`jax.custom_vjp`) organise the backward pass the same way: the force's cotangent is gathered
at each pair's ends, pulled back through the pair's own gradient with `jax.vjp`, and added into
the particles like the force. A `custom_vjp` has no forward mode, so these rules are used only
where the solve's adjoint is reverse-only and its solver never differentiates the vector field
([`jaxparticles.System.prepare`][] decides).

Which kernel derives a force is chosen by the force: `AbstractForce.force_kernel` returns
`None` (derive it from the summed energies), and the pair and grid interaction bases return
`pair_force` and `grid_force` from here.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ._grid import grid_region


def pair_gradients(g, l, l_dot, t, *family):
    """Each pair's `∂e/∂l + ∂δ/∂l̇` (its contribution to the force), shaped like `l`: for a pair
    interaction `(S, d)`; for a grid interaction's offset family `k` (`family = (k,)`),
    `(d, *region)`."""
    grad_l = jax.grad(lambda l: jnp.sum(g.pair_energy(*family, l, t)))(l)
    if g.velocity_dependent:
        grad_l = grad_l + jax.grad(lambda l_dot: jnp.sum(g.pair_dissipation(*family, l, l_dot, t)))(l_dot)
    return grad_l


# -- pairs given by index ---------------------------------------------------------------------


def by_component(g) -> bool:
    """Whether the pair interaction `g` is evaluated components-first: with incidence tables
    (`g.pair_incidence()`), per-pair values are laid out `(d, S)`, each component a contiguous
    row, pair terms are evaluated one pair at a time under `jax.vmap` along the rows, and each
    particle sums its own pairs' rows. On XLA:CPU that layout vectorises along the pairs; an
    `(S, d)` layout interleaves the components."""
    return g.pair_incidence() is not None


def _differences(g, a):
    """`a[i] - a[j]` for every pair `(i, j)` of `g`: `(d, S)` components-first (see
    `by_component`), else `(S, d)`."""
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    if by_component(g):
        return jnp.stack([a[:, k][i] - a[:, k][j] for k in range(a.shape[1])])
    return a[i] - a[j]


def _per_pair_axes(g):
    """`jax.vmap` axes of the force `g` over its pairs: 0 for the arrays with one entry per
    pair (leading axis of length `S`, e.g. per-spring stiffness), None for shared ones."""
    s = g.pairs.shape[0]
    return jax.tree.map(lambda a: 0 if eqx.is_array(a) and a.ndim >= 1 and a.shape[0] == s else None, g)


def _pair_terms(g, l, l_dot, t):
    """`pair_gradients` of `g` at separations `l` and relative velocities `l_dot`, laid out as
    `_differences` gives them; components-first, one pair at a time under `jax.vmap`."""
    if not by_component(g):
        return pair_gradients(g, l, l_dot, t)
    one = lambda g, l, l_dot: pair_gradients(g, l[None], l_dot[None], t)[0]
    return jax.vmap(one, in_axes=(_per_pair_axes(g), 1, 1), out_axes=1)(g, l, l_dot)


def add_to_particles(g, a, n):
    """`f_j += a_s`, `f_i -= a_s` for every pair `s = (i, j)` of `g`, into `n` particles, from
    per-pair values laid out as `_differences` gives them (components-first, also as a sequence
    of rows).

    With incidence tables each particle gathers its own pairs; otherwise two scalar segment
    sums per component (on XLA:CPU faster than one over the concatenated ends, and far faster
    than a row scatter)."""
    if by_component(g):
        return g.pair_incidence().accumulate_by_component(a, n)
    i, j = g.pairs[:, 0], g.pairs[:, 1]
    return jnp.stack([jax.ops.segment_sum(a[:, k], j, n) - jax.ops.segment_sum(a[:, k], i, n) for k in range(a.shape[1])], axis=1)


def _pair_force_plain(g, x, v, t):
    return add_to_particles(g, _pair_terms(g, _differences(g, x), _differences(g, v), t), x.shape[0])


def with_reverse_rule(plain, pullback):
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
    computed once into a buffer, instead of once per pair a particle is in.
    (`jax.lax.optimization_barrier` would say so directly, but XLA:CPU removes it before
    fusing.)"""
    return a / (1.0 + 0.0 * a)


def pair_local_vjp(local, arrays, static, x, v, t, c_local):
    """The reverse pass of `local(g, l, l_dot, t)`, a function of the pair interaction
    `g = eqx.combine(arrays, static)` and of its separations `l = x_i - x_j`, `l_dot` `(S, d)`
    (`g.separations`), for the cotangent `c_local` of its output: the cotangents of
    `(arrays, x, v, t)`. Pulled back through `local` with `jax.vjp`, then added into the
    particles like a force (`add_to_particles`), not by the transpose of the gather (a row
    scatter, slower on XLA:CPU)."""
    g = eqx.combine(arrays, static)
    of_arrays = lambda arrays, l, l_dot, t: local(eqx.combine(arrays, static), l, l_dot, t)
    _, pullback = jax.vjp(of_arrays, arrays, g.separations(x), g.separations(v), t)
    c_arrays, c_l, c_l_dot, c_t = pullback(c_local)
    n, d = x.shape
    both = jnp.concatenate([c_l, c_l_dot], axis=1)
    both = -add_to_particles(g, both.T if by_component(g) else both, n)
    return c_arrays, both[:, :d], both[:, d:], c_t


def _pair_pullback(arrays, static, x, v, t, c):
    g = eqx.combine(arrays, static)
    local = lambda arrays, l, l_dot, t: _pair_terms(eqx.combine(arrays, static), l, l_dot, t)
    _, pullback = jax.vjp(local, arrays, _differences(g, x), _differences(g, v), t)
    c_arrays, c_l, c_l_dot, c_t = pullback(-_differences(g, _computed_once(c)))
    # l = x_i - x_j: x_i receives +c_l, x_j receives -c_l (the force's addition, negated). Both
    # cotangents are added in one `add_to_particles`, as `2d` components: with incidence
    # tables that is one pass over the tables.
    n, d = x.shape
    both = [*c_l, *c_l_dot] if by_component(g) else jnp.concatenate([c_l, c_l_dot], axis=1)
    both = -add_to_particles(g, both, n)
    return c_arrays, both[:, :d], both[:, d:], c_t


_pair_force_reverse = with_reverse_rule(_pair_force_plain, _pair_pullback)


def pair_force(g, x, v, t, *, reverse_mode: bool = False):
    """`-∂(U + D)/∂(x, v)` `(N, d)` of the pair interaction `g` at positions `x`, velocities `v`
    `(N, d)` and time `t`: per-pair gradients with respect to each pair's own separation and
    relative velocity, added into the particles per component. With `reverse_mode`, the same
    values with the hand-organised reverse rule (no forward mode)."""
    return (_pair_force_reverse if reverse_mode else _pair_force_plain)(g, x, v, t)


# -- pairs on a regular grid ------------------------------------------------------------------


def to_grid(shape, x):
    """`(N, d)` particle values as a grid of components `(d, *shape)`."""
    return x.T.reshape(x.shape[-1], *shape)


def grid_separations(shape, offsets, X):
    """`X[q] - X[q + o]` over each offset family's region, one `(d, *region)` array per offset,
    from a grid of components `X` `(d, *shape)`."""
    out = []
    for off in offsets:
        a, b = grid_region(shape, off)
        out.append(X[(slice(None),) + a] - X[(slice(None),) + b])
    return out


def grid_scatter(g, grads, like, nodes=False):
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

    XLA:CPU splits each kernel over its threads along the outermost axis: with components first,
    `(d, *shape)`, that is the 3 components, unevenly on two threads; with the grid's first axis
    outermost the work splits evenly."""
    return jnp.moveaxis(x.reshape(*g.shape, x.shape[1]), -1, 1)


def _at_nodes(region):
    """The slices `region` of the grid (`grid_region`) as an index of the `_to_nodes` layout."""
    return (region[0], slice(None)) + tuple(region[1:])


def _node_separations(g, X):
    """The grid separations on the `_to_nodes` layout `X`, each given as `(d, *region)` (a view:
    XLA computes it in the nodes layout)."""
    out = []
    for off in g.offsets:
        a, b = grid_region(g.shape, off)
        out.append(jnp.moveaxis(X[_at_nodes(a)] - X[_at_nodes(b)], 1, 0))
    return out


def _grid_force_plain(g, x, v, t):
    # (`jax.grad` of the slices themselves gives a sum of pads, which XLA:CPU fuses into one
    # slow loop; in-place adds into shifted slices do not.)
    # Each offset family is evaluated on its own region, so that XLA fuses the family's slices,
    # per-pair gradient and shifted adds into one pass over the grid: joining the families'
    # pairs into one array (a smaller program) would put a copy between them.
    X, V = _to_nodes(g, x), _to_nodes(g, v)
    pairs = zip(_node_separations(g, X), _node_separations(g, V))
    grads = [pair_gradients(g, l, l_dot, t, k) for k, (l, l_dot) in enumerate(pairs)]
    F = grid_scatter(g, grads, X, nodes=True)
    return jnp.moveaxis(F, 1, -1).reshape(x.shape)


def grid_local_vjp(local, arrays, static, x, v, t, c_local):
    """The reverse pass of `local(g, ls, l_dots, t)`, a function of the grid interaction
    `g = eqx.combine(arrays, static)` and of its separations `ls`, `l_dots` (`(d, *region)`
    per family, `grid_separations`) of `x`, `v` `(N, d)`, for the cotangent `c_local` of its
    output: the cotangents of `(arrays, x, v, t)`. Pulled back through `local` with `jax.vjp`,
    then added into the particles by shifted slices (`grid_scatter`), not by the transpose of
    the slicing (a sum of pads, which XLA:CPU fuses into one slow loop)."""
    # Components first, `(d, *shape)`: on XLA:CPU faster here than the `_to_nodes` layout.
    g = eqx.combine(arrays, static)
    X, V = to_grid(g.shape, x), to_grid(g.shape, v)
    separations = lambda A: grid_separations(g.shape, g.offsets, A)
    of_arrays = lambda arrays, ls, l_dots, t: local(eqx.combine(arrays, static), ls, l_dots, t)
    _, pullback = jax.vjp(of_arrays, arrays, separations(X), separations(V), t)
    c_arrays, c_l, c_l_dot, c_t = pullback(c_local)
    # l = X[q] - X[q + o]: q receives +c_l, q + o receives -c_l (`grid_scatter`'s addition, negated).
    n, d = x.shape
    back = lambda c_k: (-grid_scatter(g, c_k, X)).reshape(d, n).T
    return c_arrays, back(c_l), back(c_l_dot), c_t


def _grid_pair_gradients(g, ls, l_dots, t):
    return [pair_gradients(g, l, l_dot, t, k) for k, (l, l_dot) in enumerate(zip(ls, l_dots))]


def _grid_pullback(arrays, static, x, v, t, c):
    g = eqx.combine(arrays, static)
    C = to_grid(g.shape, c)
    # The force adds -a at q and +a at q + o, so each pair's cotangent is C[q + o] - C[q].
    c_pairs = [-s for s in grid_separations(g.shape, g.offsets, C)]
    return grid_local_vjp(_grid_pair_gradients, arrays, static, x, v, t, c_pairs)


_grid_force_reverse = with_reverse_rule(_grid_force_plain, _grid_pullback)


def grid_force(g, x, v, t, *, reverse_mode: bool = False):
    """`-∂(U + D)/∂(x, v)` `(N, d)` of the grid interaction `g`: per-pair gradients with respect
    to each pair's own separation, added back into shifted slices of a force grid (a stencil:
    no index arrays). With `reverse_mode`, the hand-organised reverse rule (no forward mode)."""
    return (_grid_force_reverse if reverse_mode else _grid_force_plain)(g, x, v, t)
