from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._validation import as_float, as_index, check_index_range
from .base import AbstractDissipation, AbstractPotential
from .spring_law import spring_dissipation, spring_energy


class MouseSpring(AbstractPotential, AbstractDissipation):
    r"""A damped zero-length spring from an `anchor` point (the mouse pointer) to one particle:
    Witkin's basic user interaction, pulling a system around.

    With $l = x_i - a$ for the grabbed particle `i` and a still anchor,

    $$U = \alpha\, \tfrac{k_s}{2} |l|^2, \qquad D = \alpha\, \tfrac{k_d}{2} \Big(v_i \cdot \tfrac{l}{|l|}\Big)^2,$$

    so $f_i = -\alpha\,[k_s |l| + k_d\, v_i \cdot \hat l]\,\hat l$ (Witkin's damped spring
    with rest length 0), where $\alpha$ is `active` (1 while the button is held, 0 after release).

    `anchor`, `index` and `active` are dynamic leaves: one compiled step serves every drag,
    grab and release (no re-tracing). Use [`jaxparticles.MouseSpring.grab`][], `move` and
    `release` to get updated copies.

    **Arguments:**

    - `dim`: the space's dimension `d` (2 or 3), for the anchor's shape.
    - `stiffness`: $k_s$ (N/m), `>= 0`. Default 50.
    - `damping`: $k_d$ (N·s/m), `>= 0`. Default 1.
    - `index`: the grabbed particle, an integer in `[0, N)`. Default 0.
    - `anchor`: the pointer position `(d,)` (m). Default the origin.
    - `active`: 1.0 (pulling) or 0.0 (released), any value in `[0, 1]` scales the spring.
        Default 0.0.
    """

    definite_hessian: ClassVar[bool] = True  # a zero-length spring: convex

    anchor: Float[Array, " d"]
    index: Int[Array, ""]
    stiffness: Float[Array, ""]
    damping: Float[Array, ""]
    active: Float[Array, ""]

    def __init__(self, dim=2, stiffness=50.0, damping=1.0, index=0, anchor=None, active=0.0):
        anchor = jnp.zeros(dim) if anchor is None else anchor
        self.anchor = as_float(anchor, "MouseSpring.anchor")
        if self.anchor.shape != (dim,):
            raise ValueError(f"MouseSpring.anchor: expected shape ({dim},), got shape {self.anchor.shape}")
        self.index = as_index(index, "MouseSpring.index")
        if self.index.shape != ():
            raise ValueError(f"MouseSpring.index: expected one particle index (a scalar), got shape {self.index.shape}")
        check_index_range(self.index, None, "MouseSpring.index")
        for name, value in (("stiffness", stiffness), ("damping", damping), ("active", active)):
            a = as_float(value, f"MouseSpring.{name}", sign="nonnegative")
            if a.shape != ():
                raise ValueError(f"MouseSpring.{name}: expected a scalar, got shape {a.shape}")
            setattr(self, name, a)

    def grab(self, index, anchor) -> "MouseSpring":
        """A copy pulling particle `index` toward `anchor` `(d,)`."""
        return MouseSpring(self.anchor.shape[0], self.stiffness, self.damping, index, anchor, 1.0)

    def move(self, anchor) -> "MouseSpring":
        """A copy with the anchor moved to `anchor` `(d,)` (the pointer moved)."""
        return MouseSpring(self.anchor.shape[0], self.stiffness, self.damping, self.index, anchor, self.active)

    def release(self) -> "MouseSpring":
        """A copy that no longer pulls (`active = 0`)."""
        return MouseSpring(self.anchor.shape[0], self.stiffness, self.damping, self.index, self.anchor, 0.0)

    def check(self, x):
        if x.shape[-1] != self.anchor.shape[0]:
            raise ValueError(f"MouseSpring.anchor: has {self.anchor.shape[0]} coordinates but the particles have {x.shape[-1]}")
        return check_index_range(self.index, x.shape[0], "MouseSpring.index", x)

    def potential_energy(self, x, m, t):
        del m, t
        return self.active * spring_energy(self.stiffness, x[self.index] - self.anchor, 0.0)

    def dissipation(self, x, v, m, t):
        del m, t
        # The anchor is still: the spring's relative velocity is the particle's own.
        return self.active * spring_dissipation(self.damping, x[self.index] - self.anchor, v[self.index])
