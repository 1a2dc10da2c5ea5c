r"""Symmetric positive semi-definite linearisations of a system's forces, for implicit steps.

An implicit step solves with $M - \alpha\,\partial f/\partial v - \beta\,\partial f/\partial x$.
For forces derived from energies, $-\partial f/\partial x = \partial^2 U/\partial x^2$ (the
stiffness) and $-\partial f/\partial v = \partial^2 D/\partial v^2$ (the damping) are Hessians:
symmetric, so the step's matrix can be solved by conjugate gradients — if it is also positive
definite. A compressed spring's Hessian is not: across the spring it has the eigenvalue
$k(1 - r/|l|) < 0$. The standard definiteness fix (Baraff & Witkin, *Large Steps in Cloth
Simulation*, 1998; Choi & Ko, 2002; Teran et al., 2005) keeps, for every pair of a pair
interaction, only the positive part of that pair's own Hessian: the step's matrix is then
positive definite, and the step stays consistent (the projection changes the linearisation,
not the forces), at the price of a slower approach to the implicit step's exact solution where
springs are compressed.

Everything here is derived from the forces' declared energies by `jax` (`jax.jvp` of their
gradients); nothing is hand-differentiated. Three kinds of parts:

- pair and grid interactions: each pair's $d\times d$ Hessian block with respect to its own
  separation, projected to its positive part — in closed form for radial pairs (an energy of
  $|l|$ alone, damping along $l$ only: springs, soft spheres), else by an eigendecomposition;
- elements of multi-particle energies (`Constraint` rows): each element's $(kd)\times(kd)$
  Hessian block of its own particles, projected to its positive part by an eigendecomposition
  (or its Gauss–Newton term), `ElementHessian`;
- colliders other than planes: each particle's $d\times d$ block, projected (a curved
  surface's penalty is not convex across its normal; `AbstractCollider.hessian`);
- every other potential and dissipation: the Hessian-vector product of their summed energies
  (`jax.linearize`), as it is (a plane's penalty is convex);
- direct forces (`ForceField`): left out of the matrix (their Jacobian is not symmetric); they
  act through the step's right-hand side, explicitly.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import _kernels
from ._grid import grid_region
from ._numerics import safe_norm, safe_unit, symmetric_eigh


# -- the positive part of a symmetric matrix --------------------------------------------------


@jax.custom_jvp
def psd_part(B: Float[Array, "*batch d d"]) -> Float[Array, "*batch d d"]:
    r"""The positive semi-definite part $V \max(\Lambda, 0) V^T$ of symmetric matrices `B`
    `(..., d, d)`: the nearest positive semi-definite matrix in the Frobenius norm.

    Its derivative is the Daleckii–Krein formula, written with divided differences
    $(\lambda_i^+ - \lambda_j^+)/(\lambda_i - \lambda_j)$, and with the derivative of
    $\max(\lambda, 0)$ where two eigenvalues coincide: finite for repeated eigenvalues, where the
    derivative of an eigendecomposition is not (a spring's two transverse eigenvalues in 3-d are
    equal)."""
    w, V = symmetric_eigh(B)
    return (V * jnp.maximum(w, 0.0)[..., None, :]) @ jnp.swapaxes(V, -1, -2)


@psd_part.defjvp
def _psd_part_jvp(primals, tangents):
    (B,), (dB,) = primals, tangents
    w, V = symmetric_eigh(B)
    Vt = jnp.swapaxes(V, -1, -2)
    wi, wj = w[..., :, None], w[..., None, :]
    gap = wi - wj
    scale = jnp.maximum(jnp.abs(wi) + jnp.abs(wj), jnp.finfo(w.dtype).tiny)
    same = jnp.abs(gap) <= 64 * jnp.finfo(w.dtype).eps * scale
    step = lambda a: (a > 0).astype(w.dtype)
    divided = (jnp.maximum(wi, 0.0) - jnp.maximum(wj, 0.0)) / jnp.where(same, 1.0, gap)
    weights = jnp.where(same, 0.5 * (step(wi) + step(wj)), divided)
    out = (V * jnp.maximum(w, 0.0)[..., None, :]) @ Vt
    return out, V @ (weights * (Vt @ dB @ V)) @ Vt


# -- per-pair blocks ----------------------------------------------------------------------------


class _Blocks(eqx.Module):
    """Symmetric positive semi-definite `d × d` blocks, one per pair, in the layout `(..., d)`."""

    @abc.abstractmethod
    def __call__(self, dl: Float[Array, "*pairs d"]) -> Float[Array, "*pairs d"]:
        """Each block times its pair's `dl`."""

    @abc.abstractmethod
    def diagonal(self) -> Float[Array, "*pairs d"]:
        """Each block's diagonal."""

    @abc.abstractmethod
    def dense(self) -> Float[Array, "*pairs d d"]:
        """Each block as a `d × d` matrix."""


class _RadialBlocks(_Blocks):
    r"""$a\,\hat u \hat u^T + b\,(I - \hat u \hat u^T)$ per pair: `u` `(..., d)`, `along`,
    `across` `(...)`, both `>= 0`."""

    u: Array
    along: Array
    across: Array

    def __call__(self, dl):
        s = jnp.sum(self.u * dl, axis=-1, keepdims=True)
        return self.across[..., None] * dl + (self.along - self.across)[..., None] * s * self.u

    def diagonal(self):
        return self.across[..., None] + (self.along - self.across)[..., None] * self.u * self.u

    def dense(self):
        outer = self.u[..., :, None] * self.u[..., None, :]
        eye = jnp.eye(self.u.shape[-1], dtype=self.u.dtype)
        return self.across[..., None, None] * eye + (self.along - self.across)[..., None, None] * outer


class _DenseBlocks(_Blocks):
    B: Array  # (..., d, d)

    def __call__(self, dl):
        return jnp.einsum("...ij,...j->...i", self.B, dl)

    def diagonal(self):
        return jnp.diagonal(self.B, axis1=-2, axis2=-1)

    def dense(self):
        return self.B


def _hessian_times(total, l, direction):
    """`∂²total/∂l² · direction` for a `total` that sums one term per pair of `l` `(..., d)`:
    each pair's own Hessian block times its pair's direction."""
    return jax.jvp(jax.grad(total), (l,), (direction,))[1]


def stiffness_blocks(energy, l, radial: bool) -> _Blocks:
    r"""The positive parts of the per-pair Hessians $\partial^2 e_s/\partial l_s^2$ of
    `energy(l) = Σ_s e_s(l_s)` at separations `l` `(..., d)`.

    Radial (`e_s` a function of $|l_s|$ alone, $e = \varphi(|l|)$): the block is
    $\varphi''\,\hat u\hat u^T + (\varphi'/|l|)(I - \hat u\hat u^T)$, projected by clamping both
    coefficients at 0 — two `jax` evaluations, no eigendecomposition. At coincident ends
    ($l = 0$, direction undefined) the block is 0. Otherwise: the `d` columns by `jax.jvp`, and
    `psd_part`."""
    if radial:
        u = safe_unit(l)
        gradient, hu = jax.jvp(jax.grad(energy), (l,), (u,))  # the gradient and the Hessian times u, at once
        along = jnp.sum(u * hu, axis=-1)
        r = safe_norm(l)
        positive = r > 0
        across = jnp.where(positive, jnp.sum(gradient * u, axis=-1) / jnp.where(positive, r, 1.0), along)
        return _RadialBlocks(u, jnp.maximum(along, 0.0), jnp.maximum(across, 0.0))
    return _DenseBlocks(psd_part(diagonal_blocks(energy, l)))


def damping_blocks(dissipation, l, l_dot, radial: bool) -> _Blocks:
    r"""The positive parts of the per-pair Hessians $\partial^2\delta_s/\partial\dot l_s^2$ of
    `dissipation(l_dot) = Σ_s δ_s`. Radial (damping along $l$ only, as Witkin's damped spring):
    $c\,\hat u\hat u^T$ with $c = \hat u^T (\partial^2\delta/\partial\dot l^2)\,\hat u$ clamped at 0."""
    if radial:
        u = safe_unit(l)
        along = jnp.sum(u * _hessian_times(dissipation, l_dot, u), axis=-1)
        return _RadialBlocks(u, jnp.maximum(along, 0.0), jnp.zeros_like(along))
    return _DenseBlocks(psd_part(diagonal_blocks(dissipation, l_dot)))


def diagonal_blocks(total, l):
    """The `d × d` blocks `(..., d, d)` of the Hessian of `total(l)`, a sum of one term per row
    of `l` `(..., d)` (a pair's separation, a particle's position), so that the Hessian is
    block-diagonal: `d` Jacobian-vector products of its gradient, symmetrised."""
    d = l.shape[-1]
    eye = jnp.eye(d, dtype=l.dtype)
    cols = [_hessian_times(total, l, jnp.broadcast_to(eye[a], l.shape)) for a in range(d)]
    B = jnp.stack(cols, axis=-1)
    return 0.5 * (B + jnp.swapaxes(B, -1, -2))


# -- the blocks of pair and grid interactions, with their reverse rules ------------------------
#
# The blocks are functions of each pair's own separation and relative velocity. `jax.vjp` of
# the blocks of `x` would transpose the gather or the grid's slicing that forms those (a row
# scatter, a sum of pads: slow on XLA:CPU); the reverse rules pull back through the per-pair
# blocks alone and add the cotangents into the particles as the forces' rules do
# (`jaxparticles._kernels`). They have no forward mode: `System.prepare` asks for them only
# where the solve's adjoint is reverse-only and its solver never differentiates the forces.


def _pair_block_sets(g, l, l_dot, t):
    """`(stiffness, damping)` blocks of the pair interaction `g` at its separations `l` and
    relative velocities `l_dot` `(S, d)`; `damping` `None` where `g` has no dissipation."""
    stiff = stiffness_blocks(lambda l: jnp.sum(g.pair_energy(l, t)), l, g.radial)
    damp = None
    if g.velocity_dependent:
        damp = damping_blocks(lambda l_dot: jnp.sum(g.pair_dissipation(l, l_dot, t)), l, l_dot, g.radial)
    return stiff, damp


def _pair_blocks_plain(g, x, v, t):
    return _pair_block_sets(g, g.separations(x), g.separations(v), t)


def _grid_block_sets(g, ls, l_dots, t):
    """`(stiffness, damping)` blocks of the grid interaction `g`, one per offset family, in the
    layout `(*region, d)`, from its separations `ls`, `l_dots` (`(d, *region)` per family);
    `damping` `None` where `g` has no dissipation."""
    last = lambda a: jnp.moveaxis(a, 0, -1)
    first = lambda a: jnp.moveaxis(a, -1, 0)
    stiff, damp = [], []
    for k, (l, l_dot) in enumerate(zip(ls, l_dots)):
        stiff.append(stiffness_blocks(lambda lc, k=k: jnp.sum(g.pair_energy(k, first(lc), t)), last(l), g.radial))
        if g.velocity_dependent:
            damp.append(damping_blocks(lambda ldc, k=k, l=l: jnp.sum(g.pair_dissipation(k, l, first(ldc), t)),
                                       last(l), last(l_dot), g.radial))
    return tuple(stiff), tuple(damp) if g.velocity_dependent else None


def _grid_blocks_plain(g, x, v, t):
    return _grid_block_sets(g, g.separations(g.to_grid(x)), g.separations(g.to_grid(v)), t)


_pair_blocks_reverse = _kernels.with_reverse_rule(
    _pair_blocks_plain, lambda *a: _kernels.pair_local_vjp(_pair_block_sets, *a))
_grid_blocks_reverse = _kernels.with_reverse_rule(
    _grid_blocks_plain, lambda *a: _kernels.grid_local_vjp(_grid_block_sets, *a))


# -- one force's part of the linearisation ------------------------------------------------------


class AbstractHessian(eqx.Module):
    r"""One force's (or a group of forces') part of a linearisation: products with a symmetric
    approximation of the stiffness $\partial^2 U/\partial x^2$ and of the damping
    $\partial^2 D/\partial v^2$, each `(N, d) -> (N, d)`, their diagonals (for a Jacobi
    preconditioner; `None` where unknown) and their pairs' blocks (for the two-level one,
    `jaxparticles._preconditioner`)."""

    @abc.abstractmethod
    def stiffness_mv(self, p: Float[Array, "N d"]) -> Float[Array, "N d"]:
        """Stiffness times `p`."""

    @abc.abstractmethod
    def damping_mv(self, p: Float[Array, "N d"]) -> Float[Array, "N d"]:
        """Damping times `p`."""

    def stiffness_diagonal(self) -> Float[Array, "N d"] | None:
        return None

    def damping_diagonal(self) -> Float[Array, "N d"] | None:
        return None

    def pair_blocks(self, alpha, beta) -> list[tuple[Array, Array, Array]]:
        r"""The blocks of $\alpha\,$damping $+ \beta\,$stiffness pair by pair, as
        `(i, j, B)`: particle indices `(P,)` and blocks `(P, d, d)`, each adding `B` at
        `(i, i)` and `(j, j)` and `-B` at `(i, j)` and `(j, i)`; empty where the part has no
        pairs (its products are then not in a coarse matrix built from these)."""
        return []

    def grid_blocks(self, alpha, beta) -> list[tuple[tuple[int, ...], tuple[int, ...], Array]]:
        r"""A grid interaction's blocks of $\alpha\,$damping $+ \beta\,$stiffness, family by
        family, as `(shape, offset, B)`: `B` `(*region, d, d)` for the pairs from each node of
        the region (`grid_region(shape, offset)`) to its neighbour at `offset`, each adding
        as a pair block does (`pair_blocks`); empty for other parts."""
        return []

    def grid_shape(self) -> tuple[int, ...] | None:
        """The grid the particles are laid out on (a grid interaction's `shape`), or `None`."""
        return None

    def step_mv(self, alpha, beta) -> Callable[[Array], Array]:
        r"""$p \mapsto \alpha\,$damping $p + \beta\,$stiffness $p$ `(N, d) -> (N, d)`: the
        products of an implicit step's matrix, for many `p` with one `alpha`, `beta` (the
        pair and grid parts sum their blocks once and make one pass over the pairs)."""
        return lambda p: alpha * self.damping_mv(p) + beta * self.stiffness_mv(p)


def _combined(alpha, damping, beta, stiffness):
    """`α damping + β stiffness` as dense blocks `(..., d, d)`."""
    out = beta * stiffness.dense()
    return out if damping is None else out + alpha * damping.dense()


def _summed(alpha, damping, beta, stiffness) -> _Blocks:
    """`α damping + β stiffness` as blocks: radial where both are (`stiffness_blocks` and
    `damping_blocks` take their direction from the same separations, so one `u` serves), else
    dense."""
    if damping is None and isinstance(stiffness, _RadialBlocks):
        return _RadialBlocks(stiffness.u, beta * stiffness.along, beta * stiffness.across)
    if isinstance(stiffness, _RadialBlocks) and isinstance(damping, _RadialBlocks):
        return _RadialBlocks(stiffness.u, beta * stiffness.along + alpha * damping.along,
                             beta * stiffness.across + alpha * damping.across)
    return _DenseBlocks(_combined(alpha, damping, beta, stiffness))


class PairHessian(AbstractHessian):
    """The projected per-pair blocks of a pair interaction `g` (see `stiffness_blocks`)."""

    g: eqx.Module
    stiffness: _Blocks
    damping: _Blocks | None
    n: int = eqx.field(static=True)

    @classmethod
    def build(cls, g, x, v, t, *, reverse_mode: bool = False):
        """The blocks of `g` at positions `x`, velocities `v` `(N, d)`, time `t`; with
        `reverse_mode`, with the reverse rule of `_pair_blocks_reverse` (no forward mode)."""
        stiff, damp = (_pair_blocks_reverse if reverse_mode else _pair_blocks_plain)(g, x, v, t)
        return cls(g, stiff, damp, x.shape[0])

    def _apply(self, blocks, p):
        w = blocks(self.g.separations(p))
        # (H p)_i = +B (p_i - p_j), (H p)_j = -B (p_i - p_j): the force's addition, negated.
        return -_kernels.add_to_particles(self.g, w.T if _kernels.by_component(self.g) else w, self.n)

    def stiffness_mv(self, p):
        return self._apply(self.stiffness, p)

    def damping_mv(self, p):
        return jnp.zeros_like(p) if self.damping is None else self._apply(self.damping, p)

    def _both_ends(self, a):
        i, j = self.g.pairs[:, 0], self.g.pairs[:, 1]
        return jnp.stack([jax.ops.segment_sum(a[:, k], i, self.n) + jax.ops.segment_sum(a[:, k], j, self.n)
                          for k in range(a.shape[1])], axis=1)

    def stiffness_diagonal(self):
        return self._both_ends(self.stiffness.diagonal())

    def damping_diagonal(self):
        return None if self.damping is None else self._both_ends(self.damping.diagonal())

    def step_mv(self, alpha, beta):
        blocks = _summed(alpha, self.damping, beta, self.stiffness)
        return lambda p: self._apply(blocks, p)

    def pair_blocks(self, alpha, beta):
        return [(self.g.pairs[:, 0], self.g.pairs[:, 1], _combined(alpha, self.damping, beta, self.stiffness))]


class GridHessian(AbstractHessian):
    """The projected per-pair blocks of a grid interaction `g`, one set per offset family, in
    the layout `(*region, d)`."""

    g: eqx.Module
    stiffness: tuple[_Blocks, ...]
    damping: tuple[_Blocks, ...] | None
    n: int = eqx.field(static=True)
    d: int = eqx.field(static=True)

    @classmethod
    def build(cls, g, x, v, t, *, reverse_mode: bool = False):
        """The blocks of `g` at positions `x`, velocities `v` `(N, d)`, time `t`; with
        `reverse_mode`, with the reverse rule of `_grid_blocks_reverse` (no forward mode)."""
        stiff, damp = (_grid_blocks_reverse if reverse_mode else _grid_blocks_plain)(g, x, v, t)
        return cls(g, stiff, damp, *x.shape)

    def _apply(self, blocks, p):
        P = self.g.to_grid(p)
        ws = [jnp.moveaxis(b(jnp.moveaxis(dl, 0, -1)), -1, 0) for b, dl in zip(blocks, self.g.separations(P))]
        # The force adds -w at q and +w at q + o; the Hessian product is the opposite.
        return (-_kernels.grid_scatter(self.g, ws, P)).reshape(p.shape[1], -1).T

    def stiffness_mv(self, p):
        return self._apply(self.stiffness, p)

    def damping_mv(self, p):
        return jnp.zeros_like(p) if self.damping is None else self._apply(self.damping, p)

    def step_mv(self, alpha, beta):
        damping = (None,) * len(self.stiffness) if self.damping is None else self.damping
        blocks = tuple(_summed(alpha, d, beta, k) for d, k in zip(damping, self.stiffness))
        return lambda p: self._apply(blocks, p)

    def _both_ends(self, blocks):
        F = jnp.zeros((self.d, *self.g.shape), blocks[0].diagonal().dtype)
        for off, b in zip(self.g.offsets, blocks):
            a, c = grid_region(self.g.shape, off)
            diag = jnp.moveaxis(b.diagonal(), -1, 0)
            F = F.at[(slice(None),) + a].add(diag).at[(slice(None),) + c].add(diag)
        return F.reshape(self.d, -1).T

    def stiffness_diagonal(self):
        return self._both_ends(self.stiffness)

    def damping_diagonal(self):
        return None if self.damping is None else self._both_ends(self.damping)

    def grid_blocks(self, alpha, beta):
        damping = (None,) * len(self.stiffness) if self.damping is None else self.damping
        return [(self.g.shape, off, _combined(alpha, c, beta, k)) for off, k, c in zip(self.g.offsets, self.stiffness, damping)]

    def grid_shape(self):
        return self.g.shape


class ElementHessian(AbstractHessian):
    r"""The per-element blocks of a multi-particle energy: element $e$ (a row of `indices`
    `(M, k)`) couples its `k` particles by its own $(k d) \times (k d)$ stiffness block $K_e$
    and damping block $C_e$ (`(M, k d, k d)`, symmetric positive semi-definite), added into the
    particles' rows and columns: $K p = \sum_e P_e^\top K_e P_e\, p$ with $P_e$ the gather of
    its particles. Built by `element_blocks`. `indices=None`: one element per particle, in
    order (`(N, d, d)` blocks of an energy that is a sum over particles), applied without a
    gather or a scatter."""

    indices: Int[Array, "M k"] | None
    stiffness: Array
    damping: Array | None
    n: int = eqx.field(static=True)

    def _apply(self, blocks, p):
        if self.indices is None:
            return jnp.einsum("mij,mj->mi", blocks, p)
        m, k = self.indices.shape
        pe = p[self.indices].reshape(m, -1)
        out = jnp.einsum("mij,mj->mi", blocks, pe).reshape(m, k, p.shape[-1])
        return jnp.zeros_like(p).at[self.indices].add(out)

    def _diagonal(self, blocks):
        d = jnp.diagonal(blocks, axis1=-2, axis2=-1)
        if self.indices is None:
            return d
        m, k = self.indices.shape
        return jnp.zeros((self.n, d.shape[-1] // k), d.dtype).at[self.indices].add(d.reshape(m, k, -1))

    def stiffness_mv(self, p):
        return self._apply(self.stiffness, p)

    def damping_mv(self, p):
        return jnp.zeros_like(p) if self.damping is None else self._apply(self.damping, p)

    def stiffness_diagonal(self):
        return self._diagonal(self.stiffness)

    def damping_diagonal(self):
        return None if self.damping is None else self._diagonal(self.damping)

    def step_mv(self, alpha, beta):
        blocks = beta * self.stiffness if self.damping is None else beta * self.stiffness + alpha * self.damping
        return lambda p: self._apply(blocks, p)


def element_blocks(energy, behaviour, xs, stiffness, damping, mode: str):
    r"""The stiffness and damping blocks `(M, k d, k d)` of elements with energies
    $E_e = \tfrac{k_{s,e}}{2}\, c_e \cdot c_e$ and dissipations
    $D_e = \tfrac{k_{d,e}}{2}\, \dot c_e \cdot \dot c_e$ of behaviour functions $c_e$ of their
    own positions `xs` `(M, k, d)`.

    - `energy(xs_e, e) -> E_e` and `behaviour(xs_e, e) -> c_e` (flattened), for one element's
      positions `(k, d)` and its row `e`.
    - `mode="projected"`: $K_e$ is the positive part (`psd_part`) of the exact Hessian
      $\partial^2 E_e/\partial x_e^2 = k_s (J_e^\top J_e + \sum_i c_i \nabla^2 c_i)$, the
      nearest positive semi-definite matrix (Teran et al., SCA 2005, per element).
      `mode="gauss-newton"`: $K_e = k_s J_e^\top J_e$ with $J_e = \partial c_e/\partial x_e$
      (Baraff & Witkin 1998's approximation, dropping the curvature of $c$).
    - $C_e = k_d J_e^\top J_e$ in both: the dissipation is quadratic in $v$ with exactly this
      Hessian.
    """
    m, k, d = xs.shape
    rows = jnp.arange(m)
    jac = jax.vmap(jax.jacfwd(behaviour))(xs, rows).reshape(m, -1, k * d)  # (M, c, k d)
    gram = jnp.einsum("mci,mcj->mij", jac, jac)
    if mode == "gauss-newton":
        stiff = stiffness[:, None, None] * gram
    else:
        hess = jax.vmap(jax.hessian(energy))(xs, rows).reshape(m, k * d, k * d)
        stiff = psd_part(0.5 * (hess + jnp.swapaxes(hess, -1, -2)))
    return stiff, damping[:, None, None] * gram


class AutodiffHessian(AbstractHessian):
    """The exact Hessians of summed potential energies (in `x`) and dissipations (in `v`), as
    `jax.linearize`d gradients: not projected."""

    stiffness: object  # a linear function (N, d) -> (N, d), or None
    damping: object

    @classmethod
    def build(cls, potentials, dissipations, x, v, m, t):
        stiff = damp = None
        if potentials:
            _, stiff = jax.linearize(jax.grad(lambda x: sum(g.potential_energy(x, m, t) for g in potentials)), x)
        if dissipations:
            _, damp = jax.linearize(jax.grad(lambda v: sum(g.dissipation(x, v, m, t) for g in dissipations)), v)
        return cls(stiff, damp)

    def stiffness_mv(self, p):
        return jnp.zeros_like(p) if self.stiffness is None else self.stiffness(p)

    def damping_mv(self, p):
        return jnp.zeros_like(p) if self.damping is None else self.damping(p)


class Linearisation(eqx.Module):
    r"""A system's forces linearised at one state: the sum of the forces' parts
    (`AbstractForce.hessian`), each an [`AbstractHessian`]."""

    parts: tuple[AbstractHessian, ...]

    def stiffness_mv(self, p):
        return sum((h.stiffness_mv(p) for h in self.parts), jnp.zeros_like(p))

    def damping_mv(self, p):
        return sum((h.damping_mv(p) for h in self.parts), jnp.zeros_like(p))

    def step_mv(self, alpha, beta):
        """Every part's `AbstractHessian.step_mv`, summed."""
        products = [h.step_mv(alpha, beta) for h in self.parts]
        return lambda p: sum((f(p) for f in products), jnp.zeros_like(p))

    def pair_blocks(self, alpha, beta):
        """Every part's `AbstractHessian.pair_blocks`, together."""
        return [b for h in self.parts for b in h.pair_blocks(alpha, beta)]

    def grid_blocks(self, alpha, beta):
        """Every part's `AbstractHessian.grid_blocks`, together."""
        return [b for h in self.parts for b in h.grid_blocks(alpha, beta)]

    def grid_shape(self):
        """The grid of the first part that has one (`AbstractHessian.grid_shape`), or `None`."""
        return next((s for h in self.parts if (s := h.grid_shape()) is not None), None)

    def diagonal(self, alpha, beta, like):
        """`α diag(damping) + β diag(stiffness)` `(N, d)` over the parts whose diagonals are
        known (the pair and grid interactions)."""
        out = jnp.zeros_like(like)
        for h in self.parts:
            if (d := h.stiffness_diagonal()) is not None:
                out = out + beta * d
            if (d := h.damping_diagonal()) is not None:
                out = out + alpha * d
        return out

