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

With linear modes (`Aggregation(shape, linear=True)`, the reverse pass's transposed solves)
$P$ maps each block's constant and one slope along each grid axis to its particles, $v_q =
a_g + \sum_k b_{g,k}\,\xi_k(q)$, on fewer, larger blocks (about `COARSE_MODES` unknowns per
component). A smooth field is then resolved to first order within each block, where the
constant modes leave its slope to the iterations (the right-hand sides of a reverse pass are a
loss's cotangents, smooth across the cloth). Each pair's contribution is weighted by the modes
at its two particles, $B \otimes \phi_q \phi_{q'}^\top$; the modes depend only on a node's
place in its block, so the assembly is the same contraction per family, with more weights.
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
# With linear modes (`Aggregation(shape, linear=True)`: D + 1 of them per aggregate on a D-axis
# grid) about this many coarse unknowns per component: 6 x 6 aggregates of 3 modes on a 2-d grid,
# 3 x 3 x 3 of 4 on a 3-d one; (G (D + 1) d)^2 = 324^2 floats in 3-d.
COARSE_MODES = 108


def _slope(size: int) -> np.ndarray:
    """A linear mode's values at the places of a block of `size` nodes along its axis,
    `(r - (size - 1)/2) / size` (within ±1/2)."""
    return (np.arange(size) - (size - 1) / 2) / size


class Aggregation:
    r"""The blocks of a C-ordered grid of `shape`: `ceil(n_k / g)` nodes along axis `k`, with
    `g = round(COARSE_GROUPS^(1/len(shape)))` blocks along each axis (fewer on a short axis).
    The grid, padded to whole blocks, is viewed as `(c_0, s_0, c_1, s_1, ...)` (block, place in
    the block, along each axis), so sums over blocks (`restrict`) and spreading back
    (`prolong`) are reshapes.

    With `linear`, each block has `D + 1` modes on a `D`-axis grid (`COARSE_MODES / (D + 1)`
    blocks): a constant and one linear function of each axis, $\xi_k = (r_k - (s_k - 1)/2) / s_k$
    at place $r_k$ of a block of $s_k$ nodes (within $\pm 1/2$). A coarse vector is `(G k,
    ...)`, mode `j` of block `g` at `g k + j`; without `linear`, `k = 1`: one velocity per
    block."""

    def __init__(self, shape: tuple[int, ...], linear: bool = False):
        D = len(shape)
        groups = COARSE_MODES / (D + 1) if linear else COARSE_GROUPS
        per_axis = max(1, round(groups ** (1.0 / D)))
        self.shape = tuple(shape)
        self.linear = linear
        self.sizes = tuple(max(1, math.ceil(n / per_axis)) for n in shape)
        self.counts = tuple(math.ceil(n / s) for n, s in zip(shape, self.sizes))
        self.n_groups = int(np.prod(self.counts))
        self.n_modes = D + 1 if linear else 1

    def modes(self) -> np.ndarray:
        """Each place's mode values, `(s_0, ..., s_{D-1}, k)` (`1` alone without `linear`)."""
        places = np.meshgrid(*[np.arange(s) for s in self.sizes], indexing="ij")
        values = [np.ones(self.sizes)]
        if self.linear:
            values += [_slope(s)[r] for r, s in zip(places, self.sizes)]
        return np.stack(values, axis=-1)

    def node_modes(self) -> np.ndarray:
        """Each node's values of its block's modes, `(prod(shape), k)`."""
        coords = np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij")
        return self.modes()[tuple((c % s).ravel() for c, s in zip(coords, self.sizes))]

    def basis(self) -> np.ndarray:
        """The prolongation `(prod(shape), G k)` as a dense matrix (for checks): node `q`'s value
        of each block's modes, zero outside its block. `prolong` and `restrict` apply it and its
        transpose."""
        k, values = self.n_modes, self.node_modes()
        P = np.zeros((values.shape[0], self.n_groups * k))
        for j in range(k):
            P[np.arange(values.shape[0]), self.groups() * k + j] = values[:, j]
        return P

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

    def _blocked_modes(self, rest: int, dtype):
        """Each mode's values laid out as a block `(1, s_0, 1, s_1, ..., 1 per trailing axis)`
        (the constant mode as a scalar 1)."""
        modes = self.modes()
        shape = sum(((1, size) for size in self.sizes), ()) + (1,) * rest
        return [1 if j == 0 else jnp.asarray(modes[..., j].reshape(shape), dtype) for j in range(self.n_modes)]

    def _letters(self):
        D = len(self.shape)
        return "".join(c + r for c, r in zip("abcdefgh"[:D], "ijklmnop"[:D])), "abcdefgh"[:D], "ijklmnop"[:D]

    def restrict(self, a: Array) -> Array:
        """`a` `(prod(shape), ...)` summed over each block, weighted by each mode: `(G k, ...)`
        (the transpose of `prolong`)."""
        D = len(self.shape)
        g = self.blocked(a.reshape(*self.shape, *a.shape[1:]))
        places = tuple(1 + 2 * k for k in range(D))
        if not self.linear:
            return g.sum(axis=places).reshape(self.n_groups, *a.shape[1:])
        # Each linear mode varies along one axis: its sum is the sum over the other places,
        # `within[k]` (c_0, ..., s_k, ..., c_{D-1}, ...), weighted along that axis.
        within = [g.sum(axis=tuple(p for p in places if p != 1 + 2 * k)) for k in range(D)]
        out = [within[0].sum(axis=1)]
        for k, size in enumerate(self.sizes):
            out.append(jnp.tensordot(within[k], jnp.asarray(_slope(size), a.dtype), axes=([1 + k], [0])))
        out = jnp.stack(out, axis=D)
        return out.reshape(self.n_groups * self.n_modes, *a.shape[1:])

    def prolong(self, z: Array) -> Array:
        """Each block's modes `z` `(G k, ...)` summed at every one of its nodes: `(prod(shape),
        ...)`."""
        rest = z.shape[1:]
        full = sum(((c, s) for c, s in zip(self.counts, self.sizes)), ()) + rest
        z = z.reshape(*self.counts, self.n_modes, *rest)
        D = len(self.shape)
        spread = lambda zj: zj.reshape(sum(((c, 1) for c in self.counts), ()) + rest)
        g = sum(spread(jnp.take(z, j, axis=D)) * w for j, w in enumerate(self._blocked_modes(len(rest), z.dtype)))
        g = jnp.broadcast_to(g, full).reshape(*(c * s for c, s in zip(self.counts, self.sizes)), *rest)[tuple(slice(0, n) for n in self.shape)]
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
                  d: int) -> Float[Array, "Gkd Gkd"]:
    r"""$P^\top S A S P$ for the blocks and modes of `agg` (`Aggregation.basis`, times the
    identity on the `d` components), with $S$ the free particles' `mask` and
    $A = M + \alpha D + \beta K$ as far as the linearisation `lin` has pair blocks: its grid
    families on `agg`'s grid (`AbstractHessian.grid_blocks`) and its other pairs
    (`AbstractHessian.pair_blocks`); the identity on blocks without a free particle (so that
    it is positive definite). No derivative flows through it."""
    G, D, k = agg.n_groups, len(agg.shape), agg.n_modes
    dtype = mass.dtype
    grid, letters, places = agg._letters()
    phi = agg.modes()  # (*sizes, k)
    outer = lambda p, q: p[..., :, None] * q[..., None, :]
    # The mass: sum over a block of m_q φ(q) φ(q)^T, times the identity on the components.
    free = (mass * mask).reshape(agg.shape)
    masses = jnp.einsum(f"{grid},{places}xy->{letters}xy", agg.blocked(free), outer(phi, phi).astype(dtype))
    masses = masses.reshape(G, k, k)
    empty = masses[:, 0, 0] <= 0
    masses = jnp.where(empty[:, None, None], jnp.eye(k, dtype=dtype), masses)
    diagonal = masses[:, :, :, None, None] * jnp.eye(d, dtype=dtype)  # (G, k, k, d, d)
    grid_mask = mask.reshape(agg.shape)
    # A pair (q, q + o) of weights m_q, m_{q+o} (the free mask) and modes φ_q, φ_{q+o} adds
    # B ⊗ φ_q φ_q^T m_q at (g, g), B ⊗ φ_{q+o} φ_{q+o}^T m_{q+o} at (g', g') and
    # -B ⊗ φ_q φ_{q+o}^T m_q m_{q+o} at (g, g') (its transpose at (g', g)), for g = block(q),
    # g' = g + δ. The modes depend only on a node's place in its block (its partner's place is
    # (r + o) mod s), so for each shift δ the three sums over a block's pairs,
    # (G, 3, k, k, d, d), are one contraction of the blocked grid with the weights, the modes
    # and which shift each place in a block makes.
    sums = {}
    for shape, offset, B in lin.grid_blocks(alpha, beta):
        if tuple(shape) != agg.shape:
            continue
        a, b = grid_region(shape, offset)
        ma, mb = grid_mask[a], grid_mask[b]
        weights = agg.blocked(jnp.stack([ma, mb, ma * mb], axis=-1), a)  # (c_0, s_0, ..., 3)
        blocks_b = agg.blocked(jax.lax.stop_gradient(B), a)  # (c_0, s_0, ..., d, d)
        partner = phi[tuple(np.meshgrid(*[(np.arange(size) + o) % size for size, o in zip(agg.sizes, offset)],
                                        indexing="ij"))]
        by_place = np.stack([outer(phi, phi), outer(partner, partner), outer(phi, partner)], axis=-3)
        shifts = agg.shifts(offset)
        one_hot = np.zeros(agg.sizes + (len(shifts),))
        for j, (_, where) in enumerate(shifts):
            one_hot[tuple(where) + (j,)] = 1
        # (*sizes, shifts, 3, k, k), laid out as a block (1, s_0, 1, s_1, ...)
        by_place = (one_hot[..., :, None, None, None] * by_place[..., None, :, :, :]).astype(dtype)
        by_place = by_place.reshape(sum(((1, size) for size in agg.sizes), ()) + by_place.shape[D:])
        w = (weights[..., None, :, None, None] * by_place).reshape(*weights.shape[:-1], -1)
        S = jnp.einsum(f"{grid}w,{grid}xy->{letters}wxy", w, blocks_b)
        S = S.reshape(G, len(shifts), 3, k, k, d, d)
        for j, (delta, _) in enumerate(shifts):
            sums[delta] = sums[delta] + S[:, j] if delta in sums else S[:, j]
    transposed = lambda blocks: jnp.swapaxes(jnp.swapaxes(blocks, -4, -3), -2, -1)
    rows, cols, values = [], [], []
    blocks = np.stack(np.meshgrid(*[np.arange(c) for c in agg.counts], indexing="ij"), -1).reshape(-1, D)
    for delta, S in sums.items():
        target = blocks + np.asarray(delta)
        valid = np.all((target >= 0) & (target < np.asarray(agg.counts)), axis=1)
        gi, gj = np.flatnonzero(valid), np.ravel_multi_index(target[valid].T, agg.counts)
        diagonal = diagonal + S[:, 0]
        if not any(delta):  # both ends in one block
            diagonal = diagonal + S[:, 1] - S[:, 2] - transposed(S[:, 2])
            continue
        rows += [gj, gi, gj]
        cols += [gj, gj, gi]
        values += [S[gi, 1], -S[gi, 2], -transposed(S[gi, 2])]
    out = jnp.zeros((G, G, k, k, d, d), dtype).at[np.arange(G), np.arange(G)].set(diagonal)
    if rows:
        out = out.at[np.concatenate(rows), np.concatenate(cols)].add(jnp.concatenate(values))
    groups = jnp.asarray(agg.groups())
    node_modes = jnp.asarray(agg.node_modes(), dtype)  # (N, k)
    for i, j, B in lin.pair_blocks(alpha, beta):
        B = jax.lax.stop_gradient(B)
        gi, gj, mi, mj, pi, pj = groups[i], groups[j], mask[i], mask[j], node_modes[i], node_modes[j]
        part = lambda w: w[:, :, :, None, None] * B[:, None, None]
        both = (mi * mj)[:, None, None]
        out = (out.at[gi, gi].add(part(outer(pi, pi) * mi[:, None, None]))
               .at[gj, gj].add(part(outer(pj, pj) * mj[:, None, None]))
               .at[gi, gj].add(-part(outer(pi, pj) * both)).at[gj, gi].add(-part(outer(pj, pi) * both)))
    return jnp.transpose(out, (0, 2, 4, 1, 3, 5)).reshape(G * k * d, G * k * d)


class CoarseCorrection(eqx.Module):
    r"""$r \mapsto P A_c^{-1} P^\top r$ `(N, d) -> (N, d)`: the coarse part of the two-level
    preconditioner on the blocks (and, with `linear`, linear modes) of a grid of `shape`, from
    `L`: the Cholesky factor of $A_c = L L^\top$, or with `inverse` $A_c^{-1} = L^{-\top}
    L^{-1}$ itself (one dense product in every iteration, where triangular solves are two
    sequential sweeps); zero where the factorisation failed (`ok` false) and on pinned
    particles (`mask` 0)."""

    shape: tuple[int, ...] = eqx.field(static=True)
    linear: bool = eqx.field(static=True)
    inverse: bool = eqx.field(static=True)
    L: Array
    ok: Array
    mask: Array

    def __call__(self, r):
        agg = Aggregation(self.shape, self.linear)
        rc = agg.restrict(r * self.mask[:, None])
        flat = rc.reshape(-1)
        if self.inverse:
            zc = self.L @ flat
        else:
            zc = jax.scipy.linalg.cho_solve((self.L, True), flat)
        return jnp.where(self.ok, agg.prolong(zc.reshape(rc.shape)) * self.mask[:, None], 0.0)


def grid_layout(lin, n: int) -> tuple[int, ...] | None:
    """The shape of the grid on which a grid interaction of the linearisation `lin` lays out
    all `n` particles (the two-level preconditioner's blocks are blocks of it), or `None`."""
    shape = lin.grid_shape()
    return None if shape is None or int(np.prod(shape)) != n else tuple(shape)


def coarse_correction(lin, alpha, beta, mass: Float[Array, "N"], mask: Float[Array, "N"], d: int,
                      linear: bool = False) -> CoarseCorrection | None:
    r"""The coarse part $r \mapsto P A_c^{-1} P^\top r$ `(N, d) -> (N, d)` of the two-level
    preconditioner for the step matrix $M + \alpha D + \beta K$ of the linearisation `lin`, or
    `None` where no grid interaction lays out every particle; with `linear`, on linear modes
    per block (`Aggregation`), whose larger coarse matrix is inverted once (`CoarseCorrection`).
    No derivative flows through it: it changes the iterations, not the solution. A
    factorisation that failed (non-finite) gives no correction (Jacobi's alone).

    With linear modes a block with fewer than `D + 1` free particles in general position has
    modes that vanish on its free particles: $A_c$ is singular there, on vectors that `P^T`
    never loads and `P` maps to zero. `1e-3` of each block's free mass is added to its modes'
    diagonal, so that the factorisation exists; elsewhere it shifts $A_c$ by at most about
    `1e-3` of its mass part."""
    shape = grid_layout(lin, mass.shape[0])
    if shape is None:
        return None
    agg = Aggregation(shape, linear)
    alpha, beta, mass, mask = jax.lax.stop_gradient((alpha, beta, mass, mask))
    A = coarse_matrix(lin, alpha, beta, agg, mass, mask, d)
    if linear:
        free_mass = agg.restrict(mass * mask)[::agg.n_modes]  # (G,): the constant mode's sums
        A = A + jnp.diag(jnp.repeat(1e-3 * free_mass, agg.n_modes * d))
    L = jnp.linalg.cholesky(A)
    ok = jnp.all(jnp.isfinite(L))
    L = jnp.where(ok, L, jnp.eye(L.shape[0], dtype=L.dtype))
    if linear:  # the inverse, symmetric (positive definite as the product of a factor with itself)
        L_inv = jax.scipy.linalg.solve_triangular(L, jnp.eye(L.shape[0], dtype=L.dtype), lower=True)
        inverse = L_inv.T @ L_inv
        L = 0.5 * (inverse + inverse.T)
    return CoarseCorrection(shape, linear, linear, L, ok, mask)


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
