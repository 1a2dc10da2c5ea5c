r"""Triangle-mesh cloth: Baraff & Witkin's stretch and shear conditions on triangles and a
dihedral-angle bending condition on the hinges between them, as behaviour functions.

Each is an [`jaxparticles.AbstractRowBehaviour`][] for a [`jaxparticles.Constraint`][], which
makes it the energy $E = \tfrac{k_s}{2} c \cdot c$ and the dissipation
$D = \tfrac{k_d}{2} \dot c \cdot \dot c$ of the lecture's behaviour functions: the forces by
`jax.grad`, the damping from $\dot c$ (Baraff & Witkin, *Large Steps in Cloth Simulation*,
SIGGRAPH 1998, §4–5), and, in an implicit step, each element's Hessian block projected to its
positive part.

A triangle $(x_0, x_1, x_2)$ with rest-space coordinates $(u_i, v_i)$ maps the material
directions to world space by $[w_u\ w_v] = [\Delta x_1\ \Delta x_2]
\begin{bmatrix}\Delta u_1 & \Delta u_2\\ \Delta v_1 & \Delta v_2\end{bmatrix}^{-1}$, with
$\Delta x_i = x_i - x_0$ (and likewise for $u$, $v$); its rest area is
$a = \tfrac12 |\Delta u_1 \Delta v_2 - \Delta u_2 \Delta v_1|$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._numerics import cross, inverse_norm, safe_norm, safe_unit
from .._validation import concrete
from .constraint import AbstractRowBehaviour


def _checked(indices, index_name: str, k: int, points, point_name: str, d: int, owner: str):
    """`indices` `(M, k)` and finite `points` `(N, d)` as NumPy arrays, the indices within
    `0..N-1` (JAX would clamp them silently); else a `ValueError` naming the field."""
    idx = np.asarray(indices)
    pts = np.asarray(points, dtype=np.float64)
    if idx.ndim != 2 or idx.shape[1] != k:
        raise ValueError(f"{owner}.{index_name}: expected shape (M, {k}), got {idx.shape}")
    if pts.ndim != 2 or pts.shape[1] != d or not np.all(np.isfinite(pts)):
        raise ValueError(f"{owner}.{point_name}: expected finite values of shape (N, {d}), got shape {pts.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= pts.shape[0]):
        raise ValueError(f"{owner}.{index_name}: vertex indices must lie in 0..{pts.shape[0] - 1}")
    return idx, pts


def rest_frames(triangles, uv, owner: str):
    """`(inverse, area)`: each triangle's inverse rest-space edge matrix `(T, 2, 2)` and rest
    area `(T,)` from its vertices' `uv` `(N, 2)`. Raises `ValueError` naming the first triangle
    with a repeated vertex or zero rest area."""
    tri, uv = _checked(triangles, "triangles", 3, uv, "uv", 2, owner)
    repeated = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    if np.any(repeated):
        t = int(np.argmax(repeated))
        raise ValueError(f"{owner}.triangles: triangle {t} {tri[t].tolist()} repeats a vertex")
    du = uv[tri[:, 1:]] - uv[tri[:, :1]]  # (T, 2 edges, 2 coords)
    edges = np.swapaxes(du, 1, 2)  # columns: the two edges, rows: u and v
    det = edges[:, 0, 0] * edges[:, 1, 1] - edges[:, 0, 1] * edges[:, 1, 0]
    scale = np.maximum(np.sum(du**2, axis=(1, 2)), np.finfo(float).tiny)
    degenerate = np.abs(det) <= 1e-12 * scale
    if np.any(degenerate):
        t = int(np.argmax(degenerate))
        raise ValueError(f"{owner}.triangles: triangle {t} {tri[t].tolist()} has zero rest area (its uv "
                         f"{uv[tri[t]].tolist()} are collinear)")
    inverse = np.linalg.inv(edges)
    return inverse, 0.5 * np.abs(det)


# The triangle's edges x1 - x0 and x2 - x0 as the columns of xs^T @ _EDGES.
_EDGES = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])


def _material_directions(inverse, xs):
    """`w` `(d, 2)`: the world-space images of the rest-space u and v directions, one
    contraction of the vertices `xs` `(3, d)` with a constant (as `_numerics.cross`: every
    derivative is a contraction too, not the pads and slices of row differences)."""
    return jnp.einsum("kd,ke->de", xs, jnp.asarray(_EDGES, xs.dtype) @ inverse)


class StretchCondition(AbstractRowBehaviour):
    r"""Baraff–Witkin's stretch condition along one material direction of each triangle,
    $c = a\,(|w_u| - b_u)$ (`axis=0`, the warp) or $c = a\,(|w_v| - b_v)$ (`axis=1`, the weft):
    zero when the cloth is at its rest length `b` (1) along that direction. For a
    [`jaxparticles.Constraint`][] over the triangles `(T, 3)`; two of them, one per axis, give
    the warp and weft their own stiffness. Units of `c`: m² (an area times a strain), so the
    constraint's stiffness is in J/m⁴.

    **Arguments:** `triangles` `(T, 3)` vertex indices, `uv` `(N, 2)` the vertices' rest-space
    coordinates (m), `axis` 0 or 1, `rest` the rest stretch `b` (scalar or `(T,)`, > 0;
    default 1). A repeated vertex or a triangle of zero rest area is a `ValueError` naming the
    triangle. Finite with finite derivatives when a triangle collapses at run time."""

    inverse: Float[Array, "T 2 2"]
    area: Float[Array, " T"]
    rest: Float[Array, " T"]
    axis: int = eqx.field(static=True)

    def __init__(self, triangles, uv, axis: int, rest=1.0):
        if axis not in (0, 1):
            raise ValueError(f"StretchCondition.axis: expected 0 (u, warp) or 1 (v, weft), got {axis!r}")
        inverse, area = rest_frames(triangles, uv, "StretchCondition")
        b = concrete(rest)
        if b is not None and not (np.all(np.isfinite(b)) and np.all(b > 0)):
            raise ValueError("StretchCondition.rest: the rest stretch must be finite and > 0")
        dtype = jnp.asarray(1.0).dtype
        self.inverse, self.area = jnp.asarray(inverse, dtype), jnp.asarray(area, dtype)
        self.rest = jnp.broadcast_to(jnp.asarray(rest, dtype), self.area.shape)
        self.axis = axis

    def __call__(self, xs):
        w = _material_directions(self.inverse, xs)
        return self.area * (safe_norm(w[:, self.axis]) - self.rest)


class ShearCondition(AbstractRowBehaviour):
    r"""Baraff–Witkin's shear condition of each triangle, $c = a\, w_u \cdot w_v$: zero while
    the material directions stay perpendicular. For a [`jaxparticles.Constraint`][] over the
    triangles `(T, 3)`; `triangles` and `uv` as for [`jaxparticles.StretchCondition`][]. Units of
    `c`: m²."""

    inverse: Float[Array, "T 2 2"]
    area: Float[Array, " T"]

    def __init__(self, triangles, uv):
        inverse, area = rest_frames(triangles, uv, "ShearCondition")
        dtype = jnp.asarray(1.0).dtype
        self.inverse, self.area = jnp.asarray(inverse, dtype), jnp.asarray(area, dtype)

    def __call__(self, xs):
        w = _material_directions(self.inverse, xs)
        return self.area * jnp.dot(w[:, 0], w[:, 1])


def hinges(triangles) -> np.ndarray:
    """The interior edges of a triangle mesh as hinges `(E, 4)`: the edge's two vertices, then
    the vertex opposite it in each of its two triangles. An edge of more than two triangles is a
    `ValueError` (the mesh is not a manifold there)."""
    tri = np.asarray(triangles)
    owners: dict[tuple[int, int], list[int]] = {}
    for t, (a, b, c) in enumerate(tri.tolist()):
        for i, j, k in ((a, b, c), (b, c, a), (c, a, b)):
            owners.setdefault((min(i, j), max(i, j)), []).append(k)
    out = []
    for (i, j), opposite in sorted(owners.items()):
        if len(opposite) > 2:
            raise ValueError(f"hinges: the edge ({i}, {j}) belongs to {len(opposite)} triangles; a cloth mesh "
                             "edge belongs to one or two")
        if len(opposite) == 2:
            out.append((i, j, opposite[0], opposite[1]))
    return np.array(out, dtype=np.int32).reshape(-1, 4)


def mesh_edges(triangles) -> np.ndarray:
    """The unique edges `(E, 2)` of triangles `(T, 3)`, each as `(min, max)` vertex index."""
    tri = np.asarray(triangles)
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0).astype(np.int32)


def _safe_atan2(y, x):
    ok = x * x + y * y > jnp.finfo(jnp.result_type(x, y)).tiny
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def dihedral_angle(xs):
    r"""The signed bending angle $\theta$ across the hinge `xs` `(4, 3)` (edge $x_0 x_1$,
    opposite vertices $x_2$, $x_3$): 0 when the two triangles are coplanar (unfolded), from
    $\sin\theta = (\hat n_1 \times \hat n_2) \cdot \hat e$ and $\cos\theta = \hat n_1 \cdot \hat n_2$
    with $n_1 = e \times (x_2 - x_0)$, $n_2 = (x_3 - x_0) \times e$, $e = x_1 - x_0$ (Bridson,
    Marino & Fedkiw, SCA 2003). Finite, with finite derivatives, where a triangle collapses.

    `atan2` is invariant to its arguments' common scale, so the normals are not normalised:
    both arguments are $|n_1||n_2| = |e|^2 h_1 h_2$ (the triangles' heights $h$ over the edge)
    times $(\sin\theta, \cos\theta)$, and are divided by $|e|^4$ to the shape's ratio
    $h_1 h_2 / |e|^2$, independent of the mesh's size. The derivatives of `atan2` divide by
    the square of its arguments' squared norm (their second) and its cube (their third), which
    for millimetre triangles in metres, undivided, would underflow float32."""
    e = xs[1] - xs[0]
    n1 = cross(e, xs[2] - xs[0])
    n2 = cross(xs[3] - xs[0], e)
    ee = jnp.dot(e, e)
    ok = ee > jnp.sqrt(jnp.finfo(ee.dtype).tiny)  # (so that 1 / |e|^4 is finite; else collapsed: 0)
    scale = inverse_norm(jnp.where(ok, ee, 0.0)) ** 4
    return _safe_atan2(scale * jnp.dot(cross(n1, n2), safe_unit(e)), scale * jnp.dot(n1, n2))


# The rest angles of many hinges `(E, 4, 3)` -> `(E,)`, in one compiled program (op by op, each
# operation would compile its own).
_dihedral_angles = jax.jit(jax.vmap(dihedral_angle))


class BendCondition(AbstractRowBehaviour):
    r"""Discrete-shell bending across each hinge (Grinspun, Hirani, Desbrun & Schröder,
    *Discrete Shells*, SCA 2003): $c = \sqrt{w}\,(\theta - \bar\theta)$ with $\theta$ the
    hinge's `dihedral_angle`, $\bar\theta$ its rest angle and the weight
    $w = |\bar e|^2 / (\bar A_1 + \bar A_2)$ of the rest edge length and the two triangles'
    rest areas, so that $E = \tfrac{k}{2}\sum w (\theta - \bar\theta)^2$ is a discrete
    $\tfrac{k}{2}\int (2H)^2\, dA$ (mean curvature $H$; exact in the limit on a regular grid of
    right triangles bent about one of its axes; other triangle shapes converge to a multiple).
    `k` is in J (N·m). For a [`jaxparticles.Constraint`][] over the hinges `(E, 4)` (`hinges`)
    in 3-d.

    **Arguments:** `hinge_indices` `(E, 4)`, `rest_x` `(N, 3)` the rest positions (the rest
    angles and weights come from them; a flat rest state gives $\bar\theta = 0$), or
    `rest_angle` `(E,)` to set the angles yourself. A hinge whose triangles have zero rest area
    is a `ValueError`."""

    weight: Float[Array, " E"]
    rest_angle: Float[Array, " E"]

    def __init__(self, hinge_indices, rest_x, rest_angle=None):
        h, x = _checked(hinge_indices, "hinge_indices", 4, rest_x, "rest_x", 3, "BendCondition")
        e = x[h[:, 1]] - x[h[:, 0]]
        a1 = 0.5 * np.linalg.norm(np.cross(e, x[h[:, 2]] - x[h[:, 0]]), axis=1)
        a2 = 0.5 * np.linalg.norm(np.cross(x[h[:, 3]] - x[h[:, 0]], e), axis=1)
        lengths = np.sum(e * e, axis=1)
        flat = (a1 <= 1e-12 * np.maximum(lengths, 1e-300)) | (a2 <= 1e-12 * np.maximum(lengths, 1e-300))
        if np.any(flat):
            k = int(np.argmax(flat))
            raise ValueError(f"BendCondition.hinge_indices: hinge {k} {h[k].tolist()} has a triangle of zero rest area")
        dtype = jnp.asarray(1.0).dtype
        self.weight = jnp.asarray(lengths / (a1 + a2), dtype)
        if rest_angle is None:
            rest_angle = np.asarray(_dihedral_angles(jnp.asarray(x[h]))) if len(h) else np.zeros(0)
        self.rest_angle = jnp.broadcast_to(jnp.asarray(rest_angle, dtype), self.weight.shape)

    def __call__(self, xs):
        if xs.shape[-1] != 3:
            raise ValueError(f"BendCondition: hinges bend in 3-d; got positions of dimension {xs.shape[-1]}")
        return jnp.sqrt(self.weight) * (dihedral_angle(xs) - self.rest_angle)
