r"""A two-level preconditioner for the implicit steps' conjugate gradients on grid cloth.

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

$A_c$ is assembled from the pairs' own blocks (`AbstractHessian.pair_blocks`) and the
masses, without products with $A$: a pair inside one group adds nothing, a pair across two
groups adds its block to both groups' diagonal and subtracts it between them. Parts of the
linearisation that are not pair blocks (a collider's penalty, drag) are in $A$ but not in
$A_c$: the preconditioner is then less exact, never wrong (conjugate gradients converge to the
same solution with any symmetric positive definite preconditioner).

The aggregates are blocks of the grid of a grid interaction that holds every particle
(`GridSprings`, `layout="grid"` cloths): about `COARSE_GROUPS` of them, 8 × 8 on a 64 × 64
cloth. Without such a grid, the preconditioner is Jacobi's alone.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# About this many aggregates: the coarse matrix is then at most (G d)^2 = 192^2 floats in 3-d,
# factorised in well under a millisecond, while each aggregate still spans many particles.
COARSE_GROUPS = 64


def aggregates(shape: tuple[int, ...]) -> tuple[np.ndarray, int]:
    """Each node of a C-ordered grid of `shape` assigned to its block of the grid: blocks of
    `ceil(n_k / g)` nodes along axis `k`, with `g = round(COARSE_GROUPS^(1/len(shape)))` blocks
    along each axis (fewer on a short axis). Returns the group of each node `(prod(shape),)` and
    the number of groups."""
    per_axis = max(1, round(COARSE_GROUPS ** (1.0 / len(shape))))
    sizes = [max(1, math.ceil(n / per_axis)) for n in shape]
    counts = [math.ceil(n / s) for n, s in zip(shape, sizes)]
    coords = np.meshgrid(*[np.arange(n) // s for n, s in zip(shape, sizes)], indexing="ij")
    return np.ravel_multi_index(coords, counts).ravel(), int(np.prod(counts))


def coarse_matrix(blocks, groups: Array, n_groups: int, mass: Float[Array, "N"],
                  mask: Float[Array, "N"]) -> Float[Array, "Gd Gd"]:
    r"""$P^\top S A S P$ for the particles' `groups` `(N,)`, with $S$ the free particles'
    `mask` and $A = M + \sum$ the pair `blocks` (`AbstractHessian.pair_blocks` triples); the
    identity on groups without a free particle (so that it is positive definite)."""
    d = blocks[0][2].shape[-1]
    G = n_groups
    out = jnp.zeros((G, G, d, d), mass.dtype)
    free_mass = jax.ops.segment_sum(mass * mask, groups, G)
    diag = jnp.where(free_mass > 0, free_mass, 1.0)
    out = out.at[jnp.arange(G), jnp.arange(G)].add(diag[:, None, None] * jnp.eye(d, dtype=mass.dtype))
    for i, j, B in blocks:
        gi, gj, mi, mj = groups[i], groups[j], mask[i], mask[j]
        both = (mi * mj)[:, None, None]
        out = (out.at[gi, gi].add(B * mi[:, None, None]).at[gj, gj].add(B * mj[:, None, None])
               .at[gi, gj].add(-B * both).at[gj, gi].add(-B * both))
    return jnp.transpose(out, (0, 2, 1, 3)).reshape(G * d, G * d)


def coarse_correction(lin, alpha, beta, mass: Float[Array, "N"], mask: Float[Array, "N"]):
    r"""The coarse part $r \mapsto P A_c^{-1} P^\top r$ `(N, d) -> (N, d)` of the two-level
    preconditioner for the step matrix $M + \alpha D + \beta K$ of the linearisation `lin`, or
    `None` where no grid interaction lays out every particle. No derivative flows through it:
    it changes the iterations, not the solution. A factorisation that failed (non-finite)
    gives no correction (Jacobi's alone)."""
    shape = lin.grid_shape()
    if shape is None or int(np.prod(shape)) != mass.shape[0]:
        return None
    groups, G = aggregates(shape)
    groups = jnp.asarray(groups)
    blocks = [(i, j, jax.lax.stop_gradient(B)) for i, j, B in lin.pair_blocks(alpha, beta)]
    if not blocks:
        return None
    mass, mask = jax.lax.stop_gradient(mass), jax.lax.stop_gradient(mask)
    L = jnp.linalg.cholesky(coarse_matrix(blocks, groups, G, mass, mask))
    ok = jnp.all(jnp.isfinite(L))
    L = jnp.where(ok, L, jnp.eye(L.shape[0], dtype=L.dtype))
    d = blocks[0][2].shape[-1]

    def apply(r):
        rc = jax.ops.segment_sum(r * mask[:, None], groups, G).reshape(-1)
        zc = jax.scipy.linalg.cho_solve((L, True), rc).reshape(G, d)
        return jnp.where(ok, zc[groups] * mask[:, None], 0.0)

    return apply
