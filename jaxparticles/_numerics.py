"""Numerics that stay finite where the naive formula does not."""

import functools

import jax
import jax.numpy as jnp
import numpy as np


@jax.custom_jvp
def inverse_norm(sq):
    """`1/sqrt(sq)`, and 0 where `sq = 0` (with derivative 0 there)."""
    positive = sq > 0
    return jnp.where(positive, jax.lax.rsqrt(jnp.where(positive, sq, 1.0)), 0.0)


@inverse_norm.defjvp
def _inverse_norm_jvp(primals, tangents):
    # d(sq^-1/2) = -sq^-3/2 / 2 d(sq), as a product of the value (jax's own rule for rsqrt
    # divides by sq: a division per pair in every second derivative).
    (sq,), (sq_dot,) = primals, tangents
    inverse = inverse_norm(sq)
    return inverse, -0.5 * inverse * inverse * inverse * sq_dot


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def safe_norm(a, axis=-1, keepdims=False):
    r"""Euclidean norm $|a|$ along `axis` whose value *and derivatives* are finite at `a = 0`.

    `jnp.linalg.norm` has gradient `a/|a|` = NaN at zero, which would poison every gradient of a
    simulation with two coincident particles. Here the derivative is $a \cdot \dot a / |a|$ where
    $a \ne 0$ and 0 at exactly zero (a valid subgradient of the cone $|a|$), with one reciprocal
    square root for the value and the derivative together; the double `where` inside keeps higher
    derivatives finite too (a single `where` still propagates NaN through its cotangent).
    """
    sq = jnp.sum(a * a, axis=axis, keepdims=keepdims)
    return sq * inverse_norm(sq)


@safe_norm.defjvp
def _safe_norm_jvp(axis, keepdims, primals, tangents):
    (a,), (a_dot,) = primals, tangents
    sq = jnp.sum(a * a, axis=axis, keepdims=keepdims)
    inverse = inverse_norm(sq)
    return sq * inverse, jnp.sum(a * a_dot, axis=axis, keepdims=keepdims) * inverse


def safe_unit(a, axis=-1):
    r"""$a / |a|$ along `axis`, and 0 where `a = 0` (the direction is undefined there)."""
    # (The inverse norm without keepdims, then expanded: the same expression as in `safe_norm`,
    # so XLA computes it once for a spring's length and direction.)
    return a * jnp.expand_dims(inverse_norm(jnp.sum(a * a, axis=axis)), axis)


# The Levi-Civita symbol: (a x b)_i = eps_ijk a_j b_k.
_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def cross(a, b):
    r"""The cross product $(a \times b)_i = \varepsilon_{ijk} a_j b_k$ of 3-vectors `a`, `b`
    `(..., 3)` (broadcast against each other), as a contraction with the Levi-Civita symbol.

    The value is `jnp.cross`'s (up to rounding). Its derivatives of every order are contractions
    with the same constant, one `dot_general` each, where `jnp.cross`'s component slices
    differentiate into chains of pads, slices and sums. A bending energy is differentiated up to
    three times (its force, its Hessian in implicit steps, and that Hessian's pullback in
    gradients), so its programs are smaller and compile faster (`docs/benchmarks.md`).
    (Self-collision keeps `jnp.cross`: its many candidate pairs' Hessian products run faster
    with the slices, which XLA fuses.)"""
    return jnp.einsum("ijk,...j,...k->...i", jnp.asarray(_LEVI_CIVITA, jnp.result_type(a, b)), a, b)


# jaxlib's CPU LAPACK kernels (0.10) split a batch of matrices over XLA's intra-op thread pool
# when its estimated work, 5 n³ flops per n × n symmetric eigendecomposition, reaches 2e5 flops,
# and then block their pool thread until every piece is done (`ParallelBatchMap`). Two such
# calls that XLA runs at once (the stiffness blocks of two constraints, of a constraint and a
# curved collider) can each hold a thread of a two-thread pool waiting for pieces queued
# behind the other: the program never finishes. Below that size a call runs its whole batch on
# the thread that made it. So every call here is kept to a quarter of it, the batch taken in
# pieces one after another (`jax.lax.map`), and `jax.vmap` of it runs sequentially too
# (`sequential_vmap`), so that batching cannot merge the pieces again. Other work still runs
# beside it on the pool's other threads.
_EIGH_WORK_PER_CALL = 50_000


@jax.custom_batching.sequential_vmap
def symmetric_eigh(B):
    """`(w, V)`: the eigenvalues `(..., n)` (ascending) and eigenvectors `(..., n, n)` of
    symmetric matrices `B` `(..., n, n)`, as `jnp.linalg.eigh`, computed in pieces small enough
    that jaxlib's CPU kernel never waits on its thread pool (see the comment above: two
    concurrent large batched eigendecompositions can deadlock XLA:CPU). No derivative: callers
    differentiate through their own rules (`jaxparticles._hessian.psd_part`)."""
    *batch, n, _ = B.shape
    flat = B.reshape(-1, n, n)
    piece = max(1, _EIGH_WORK_PER_CALL // (5 * n**3))
    if flat.shape[0] <= piece:
        w, V = jnp.linalg.eigh(flat)
    else:
        w, V = jax.lax.map(jnp.linalg.eigh, flat, batch_size=piece)
    return w.reshape(*batch, n), V.reshape(*batch, n, n)
