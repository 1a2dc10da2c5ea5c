"""Numerics that stay finite where the naive formula does not."""

import jax.numpy as jnp


def safe_norm(a, axis=-1, keepdims=False):
    r"""Euclidean norm $|a|$ along `axis` whose value *and derivatives* are finite at `a = 0`.

    `jnp.linalg.norm` has gradient `a/|a|` = NaN at zero, which would poison every gradient of a
    simulation with two coincident particles. The double `where` keeps the untaken branch finite
    too (a single `where` still propagates NaN through its cotangent). At exactly zero the value
    is 0 and the gradient 0 (a valid subgradient of the cone $|a|$).
    """
    sq = jnp.sum(a * a, axis=axis, keepdims=keepdims)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def safe_unit(a, axis=-1):
    r"""$a / |a|$ along `axis`, and 0 where `a = 0` (the direction is undefined there)."""
    n = safe_norm(a, axis=axis, keepdims=True)
    positive = n > 0
    return jnp.where(positive, a / jnp.where(positive, n, 1.0), 0.0)
