"""Neighbour search for particle–particle contact: a cell list of fixed capacity, O(N) per build."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._validation import as_float, concrete


class NeighborList(eqx.Module):
    """The pairs of particles closer than `cutoff + skin`, found with a cell list.

    **Fields:**

    - `pairs`: `(capacity, 2)` particle indices `i < j`; unused rows are `(0, 0)`.
    - `mask`: `(capacity,)`, true on the rows that hold a pair.
    - `count`: the number of pairs found (may exceed `capacity`: see `overflow`).
    - `overflow`: true when pairs were lost — more pairs than `capacity`, or more particles in
        one cell than `cell_capacity`. Never ignore it: [`jaxparticles.NeighborList.check`][]
        raises on it; rebuild with `neighbor_list` and larger capacities.
    - `reference`: the positions `(N, d)` it was built from.

    Build it with [`jaxparticles.neighbor_list`][] outside `jit` (that fixes the capacities and
    the grid); `update(x)` rebuilds it inside `jit` when some particle has moved more than
    `skin / 2` since (so no pair closer than `cutoff` can have been missed).
    """

    pairs: Int[Array, "C 2"]
    mask: Bool[Array, " C"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]
    reference: Float[Array, "N d"]
    cutoff: float = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    lower: tuple = eqx.field(static=True)
    cells: tuple = eqx.field(static=True)
    cell_size: float = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True)

    @property
    def capacity(self) -> int:
        return self.pairs.shape[0]

    def needs_rebuild(self, x: Float[Array, "N d"], distance=None) -> Bool[Array, ""]:
        """Whether a particle has moved more than `distance` (default `skin / 2`, after which
        a pair could be missed) since the build."""
        distance = 0.5 * self.skin if distance is None else distance
        moved = jnp.max(jnp.sum((x - self.reference) ** 2, axis=-1))
        return moved > distance**2

    def rebuild(self, x: Float[Array, "N d"]) -> "NeighborList":
        """Rebuilt from `x` (same grid and capacities); works under `jit`."""
        return _build(self, x)

    def update(self, x: Float[Array, "N d"], distance=None) -> "NeighborList":
        """Rebuilt from `x` if `needs_rebuild(x, distance)`, else unchanged; works under `jit`."""
        return jax.lax.cond(self.needs_rebuild(x, distance), lambda: _build(self, x), lambda: self)

    def check(self) -> "NeighborList":
        """Raise (an `eqx.error_if`, also under `jit`) if pairs were lost."""
        msg = (f"NeighborList: pairs were lost: more than capacity={self.capacity} pairs, or more than "
               f"cell_capacity={self.cell_capacity} particles in one cell. Build a new list with "
               "jaxparticles.neighbor_list(..., capacity=, cell_capacity=) larger.")
        return eqx.tree_at(lambda n: n.mask, self, eqx.error_if(self.mask, self.overflow, msg))


def neighbor_list(x, cutoff, *, skin=0.0, capacity=None, cell_capacity=None, lower=None, upper=None) -> NeighborList:
    r"""Build a [`jaxparticles.NeighborList`][] of the pairs closer than `cutoff + skin` (m).

    **Arguments:**

    - `x`: positions `(N, d)`, concrete (this fixes the capacities; call it outside `jit`).
    - `cutoff`: interaction range (m), `> 0` (for soft spheres of radius $r$: $2r$).
    - `skin`: extra range (m), `>= 0`, so the list stays valid until a particle has moved
        `skin / 2` (then `update` rebuilds it).
    - `capacity`: pair rows; default twice the pairs found now, plus 64.
    - `cell_capacity`: particles per cell; default twice the fullest cell now, plus 4.
    - `lower`, `upper`: the corners `(d,)` of the region the grid covers; default the bounding
        box of `x` with a margin of one cell. Particles outside it are counted in its boundary
        cells (still found, but crowding them).

    The cell list has cells of side at least `cutoff + skin`; every particle looks at the
    $3^d$ cells around its own, so a build costs O(N · 3^d · cell_capacity).
    """
    raw = concrete(x)
    if raw is None:
        raise ValueError("neighbor_list: x must be concrete (build the list outside jax.jit; update it inside)")
    if not _staging():  # the jitted build runs now, as one program
        return _neighbor_list(x, raw, cutoff, skin, capacity, cell_capacity, lower, upper)
    # Inside `jax.jit`: the positions are concrete, so the list is still built now (evaluated
    # operation by operation, as JAX evaluates at trace time).
    with jax.ensure_compile_time_eval():
        return _neighbor_list(x, raw, cutoff, skin, capacity, cell_capacity, lower, upper)


def _staging() -> bool:
    """Whether an operation on constants would be staged into a trace now (inside `jax.jit`)
    rather than run."""
    return isinstance(jnp.zeros(()) + 0, jax.core.Tracer)


def _neighbor_list(x, raw, cutoff, skin, capacity, cell_capacity, lower, upper):
    x = as_float(x, "neighbor_list: x")
    if x.ndim != 2 or not 1 <= x.shape[1] <= 3:
        raise ValueError(f"neighbor_list: x must have shape (N, d) with d in 1..3, got {x.shape}")
    for name, value, sign in (("cutoff", cutoff, "positive"), ("skin", skin, "nonnegative")):
        as_float(value, f"neighbor_list: {name}", sign=sign)  # raises for bad concrete values
        if concrete(value) is None or np.ndim(value) != 0:
            raise ValueError(f"neighbor_list: {name} must be a concrete scalar (it fixes the cell grid), got {value!r}")
    cutoff, skin = float(np.asarray(cutoff)), float(np.asarray(skin))
    xs = np.asarray(raw, float)
    size = cutoff + skin
    lo = xs.min(0) - size if lower is None else np.asarray(lower, float)
    hi = xs.max(0) + size if upper is None else np.asarray(upper, float)
    if lo.shape != (x.shape[1],) or hi.shape != (x.shape[1],) or np.any(hi <= lo):
        raise ValueError(f"neighbor_list: lower and upper must be ({x.shape[1]},) corners with upper > lower")
    cells = tuple(int(c) for c in np.maximum(np.floor((hi - lo) / size), 1))
    cell_size = float(np.min((hi - lo) / np.asarray(cells)))  # >= cutoff + skin on every axis
    for name, value in (("capacity", capacity), ("cell_capacity", cell_capacity)):
        if value is not None and (int(value) != value or value < 1):
            raise ValueError(f"neighbor_list: {name} must be a positive integer, got {value}")

    def empty(rows, per_cell):
        return NeighborList(jnp.zeros((rows, 2), jnp.int32), jnp.zeros(rows, bool), jnp.zeros((), jnp.int32),
                            jnp.zeros((), bool), x, cutoff, skin, tuple(float(a) for a in lo), cells, cell_size, per_cell)

    if cell_capacity is None:
        fullest = int(np.bincount(np.asarray(_cell_ids(empty(1, 1), x))).max())
        cell_capacity = 2 * fullest + 4
    if capacity is None:
        found = int(_build(empty(1, int(cell_capacity)), x).count)
        capacity = 2 * found + 64
    return _build(empty(int(capacity), int(cell_capacity)), x)


def _cell_coords(nl, x):
    lo = jnp.asarray(nl.lower, x.dtype)
    c = jnp.floor((x - lo) / nl.cell_size).astype(jnp.int32)
    return jnp.clip(c, 0, jnp.asarray(nl.cells) - 1)


def _strides(nl):
    return jnp.asarray(np.cumprod((1,) + nl.cells[:-1]))


@eqx.filter_jit
def _cell_ids(nl, x):
    return jnp.sum(_cell_coords(nl, x) * _strides(nl), axis=-1)


@eqx.filter_jit
def _build(nl, x):
    """The list for positions `x`, with `nl`'s grid and capacities, compiled as one program
    (called eagerly, it would dispatch and compile operation by operation)."""
    capacity = nl.capacity
    n, d = x.shape
    n_cells = int(np.prod(nl.cells))
    coords = _cell_coords(nl, x)
    strides = _strides(nl)
    ids = jnp.sum(coords * strides, axis=-1)
    order = jnp.argsort(ids)
    sorted_ids = ids[order]
    start = jnp.searchsorted(sorted_ids, jnp.arange(n_cells))
    counts = jnp.searchsorted(sorted_ids, jnp.arange(n_cells), side="right") - start
    k = jnp.arange(nl.cell_capacity)
    slot = start[:, None] + k[None, :]
    table = jnp.where(k[None, :] < counts[:, None], order[jnp.clip(slot, 0, n - 1)], n)  # n: empty
    cell_overflow = jnp.max(counts) > nl.cell_capacity

    offsets = jnp.asarray(list(itertools.product((-1, 0, 1), repeat=d)), jnp.int32)
    neighbour = coords[:, None, :] + offsets[None, :, :]  # (n, 3^d, d)
    inside = jnp.all((neighbour >= 0) & (neighbour < jnp.asarray(nl.cells)), axis=-1)
    cell = jnp.sum(jnp.clip(neighbour, 0, jnp.asarray(nl.cells) - 1) * strides, axis=-1)
    cand = jnp.where(inside[..., None], table[cell], n).reshape(n, -1)  # (n, 3^d * cell_capacity)
    i = jnp.broadcast_to(jnp.arange(n)[:, None], cand.shape)
    xj = x[jnp.clip(cand, 0, n - 1)]
    close = jnp.sum((x[:, None, :] - xj) ** 2, axis=-1) < (nl.cutoff + nl.skin) ** 2
    keep = (cand < n) & (cand > i) & close
    count = jnp.sum(keep)
    rows = jnp.nonzero(keep.reshape(-1), size=capacity, fill_value=0)[0]
    mask = jnp.arange(capacity) < count
    pairs = jnp.stack([i.reshape(-1)[rows], cand.reshape(-1)[rows]], axis=1)
    pairs = jnp.where(mask[:, None], pairs, 0).astype(jnp.int32)
    overflow = (count > capacity) | cell_overflow
    return NeighborList(pairs, mask, count.astype(jnp.int32), overflow, x, nl.cutoff, nl.skin, nl.lower,
                        nl.cells, nl.cell_size, nl.cell_capacity)
