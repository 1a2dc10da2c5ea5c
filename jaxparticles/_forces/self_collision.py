r"""Self-collision of a triangle mesh: a soft, differentiable repulsion between each vertex and
the triangles it does not belong to, and between edges that share no vertex, within a
thickness — proximity forces as an energy of the distance (after Bridson, Fedkiw & Anderson,
*Robust Treatment of Collisions, Contact and Friction for Cloth Animation*, SIGGRAPH 2002, §6,
whose repulsions act on exactly these two kinds of pairs).

For each candidate pair at distance $d$ (the point–triangle or segment–segment distance) the
energy is $E = \tfrac{k}{2}\,\max(h - d, 0)^2$ with $h$ the thickness: zero beyond it, its
force $k (h - d)$ along the shortest line between them, growing to $k h$ at contact. It is
continuous with a continuous gradient, so forces and their derivatives exist everywhere.

Candidates come from a [`jaxparticles.NeighborList`][] of the vertices with cutoff at least
$h$ plus twice the longest edge: a triangle within $h$ of a vertex has its first vertex within
$h$ plus its longest edge of it, and an edge within $h$ of another has its first vertex within
$h$ plus both lengths of the other's. So each pair is found once, through one list pair: the
triangles and edges are listed under their first vertex. Pairs that share a vertex (a vertex
and its own triangles, edges with a common end) are left out: they are the mesh's own
structure. Like every neighbour list, an overflow or a stale list (a vertex that moved more
than `skin / 2`) is a failure of the run, never a missed pair; the list's cutoff is checked
against the edges at every evaluation (`eqx.error_if`), since edges stretch.

What it does not do: no continuous collision detection. A vertex that crosses a triangle
within one step (moving farther than about the thickness in a step) has passed it, and the
repulsion then holds it on the wrong side. Choose the step and stiffness so that the fastest
vertex moves well under the thickness a step, and $k h$ exceeds the forces that press layers
together.
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .. import _hessian
from .._neighbors import NeighborList
from .._numerics import inverse_norm, safe_norm
from .._validation import as_float
from .base import AbstractPotential
from .cloth import mesh_edges


def _point_segment(p, a, b):
    """Distance (m) from point `p` to segment `ab` `(d,)`; finite with finite gradients when
    the segment is a point."""
    ab = b - a
    length2 = jnp.sum(ab * ab)
    t = jnp.clip(jnp.sum((p - a) * ab) / jnp.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return safe_norm(p - (a + t * ab))


def _nearest_candidate(candidates):
    """The distance (m) from the nearest of point–segment `candidates` `[(p, a, b), ...]` (each
    `(d,)`): the nearest is chosen by their distances, with no derivative, and then measured
    once, with one. The value is the smallest of their distances and the gradient the nearest
    one's (at an exact tie, the first's): one differentiated distance, where the minimum of all
    of them would carry every candidate's derivatives (each order of them, in an implicit step's
    Hessian and its reverse pass)."""
    fixed = jax.lax.stop_gradient(candidates)
    k = jnp.argmin(jnp.stack([_point_segment(*c) for c in fixed]))
    pick = lambda i: jax.lax.select_n(k, *(c[i] for c in candidates))
    return _point_segment(pick(0), pick(1), pick(2))


def point_triangle_distance(p, a, b, c):
    """Distance (m) from point `p` to the triangle `abc` (each `(3,)`): to the plane where `p`
    projects inside it, else to the nearest edge. Finite, with finite gradients, for a
    collapsed triangle and for `p` on it."""
    # The normal in units of L = sqrt(|b - a|^2 + |c - a|^2) (the projection is invariant to
    # its scale): the derivatives of 1 / |n|^2 divide by its powers up to the fourth, which
    # for millimetre triangles in metres would overflow float32.
    inverse = inverse_norm(jnp.sum((b - a) ** 2) + jnp.sum((c - a) ** 2))  # 1 / L, and 0 for a point
    n = jnp.cross((b - a) * inverse, (c - a) * inverse)
    nn = jnp.sum(n * n)
    safe = jnp.where(nn > 0, nn, 1.0)
    q = p - (jnp.sum((p - a) * n) / safe) * n  # projection onto the plane
    inside = nn > 0
    for u, w in ((a, b), (b, c), (c, a)):
        inside = inside & (jnp.sum(jnp.cross(w - u, q - u) * n) >= 0)
    edges = _nearest_candidate([(p, a, b), (p, b, c), (p, c, a)])
    return jnp.where(inside, safe_norm(p - jnp.where(inside, q, p + 1.0)), edges)


def segment_distance(a, b, c, d):
    """Distance (m) between segments `ab` and `cd` (each `(3,)`): between interior points where
    the closest pair is interior to both, else from an end point to the other segment.
    Finite, with finite gradients, for parallel and for zero-length segments."""
    d1, d2, r = b - a, d - c, a - c
    # The closest points' parameters s, t are ratios of products of four lengths: computed in
    # units of L = sqrt(|d1|^2 + |d2|^2), so that their derivatives, which divide by `denom`'s
    # powers up to the fourth, stay within float32's range for millimetre edges in metres.
    inverse = inverse_norm(jnp.sum(d1 * d1) + jnp.sum(d2 * d2))  # 1 / L, and 0 for two points
    u1, u2, w = d1 * inverse, d2 * inverse, r * inverse
    A, E, B = jnp.sum(u1 * u1), jnp.sum(u2 * u2), jnp.sum(u1 * u2)
    C, F = jnp.sum(u1 * w), jnp.sum(u2 * w)
    denom = A * E - B * B
    regular = denom > 1e-6 * A * E
    safe = jnp.where(regular, denom, 1.0)
    s, t = (B * F - C * E) / safe, (A * F - B * C) / safe
    interior = regular & (s > 0) & (s < 1) & (t > 0) & (t < 1)
    s, t = jnp.where(interior, s, 0.5), jnp.where(interior, t, 0.5)
    ends = _nearest_candidate([(a, c, d), (b, c, d), (c, a, b), (d, a, b)])
    return jnp.where(interior, safe_norm(a + s * d1 - (c + t * d2)), ends)


def _owned(rows: np.ndarray, n: int, pad: int) -> np.ndarray:
    """`(n, W)`: for each vertex, the indices of the `rows` whose first entry it is, padded with
    `pad`."""
    counts = np.bincount(rows[:, 0], minlength=n) if len(rows) else np.zeros(n, int)
    table = np.full((n, max(1, int(counts.max(initial=0)))), pad, dtype=np.int32)
    fill = np.zeros(n, int)
    for r, v in enumerate(rows[:, 0]):
        table[v, fill[v]] = r
        fill[v] += 1
    return table


def _longest_edge(x, edges) -> float:
    """The longest of `edges` `(E, 2)` (m) at concrete positions `x` `(N, d)`."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.max(np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)))


class SelfCollision(AbstractPotential):
    r"""A triangle mesh's soft repulsion from itself within a thickness (see
    `jaxparticles._forces.self_collision`): $E = \tfrac{k}{2}\max(h - d, 0)^2$ for each vertex
    and each triangle it does not belong to, and each pair of edges with no common vertex, at
    distance $d$.

    **Arguments:**

    - `triangles`: `(T, 3)` vertex indices.
    - `neighbors`: a [`jaxparticles.NeighborList`][] of the vertices, with `cutoff >= thickness
        + 2 × the longest edge` (build it with [`jaxparticles.self_collision_neighbors`][]);
        bring it up to date with `simulate(..., rebuild_every=)`.
    - `thickness`: $h$ (m), `> 0`: the distance the repulsion keeps between layers. Less than
        the distance between non-adjacent elements at rest (else the mesh pushes itself apart
        at rest; [`jaxparticles.scenes.cloth_mesh`][] checks that).
    - `stiffness`: $k$ (N/m), `>= 0`: the repulsion's force is $k(h - d)$, at most $k h$.
    - `hessian_mode`: an implicit step's linearisation, `"gauss-newton"` (default: $k\,\nabla
        d\,\nabla d^\top$ per pair, positive semi-definite, one rank-one block per pair) or
        `"projected"` (each pair's exact $12 \times 12$ Hessian projected to its positive part).
    - `active_capacity`: the implicit step's matrix holds the blocks of at most this many pairs
        within the thickness per vertex (default 16; a layer pressed on another has about 4–6
        per vertex). Beyond that the first ones are kept: the forces are always complete, the
        step's linearisation then leaves the rest out.
    """

    triangles: Int[Array, "T 3"]
    edges: Int[Array, "E 2"]
    triangles_of: Int[Array, "N Wt"]
    edges_of: Int[Array, "N We"]
    neighbors: NeighborList
    stiffness: Float[Array, ""]
    thickness: float = eqx.field(static=True)
    hessian_mode: str = eqx.field(static=True)
    active_capacity: int = eqx.field(static=True)

    definite_hessian: ClassVar[bool] = True

    def __init__(self, triangles, neighbors, thickness, stiffness, hessian_mode="gauss-newton", active_capacity=16):
        tri = np.asarray(triangles)
        if tri.ndim != 2 or tri.shape[1] != 3 or tri.shape[0] == 0 or not np.issubdtype(tri.dtype, np.integer):
            raise ValueError(f"SelfCollision.triangles: expected integer vertex indices of shape (T, 3), got {tri.shape}")
        if not isinstance(neighbors, NeighborList):
            raise ValueError(f"SelfCollision.neighbors: expected a jaxparticles.NeighborList, got {type(neighbors).__name__}")
        n = neighbors.reference.shape[0]
        if tri.min() < 0 or tri.max() >= n:
            raise ValueError(f"SelfCollision.triangles: vertex indices must lie in 0..{n - 1} (the neighbour list's vertices)")
        thickness = float(np.asarray(thickness))
        if not np.isfinite(thickness) or thickness <= 0:
            raise ValueError(f"SelfCollision.thickness: expected a finite thickness > 0 (m), got {thickness}")
        if hessian_mode not in ("gauss-newton", "projected"):
            raise ValueError(f"SelfCollision.hessian_mode: expected 'gauss-newton' or 'projected', got {hessian_mode!r}")
        edges = mesh_edges(tri)
        longest = _longest_edge(neighbors.reference, edges)
        if neighbors.cutoff < thickness + 2 * longest:
            raise ValueError(f"SelfCollision.neighbors: cutoff {neighbors.cutoff:g} m is less than the thickness plus twice "
                             f"the longest edge, {thickness + 2 * longest:g} m: pairs would be missed")
        self.triangles = jnp.asarray(tri, jnp.int32)
        self.edges = jnp.asarray(edges)
        self.triangles_of = jnp.asarray(_owned(tri, n, len(tri)))
        self.edges_of = jnp.asarray(_owned(edges, n, len(edges)))
        self.neighbors = neighbors
        self.thickness = thickness
        self.stiffness = as_float(stiffness, "SelfCollision.stiffness", sign="nonnegative")
        self.hessian_mode = hessian_mode
        if not isinstance(active_capacity, int) or active_capacity < 1:
            raise ValueError(f"SelfCollision.active_capacity: expected a positive integer, got {active_capacity!r}")
        self.active_capacity = active_capacity

    def check(self, x):
        n = self.neighbors.reference.shape[0]
        if x.shape[0] != n:
            raise ValueError(f"SelfCollision: the neighbour list has {n} vertices, the particles {x.shape[0]}")
        return x

    def _rows(self):
        """`(vt, vt_ok, ee, ee_ok)`: the candidate vertex–triangle rows `[p, a, b, c]` and
        edge–edge rows `[a, b, c, d]` `(R, 4)`, and which are real pairs."""
        nl = self.neighbors.check()
        i, j = nl.pairs[:, 0], nl.pairs[:, 1]
        T, E = self.triangles.shape[0], self.edges.shape[0]
        tri = jnp.concatenate([self.triangles, jnp.zeros((1, 3), jnp.int32)])  # (a pad row)
        edg = jnp.concatenate([self.edges, jnp.zeros((1, 2), jnp.int32)])
        # A vertex and the triangles listed under the other vertex of its pair, both ways.
        p = jnp.concatenate([i, j])[:, None]
        t = jnp.concatenate([self.triangles_of[j], self.triangles_of[i]])  # (2C, Wt)
        ok = jnp.concatenate([nl.mask, nl.mask])[:, None] & (t < T)
        corners = tri[t]  # (2C, Wt, 3)
        ok = ok & jnp.all(corners != p[..., None], axis=-1)
        vt = jnp.concatenate([jnp.broadcast_to(p[..., None], corners.shape[:-1] + (1,)), corners], axis=-1)
        # The edges listed under one vertex of a pair against those listed under the other.
        ei, ej = self.edges_of[i][:, :, None], self.edges_of[j][:, None, :]  # (C, We, 1), (C, 1, We)
        ei, ej = jnp.broadcast_arrays(ei, ej)
        ends = jnp.concatenate([edg[ei], edg[ej]], axis=-1)  # (C, We, We, 4)
        shared = (ends[..., :2, None] == ends[..., None, 2:]).any(axis=(-1, -2))
        ee_ok = nl.mask[:, None, None] & (ei < E) & (ej < E) & ~shared
        return vt.reshape(-1, 4), ok.reshape(-1), ends.reshape(-1, 4), ee_ok.reshape(-1)

    def _gaps(self, x):
        """`(rows (R, 4), ok (R,), gap (R,))`: every candidate row, whether it is a real pair, and
        $\\max(h - d, 0)$ (m) for it."""
        vt, vt_ok, ee, ee_ok = self._rows()
        stretched = jnp.max(safe_norm(x[self.edges[:, 0]] - x[self.edges[:, 1]]))
        x = eqx.error_if(x, self.neighbors.cutoff < self.thickness + 2 * stretched,
                         "SelfCollision: an edge stretched beyond what the neighbour list's cutoff covers (cutoff >= "
                         "thickness + 2 x longest edge); build the list with a larger cutoff")
        gap = lambda dist: jnp.maximum(self.thickness - dist, 0.0)
        pv = x[vt]
        d_vt = jax.vmap(point_triangle_distance)(pv[:, 0], pv[:, 1], pv[:, 2], pv[:, 3])
        pe = x[ee]
        d_ee = jax.vmap(segment_distance)(pe[:, 0], pe[:, 1], pe[:, 2], pe[:, 3])
        rows = jnp.concatenate([vt, ee])
        ok = jnp.concatenate([vt_ok, ee_ok])
        return rows, ok, jnp.where(ok, gap(jnp.concatenate([d_vt, d_ee])), 0.0)

    def potential_energy(self, x, m, t):
        del m, t
        _, _, gap = self._gaps(x)
        return 0.5 * self.stiffness * jnp.sum(gap * gap)

    def hessian(self, x, v, t, *, reverse_mode=False):
        del v, t, reverse_mode
        rows, ok, gap = self._gaps(jax.lax.stop_gradient(x))
        vt_rows = 2 * self.neighbors.capacity * self.triangles_of.shape[1]  # (rows before the edge pairs)
        # Only the pairs within the thickness have a block (the others' gap and its gradient
        # are zero, so is their block, in either mode): the first `active_capacity` of them.
        cap = min(rows.shape[0], self.active_capacity * x.shape[0])
        (active,) = jnp.nonzero(gap > 0, size=cap, fill_value=rows.shape[0])
        used = active < rows.shape[0]
        active = jnp.where(used, active, 0)
        kind, rows = active < vt_rows, rows[active]

        def behaviour(xs, e):  # the row's gap, (1,)
            d = jnp.where(kind[e], point_triangle_distance(*xs), segment_distance(*xs))
            return jnp.where(used[e], jnp.maximum(self.thickness - d, 0.0), 0.0)[None]

        m = rows.shape[0]
        ks = jnp.broadcast_to(self.stiffness, (m,))
        energy = lambda xs, e: 0.5 * ks[e] * jnp.sum(behaviour(xs, e) ** 2)
        stiff, _ = _hessian.element_blocks(energy, behaviour, x[rows], ks, jnp.zeros((m,), x.dtype), self.hessian_mode)
        return _hessian.ElementHessian(rows, stiff, None, x.shape[0])


def self_collision_neighbors(x, triangles, thickness, *, skin=None, capacity=None, **kwargs) -> NeighborList:
    """The [`jaxparticles.NeighborList`][] a [`jaxparticles.SelfCollision`][] of the mesh
    `triangles` `(T, 3)` needs at vertex positions `x` `(N, 3)`: cutoff the thickness plus
    twice the longest edge (times 1.25, for edges to stretch), skin (default) one thickness.
    Other keywords go to [`jaxparticles.neighbor_list`][]."""
    from .._neighbors import neighbor_list

    longest = _longest_edge(x, mesh_edges(triangles))
    skin = float(thickness) if skin is None else skin
    return neighbor_list(jnp.asarray(x, jnp.result_type(float)), float(thickness) + 2.5 * longest, skin=skin,
                         capacity=capacity, **kwargs)
