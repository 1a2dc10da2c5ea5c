from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._validation import as_float
from .base import AbstractPotential


class Gravity(AbstractPotential):
    r"""Uniform gravity, Witkin's $f_\text{grav} = m G$, from the energy
    $U = -\sum_i m_i\, G \cdot x_i$.

    **Arguments:**

    - `g`: the acceleration $G$ (m/s²), shape `(d,)`, e.g. `jnp.array([0.0, -9.81])`.
    """

    definite_hessian: ClassVar[bool] = True  # linear in x: zero Hessian

    g: Float[Array, " d"]

    def __init__(self, g):
        g = as_float(g, "Gravity.g")
        if g.ndim != 1 or not 1 <= g.shape[0] <= 3:
            raise ValueError(f"Gravity.g: expected a vector of shape (d,) with d in 1..3, got shape {g.shape}")
        self.g = g

    def check(self, x):
        if x.shape[-1] != self.g.shape[-1]:
            raise ValueError(f"Gravity.g: has dimension {self.g.shape[-1]} but the particles have dimension {x.shape[-1]}")
        return x

    def potential_energy(self, x, m, t):
        del t
        return -jnp.sum(m * jnp.sum(x * self.g, axis=-1))
