"""Checks run when a module is built from concrete values.

Inside `jit`/`vmap`/`grad` the inputs are tracers and these checks are skipped: a traced value
has no value to check. Run-time checks inside traced code use `eqx.error_if` instead.
"""

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(a) -> bool:
    """`True` when `a` holds a value (not a tracer), so it can be checked in Python."""
    return not isinstance(a, jax.core.Tracer)


def as_float(value, name: str):
    """`value` as a JAX array of the default floating dtype (kept if already floating).

    Parameters are stored as arrays, never Python floats, so they stay dynamic leaves: changing
    one does not recompile, and `jax.grad` sees it.
    """
    try:
        a = jnp.asarray(value)
    except TypeError as e:
        raise ValueError(f"{name}: expected a number or an array of numbers, got {value!r}") from e
    if not jnp.issubdtype(a.dtype, jnp.inexact):
        if a.dtype == jnp.bool_:
            raise ValueError(f"{name}: expected a floating-point value, got a boolean array")
        a = a.astype(jnp.result_type(float))
    elif jnp.issubdtype(a.dtype, jnp.complexfloating):
        raise ValueError(f"{name}: complex values are not supported")
    return a


def as_index(value, name: str):
    """`value` as an integer JAX array; raises if it is not integral."""
    a = jnp.asarray(value)
    if is_concrete(a) and not jnp.issubdtype(a.dtype, jnp.integer):
        np_a = np.asarray(a)
        if np_a.size and not (jnp.issubdtype(a.dtype, jnp.floating) and np.all(np_a == np.round(np_a))):
            raise ValueError(f"{name}: expected integer indices, got dtype {a.dtype}")
        a = a.astype(jnp.int32)
    return a


def check_finite(a, name: str) -> None:
    if is_concrete(a) and not bool(np.all(np.isfinite(np.asarray(a)))):
        raise ValueError(f"{name}: every value must be finite (found NaN or inf)")


def check_nonnegative(a, name: str) -> None:
    check_finite(a, name)
    if is_concrete(a) and bool(np.any(np.asarray(a) < 0)):
        raise ValueError(f"{name}: must be >= 0, got minimum {float(np.min(np.asarray(a)))}")


def check_positive(a, name: str) -> None:
    check_finite(a, name)
    if is_concrete(a) and bool(np.any(np.asarray(a) <= 0)):
        raise ValueError(f"{name}: must be > 0, got minimum {float(np.min(np.asarray(a)))}")


def check_scalar_or(a, shape: tuple, name: str, what: str):
    """`a` must be a scalar or of `shape`; returns `a` unchanged."""
    if a.shape not in ((), tuple(shape)):
        raise ValueError(f"{name}: expected a scalar or shape {tuple(shape)} ({what}), got shape {a.shape}")
    return a


def check_index_range(indices, n: int | None, name: str, x=None):
    """Indices must lie in `[0, n)` (or be `>= 0` when `n` is None): JAX clamps out-of-range
    gathers silently, so an unchecked index would quietly act on the wrong particle.

    Concrete indices raise `ValueError` and `x` is returned unchanged. Traced indices cannot be
    checked now: `x` is returned wrapped in an `eqx.error_if` that fails at run time.
    """
    bounds = f"[0, {n}) for {n} particles" if n is not None else "[0, inf)"
    if is_concrete(indices):
        idx = np.asarray(indices)
        if idx.size and (idx.min() < 0 or (n is not None and idx.max() >= n)):
            raise ValueError(f"{name}: indices must lie in {bounds}, got values in [{idx.min()}, {idx.max()}]")
        return x
    if x is None or indices.size == 0:
        return x
    import equinox as eqx

    bad = jnp.any(indices < 0) if n is None else jnp.any((indices < 0) | (indices >= n))
    return eqx.error_if(x, bad, f"{name}: an index is outside {bounds}")
