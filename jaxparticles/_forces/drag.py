import jax.numpy as jnp
from jaxtyping import Array, Float

from .._validation import as_float
from .base import AbstractDissipation


class Drag(AbstractDissipation):
    r"""Viscous drag, Witkin's $f_\text{drag} = -k_\text{drag} v$, from the dissipation
    $D = \tfrac12 \sum_i k_i |v_i|^2$.

    **Arguments:**

    - `k`: drag coefficient (N·s/m = kg/s), `>= 0`: a scalar for every particle or shape `(N,)`.
    """

    k: Float[Array, "*N"]

    def __init__(self, k):
        k = as_float(k, "Drag.k", sign="nonnegative")
        if k.ndim > 1:
            raise ValueError(f"Drag.k: expected a scalar or shape (N,), got shape {k.shape}")
        self.k = k

    def check(self, x):
        if jnp.ndim(self.k) == 1 and jnp.shape(self.k)[0] != x.shape[0]:
            raise ValueError(f"Drag.k: has {jnp.shape(self.k)[0]} coefficients but there are {x.shape[0]} particles")
        return x

    def dissipation(self, x, v, m, t):
        del x, m, t
        return 0.5 * jnp.sum(self.k * jnp.sum(v * v, axis=-1))
