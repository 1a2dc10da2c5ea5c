"""Checks run when a module is built from concrete values.

Validation reads the *raw* input (a Python number, a list, a NumPy or concrete JAX array):
inside `jax.jit` even `jnp.asarray(1.0)` is a tracer, so checking after conversion would
silently skip every check in a jitted loss function. Inputs that are tracers (a parameter being
differentiated or vmapped) have no value to check; index ranges then get a run-time
`eqx.error_if` instead.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def concrete(value):
    """`value` as a NumPy array if it has a value now, else `None` (a tracer)."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value)
    except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def is_concrete(value) -> bool:
    return concrete(value) is not None


def as_float(value, name: str, *, sign: str | None = None):
    """`value` as a JAX array of the default floating dtype (kept if already floating), after
    checking the concrete value: finite, and `sign` in {None, "nonnegative", "positive"}.

    Parameters are stored as arrays, never Python floats, so they stay dynamic leaves: changing
    one does not recompile, and `jax.grad` sees it.
    """
    raw = concrete(value)
    if raw is not None:
        if raw.dtype == bool:
            raise ValueError(f"{name}: expected a floating-point value, got a boolean array")
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"{name}: expected real numbers, got {value!r}")
        _check_values(raw.astype(float), name, sign)
    a = jnp.asarray(value)
    if not jnp.issubdtype(a.dtype, jnp.inexact):
        a = a.astype(jnp.result_type(float))
    elif jnp.issubdtype(a.dtype, jnp.complexfloating):
        raise ValueError(f"{name}: complex values are not supported")
    return a


def _check_values(a: np.ndarray, name: str, sign: str | None) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: every value must be finite (found NaN or inf)")
    if a.size and sign == "nonnegative" and np.any(a < 0):
        raise ValueError(f"{name}: must be >= 0, got minimum {float(np.min(a))}")
    if a.size and sign == "positive" and np.any(a <= 0):
        raise ValueError(f"{name}: must be > 0, got minimum {float(np.min(a))}")


def check_scalar_or(a, shape: tuple, name: str, what: str):
    """`a` must be a scalar or of `shape`; returns `a` unchanged."""
    if a.shape not in ((), tuple(shape)):
        raise ValueError(f"{name}: expected a scalar or shape {tuple(shape)} ({what}), got shape {a.shape}")
    return a


def as_index(value, name: str):
    """Integer indices: a NumPy array when concrete (so ranges can still be checked inside
    `jit`), else the traced integer array. Non-negativity is checked here."""
    raw = concrete(value)
    if raw is None:
        a = jnp.asarray(value)
        if not jnp.issubdtype(a.dtype, jnp.integer):
            raise ValueError(f"{name}: expected integer indices, got dtype {a.dtype}")
        return a
    if raw.dtype.kind not in "iu":
        if raw.size and not (raw.dtype.kind == "f" and np.all(raw == np.round(raw))):
            raise ValueError(f"{name}: expected integer indices, got dtype {raw.dtype}")
    raw = raw.astype(np.int32)
    check_index_range(raw, None, name)
    return raw


def check_index_range(indices, n: int | None, name: str, x=None):
    """Indices must lie in `[0, n)` (or be `>= 0` when `n` is None): JAX clamps out-of-range
    gathers silently, so an unchecked index would quietly act on the wrong particle.

    Concrete indices raise `ValueError` and `x` is returned unchanged. Traced indices cannot be
    checked now: `x` is returned wrapped in an `eqx.error_if` that fails at run time.
    """
    bounds = f"[0, {n}) for {n} particles" if n is not None else "[0, inf)"
    idx = concrete(indices)
    if idx is not None:
        if idx.size and (idx.min() < 0 or (n is not None and idx.max() >= n)):
            raise ValueError(f"{name}: indices must lie in {bounds}, got values in [{idx.min()}, {idx.max()}]")
        return x
    if x is None or indices.size == 0:
        return x
    bad = jnp.any(indices < 0) if n is None else jnp.any((indices < 0) | (indices >= n))
    return eqx.error_if(x, bad, f"{name}: an index is outside {bounds}")
