"""The state of a particle system: positions, velocities and masses in phase space."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._validation import as_float, check_index_range, concrete


class Particles(eqx.Module):
    r"""Point masses in phase space: the state `(x, v)` and the masses `m`.

    **Arguments:**

    - `x`: positions, shape `(N, d)` with `d` in 1–3 (metres).
    - `v`: velocities, shape `(N, d)` (m/s). Default: zeros.
    - `m`: masses, shape `(N,)` or a scalar broadcast to `(N,)` (kg), all `> 0`. Default: 1.
    - `pinned`: particles held by the world (a cloth hung from its corners): a boolean mask of
        shape `(N,)` or a sequence of particle indices. A pinned particle feels no force, so its
        acceleration is zero and it keeps its initial velocity (zero: it stays put; nonzero: a
        driven, kinematic particle). Default: none pinned.

    Each is a pytree leaf: `jax.grad` with respect to `x`, `v` or `m` works, e.g. to fit an
    initial state or a mass. The state is never mutated; solvers return new `Particles`-shaped
    arrays in a [`jaxparticles.Trajectory`][].
    """

    x: Float[Array, "N d"]
    v: Float[Array, "N d"]
    m: Float[Array, " N"]
    pinned: Bool[Array, " N"] | None

    def __init__(self, x, v=None, m=1.0, pinned=None):
        x = as_float(x, "Particles.x")
        if x.ndim != 2 or not 1 <= x.shape[1] <= 3:
            raise ValueError(
                f"Particles.x: expected shape (N, d) with d in 1..3, got shape {x.shape}"
                + (" (for 1-D motion use shape (N, 1))" if x.ndim == 1 else "")
            )
        n, d = x.shape
        v = jnp.zeros_like(x) if v is None else as_float(v, "Particles.v")
        if v.shape != x.shape:
            raise ValueError(f"Particles.v: expected shape {x.shape} like x, got shape {v.shape}")
        m = as_float(m, "Particles.m", sign="positive")
        if m.shape == ():
            m = jnp.broadcast_to(m, (n,))
        if m.shape != (n,):
            raise ValueError(f"Particles.m: expected shape ({n},) or a scalar, got shape {m.shape}")
        self.x, self.v, self.m = x, v, m
        self.pinned = _pinned_mask(pinned, n)

    @property
    def n(self) -> int:
        """Number of particles `N`."""
        return self.x.shape[0]

    @property
    def dim(self) -> int:
        """Spatial dimension `d`."""
        return self.x.shape[1]

    @property
    def free(self) -> Float[Array, " N"]:
        """1.0 for a particle that moves under its forces, 0.0 for a pinned one."""
        if self.pinned is None:
            return jnp.ones(self.m.shape, self.m.dtype)
        return jnp.where(self.pinned, 0.0, 1.0).astype(self.m.dtype)


def _pinned_mask(pinned, n: int):
    if pinned is None:
        return None
    raw = concrete(pinned)
    if raw is None:  # traced: a boolean mask
        p = jnp.asarray(pinned)
        if p.dtype != jnp.bool_ or p.shape != (n,):
            raise ValueError(f"Particles.pinned: a traced value must be a boolean mask of shape ({n},), got {p.dtype}{p.shape}")
        return p
    if raw.dtype == bool:
        if raw.shape != (n,):
            raise ValueError(f"Particles.pinned: a boolean mask must have shape ({n},), got {raw.shape}")
        return raw
    if raw.dtype.kind not in "iu":
        raise ValueError(f"Particles.pinned: expected a boolean mask or integer indices, got dtype {raw.dtype}")
    if raw.ndim != 1:
        raise ValueError(f"Particles.pinned: indices must be 1-D, got shape {raw.shape}")
    check_index_range(raw, n, "Particles.pinned")
    mask = np.zeros(n, bool)
    mask[raw] = True
    return mask


def kinetic_energy(p: Particles) -> Float[Array, ""]:
    r"""Total kinetic energy $\sum_i \tfrac12 m_i |v_i|^2$ (J) of `p`, a scalar."""
    return 0.5 * jnp.sum(p.m * jnp.sum(p.v**2, axis=-1))
