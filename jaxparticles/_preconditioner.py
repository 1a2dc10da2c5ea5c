r"""Preconditioners: the two-level one for the implicit steps' conjugate gradients on grid
cloth, and the band factorisation for hard constraints on a chain (`band_preconditioner`).

An implicit step solves $A\,\Delta v = b$ with $A = M + \alpha D + \beta K$ (see
`jaxparticles._solver.implicit`). A Jacobi preconditioner removes the spread of the diagonal
but not that of the stiffness: on a cloth of side $n$ the smoothest modes of $\beta K$ are
about $n^2$ times softer than its stiffest, so conjugate gradients need of order $n$
iterations. The coarse space of aggregates fixes the smooth modes: the particles are grouped
into blocks of the grid (aggregates), $P$ maps each group's velocity to its particles (one
velocity per group: piecewise constant), and the Galerkin matrix
$A_c = P^\top A P$ (`(G d, G d)` for `G` groups) is factorised once a step. The preconditioner
is the additive two-level one,

$$z = \operatorname{diag}(A)^{-1} r + P A_c^{-1} P^\top r,$$

symmetric positive definite, so conjugate gradients stay conjugate gradients (Vaněk, Mandel &
Brezina, *Algebraic multigrid by smoothed aggregation*, Computing 56, 1996, for aggregation;
Toselli & Widlund, *Domain Decomposition Methods*, 2005, for additive two-level methods).

$A_c$ is assembled from the pairs' own blocks and the masses, without products with $A$: a
pair inside one group adds nothing, a pair across two groups adds its block to both groups'
diagonal and subtracts it between them. A grid family's blocks (`AbstractHessian.grid_blocks`)
are summed over the aggregates by reshaping the grid into blocks: which two groups a pair
joins depends only on its first node's place in its block, so each block's sums are one
contraction. Other pairs' blocks (`AbstractHessian.pair_blocks`) are added by scatter. Parts
of the linearisation that are not pair blocks (a collider's penalty, drag) are in $A$ but not in
$A_c$: the preconditioner is then less exact, never wrong (conjugate gradients converge to the
same solution with any symmetric positive definite preconditioner).

The aggregates are blocks of the grid of a grid interaction that holds every particle
(`GridSprings`, `layout="grid"` cloths): about `COARSE_GROUPS` of them, 8 × 8 on a 64 × 64
cloth. Without such a grid, the preconditioner is Jacobi's alone.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import Array, Float

from ._grid import grid_region

# About this many aggregates: the coarse matrix is then at most (G d)^2 = 192^2 floats in 3-d, a
# dense factorisation that is small next to a step's iterations (the solvers guide times it), while
# each aggregate still spans many particles.
COARSE_GROUPS = 64


class Aggregation:
    """The blocks of a C-ordered grid of `shape`: `ceil(n_k / g)` nodes along axis `k`, with
    `g = round(COARSE_GROUPS^(1/len(shape)))` blocks along each axis (fewer on a short axis).
    The grid, padded to whole blocks, is viewed as `(c_0, s_0, c_1, s_1, ...)` (block, place in
    the block, along each axis), so sums over blocks (`restrict`) and spreading back
    (`prolong`) are reshapes."""

    def __init__(self, shape: tuple[int, ...]):
        per_axis = max(1, round(COARSE_GROUPS ** (1.0 / len(shape))))
        self.shape = tuple(shape)
        self.sizes = tuple(max(1, math.ceil(n / per_axis)) for n in shape)
        self.counts = tuple(math.ceil(n / s) for n, s in zip(shape, self.sizes))
        self.n_groups = int(np.prod(self.counts))

    def groups(self) -> np.ndarray:
        """Each node's block `(prod(shape),)`, numbered in C order over the blocks."""
        coords = np.meshgrid(*[np.arange(n) // s for n, s in zip(self.shape, self.sizes)], indexing="ij")
        return np.ravel_multi_index(coords, self.counts).ravel()

    def blocked(self, a: Array, region=None) -> Array:
        """`a` `(*region_shape, ...)` on the nodes `region` (slices; default the whole grid),
        zero elsewhere, as `(c_0, s_0, c_1, s_1, ..., ...)`."""
        region = region or tuple(slice(0, n) for n in self.shape)
        rest = a.ndim - len(self.shape)
        pad = [(r.start, c * s - r.stop) for r, s, c in zip(region, self.sizes, self.counts)] + [(0, 0)] * rest
        return jnp.pad(a, pad).reshape(sum(((c, s) for c, s in zip(self.counts, self.sizes)), ()) + a.shape[len(self.shape):])

    def restrict(self, a: Array) -> Array:
        """`a` `(prod(shape), ...)` summed over each block: `(G, ...)`."""
        D = len(self.shape)
        g = self.blocked(a.reshape(*self.shape, *a.shape[1:]))
        return g.sum(axis=tuple(1 + 2 * k for k in range(D))).reshape(self.n_groups, *a.shape[1:])

    def prolong(self, z: Array) -> Array:
        """Each block's value `z` `(G, ...)` at every one of its nodes: `(prod(shape), ...)`."""
        rest = z.shape[1:]
        g = jnp.broadcast_to(z.reshape(sum(((c, 1) for c in self.counts), ()) + rest),
                             sum(((c, s) for c, s in zip(self.counts, self.sizes)), ()) + rest)
        g = g.reshape(*(c * s for c, s in zip(self.counts, self.sizes)), *rest)[tuple(slice(0, n) for n in self.shape)]
        return g.reshape(int(np.prod(self.shape)), *rest)

    def shifts(self, offset: tuple[int, ...]):
        """For the pairs `(q, q + offset)` of the grid: each block shift `δ` (`block(q + offset) =
        block(q) + δ`) with the places in the block `(slice per axis)` of the nodes `q` whose
        pairs make it. The shift depends only on a node's place, `δ_k = (r_k + o_k) // s_k`."""
        per_axis = []
        for o, s in zip(offset, self.sizes):
            delta = (np.arange(s) + o) // s
            per_axis.append([(int(v), slice(int(np.argmax(delta == v)), int(s - np.argmax(delta[::-1] == v))))
                             for v in np.unique(delta)])
        combos = [((), ())]
        for runs in per_axis:
            combos = [(d + (v,), sl + (r,)) for d, sl in combos for v, r in runs]
        return combos


def coarse_matrix(lin, alpha, beta, agg: Aggregation, mass: Float[Array, "N"], mask: Float[Array, "N"],
                  d: int) -> Float[Array, "Gd Gd"]:
    r"""$P^\top S A S P$ for the blocks `agg`, with $S$ the free particles' `mask` and
    $A = M + \alpha D + \beta K$ as far as the linearisation `lin` has pair blocks: its grid
    families on `agg`'s grid (`AbstractHessian.grid_blocks`) and its other pairs
    (`AbstractHessian.pair_blocks`); the identity on blocks without a free particle (so that
    it is positive definite). No derivative flows through it."""
    G, D = agg.n_groups, len(agg.shape)
    dtype = mass.dtype
    free_mass = agg.restrict(mass * mask)
    diagonal = jnp.where(free_mass > 0, free_mass, 1.0)[:, None, None] * jnp.eye(d, dtype=dtype)
    grid_mask = mask.reshape(agg.shape)
    # A pair (q, q + o) of weights m_q, m_{q+o} (the free mask) adds B m_q at (g, g), B m_{q+o}
    # at (g', g') and -B m_q m_{q+o} at (g, g') and (g', g), for g = block(q), g' = g + δ. For
    # each shift δ the three sums over a block's pairs, (G, 3, d, d), are one contraction of
    # the blocked grid with the weights and which shift each place in a block makes.
    letters, places = "abcdefgh"[:D], "ijklmnop"[:D]
    grid = "".join(c + r for c, r in zip(letters, places))
    contraction = f"{grid}w,{grid}xy->{letters}wxy"
    sums = {}
    for shape, offset, B in lin.grid_blocks(alpha, beta):
        if tuple(shape) != agg.shape:
            continue
        a, b = grid_region(shape, offset)
        ma, mb = grid_mask[a], grid_mask[b]
        weights = agg.blocked(jnp.stack([ma, mb, ma * mb], axis=-1), a)
        shifts = agg.shifts(offset)
        one_hot = np.zeros(sum(((1, size) for size in agg.sizes), ()) + (len(shifts),), dtype)
        for k, (_, where) in enumerate(shifts):
            one_hot[tuple(x for r in where for x in (slice(None), r)) + (k,)] = 1
        weights = (weights[..., None, :] * one_hot[..., None]).reshape(*weights.shape[:-1], -1)
        S = jnp.einsum(contraction, weights, agg.blocked(jax.lax.stop_gradient(B), a))
        S = S.reshape(G, len(shifts), 3, d, d)
        for k, (delta, _) in enumerate(shifts):
            sums[delta] = sums[delta] + S[:, k] if delta in sums else S[:, k]
    rows, cols, values = [], [], []
    blocks = np.stack(np.meshgrid(*[np.arange(c) for c in agg.counts], indexing="ij"), -1).reshape(-1, D)
    for delta, S in sums.items():
        target = blocks + np.asarray(delta)
        valid = np.all((target >= 0) & (target < np.asarray(agg.counts)), axis=1)
        gi, gj = np.flatnonzero(valid), np.ravel_multi_index(target[valid].T, agg.counts)
        diagonal = diagonal + S[:, 0]
        if not any(delta):  # both ends in one block
            diagonal = diagonal + S[:, 1] - 2 * S[:, 2]
            continue
        rows += [gj, gi, gj]
        cols += [gj, gj, gi]
        values += [S[gi, 1], -S[gi, 2], -S[gi, 2]]
    out = jnp.zeros((G, G, d, d), dtype).at[np.arange(G), np.arange(G)].set(diagonal)
    if rows:
        out = out.at[np.concatenate(rows), np.concatenate(cols)].add(jnp.concatenate(values))
    groups = jnp.asarray(agg.groups())
    for i, j, B in lin.pair_blocks(alpha, beta):
        B = jax.lax.stop_gradient(B)
        gi, gj, mi, mj = groups[i], groups[j], mask[i], mask[j]
        both = (mi * mj)[:, None, None]
        out = (out.at[gi, gi].add(B * mi[:, None, None]).at[gj, gj].add(B * mj[:, None, None])
               .at[gi, gj].add(-B * both).at[gj, gi].add(-B * both))
    return jnp.transpose(out, (0, 2, 1, 3)).reshape(G * d, G * d)


class CoarseCorrection(eqx.Module):
    r"""$r \mapsto P A_c^{-1} P^\top r$ `(N, d) -> (N, d)`: the coarse part of the two-level
    preconditioner, from the Cholesky factor `L` of $A_c$ on the blocks of a grid of `shape`;
    zero where the factorisation failed (`ok` false) and on pinned particles (`mask` 0)."""

    shape: tuple[int, ...] = eqx.field(static=True)
    L: Array
    ok: Array
    mask: Array

    def __call__(self, r):
        agg = Aggregation(self.shape)
        rc = agg.restrict(r * self.mask[:, None])
        zc = jax.scipy.linalg.cho_solve((self.L, True), rc.reshape(-1)).reshape(rc.shape)
        return jnp.where(self.ok, agg.prolong(zc) * self.mask[:, None], 0.0)


def coarse_correction(lin, alpha, beta, mass: Float[Array, "N"], mask: Float[Array, "N"], d: int) -> CoarseCorrection | None:
    r"""The coarse part $r \mapsto P A_c^{-1} P^\top r$ `(N, d) -> (N, d)` of the two-level
    preconditioner for the step matrix $M + \alpha D + \beta K$ of the linearisation `lin`, or
    `None` where no grid interaction lays out every particle. No derivative flows through it:
    it changes the iterations, not the solution. A factorisation that failed (non-finite)
    gives no correction (Jacobi's alone)."""
    shape = lin.grid_shape()
    if shape is None or int(np.prod(shape)) != mass.shape[0]:
        return None
    agg = Aggregation(shape)
    alpha, beta, mass, mask = jax.lax.stop_gradient((alpha, beta, mass, mask))
    A = coarse_matrix(lin, alpha, beta, agg, mass, mask, d)
    L = jnp.linalg.cholesky(A)
    ok = jnp.all(jnp.isfinite(L))
    L = jnp.where(ok, L, jnp.eye(L.shape[0], dtype=L.dtype))
    return CoarseCorrection(tuple(shape), L, ok, mask)


# -- the band of a banded matrix (hard constraints on a chain) ---------------------------------


def band_preconditioner(matvec, n: int, b: int, dtype) -> lx.AbstractLinearOperator:
    r"""$(L D L^\top)^{-1}$ for the `n × n` symmetric matrix of `matvec` whose half-bandwidth
    is `b`: its band read off `2b + 1` products (with the sums of every `(2b+1)`-th unit
    vector), factorised in `O(n b²)` (a chain's tridiagonal `J W Jᵀ`: three products and a
    linear-time factorisation). In float64 it is about the exact inverse; in float32 its
    assembled entries are rounded, so conjugate gradients on the matrix-free products refine
    its solution in a few iterations. Pivots that vanish (a row without a free particle) are
    replaced by the row's diagonal or 1, so the preconditioner is positive definite. No
    derivative flows through it: it changes iterations, not the solution."""
    w = 2 * b + 1
    i = jnp.arange(n)
    probes = jax.vmap(matvec)(jnp.stack([(i % w == r).astype(dtype) for r in range(w)]))  # (w, n)
    # lower[i, k] = A[i, i - b + k], k = 0 .. b (k = b: the diagonal)
    lower = jnp.stack([jnp.where(i - b + k >= 0, probes[(i - b + k) % w, i], 0.0) for k in range(b + 1)], axis=1)
    L, D = _ldl(jax.lax.stop_gradient(lower))
    # For Lᵀ x = z, from the last row: x_i = z_i - Σ_{t=1..b} L[i + t, i] x_{i + t}; below[i, t-1]
    # is L[i + t, i] (once here, not in every iteration's solve).
    later = jnp.concatenate([L, jnp.zeros((b, b), dtype)])
    below = jnp.stack([later[1 + t:1 + t + n, b - 1 - t] for t in range(b)], axis=1) if b else None

    def solve(r):
        if b == 0:
            return r / D
        y = jax.lax.scan(lambda prev, row: _shift_in(prev, row[1] - jnp.dot(row[0], prev)), jnp.zeros(b, dtype),
                         (L, r))[1]
        x = jax.lax.scan(lambda nxt, row: _shift_out(nxt, row[1] - jnp.dot(row[0], nxt)), jnp.zeros(b, dtype),
                         (below, y / D), reverse=True)[1]
        return x

    return lx.FunctionLinearOperator(solve, jax.ShapeDtypeStruct((n,), dtype),
                                     (lx.symmetric_tag, lx.positive_semidefinite_tag))


def _shift_in(window, value):
    """The window of the last `b` values, with `value` appended; and `value`."""
    return jnp.concatenate([window[1:], value[None]]), value


def _shift_out(window, value):
    """The window of the next `b` values, with `value` put first; and `value`."""
    return jnp.concatenate([value[None], window[:-1]]), value


def _ldl(lower):
    """`L` (the `b` entries left of each row's diagonal, `L[i, jj] = L_{i, i-b+jj}`) and `D` of
    the band `lower` `(n, b + 1)` (`A[i, i-b+k]`), row by row (`lax.scan`)."""
    b = lower.shape[1] - 1
    dtype = lower.dtype
    tiny = 1e3 * jnp.finfo(dtype).eps

    def row(carry, a):
        Lw, Dw = carry  # the last b rows of L (each its own b entries) and their pivots
        Li = jnp.zeros(b, dtype)
        for jj in range(b):  # column j = i - b + jj
            s = a[jj] - sum(Li[kk] * Lw[jj, kk - jj + b] * Dw[kk] for kk in range(jj))
            Li = Li.at[jj].set(jnp.where(Dw[jj] > 0, s / jnp.where(Dw[jj] > 0, Dw[jj], 1.0), 0.0))
        diag = a[b]
        Di = diag - jnp.sum(Li * Li * Dw)
        Di = jnp.where(Di > tiny * jnp.abs(diag), Di, jnp.where(diag > 0, diag, 1.0))
        return (jnp.concatenate([Lw[1:], Li[None]]), jnp.concatenate([Dw[1:], Di[None]])), (Li, Di)

    _, (L, D) = jax.lax.scan(row, (jnp.zeros((b, b), dtype), jnp.zeros(b, dtype)), lower)
    return L, D
