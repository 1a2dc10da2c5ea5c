"""Particle–particle contact: soft spheres over a neighbour list."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._neighbors import NeighborList
from .._numerics import safe_norm
from .._validation import as_float, concrete
from .base import AbstractPairInteraction
from .spring_law import spring_dissipation


class SoftSpheres(AbstractPairInteraction):
    r"""Soft-sphere repulsion between particles of radius $r$: for every pair of the
    neighbour list at distance $|l| < 2r$, the overlap energy

    $$e = \tfrac{k}{2}\,(2r - |l|)^2,$$

    whose negative gradient pushes the pair apart with force $k(2r - |l|)$ along $l/|l|$
    (0 for coincident particles). The pairs come from a [`jaxparticles.NeighborList`][] built
    with `cutoff >= 2 * radius`; rebuild it with `neighbors.update(x)` between solves and check
    `neighbors.overflow`.

    **Arguments:**

    - `neighbors`: the [`jaxparticles.NeighborList`][].
    - `radius`: $r$ (m), `> 0`, scalar.
    - `stiffness`: $k$ (N/m), `>= 0`, scalar.
    - `damping`: $c$ (N·s/m), `>= 0`, scalar: a normal damping force $-c\,(\dot l\cdot u)\,u$
        ($u = l/|l|$) while the pair overlaps, from the dissipation
        $\delta = \tfrac c2 (\dot l\cdot u)^2$. Default 0 (elastic).
    """

    radial: ClassVar[bool] = True

    neighbors: NeighborList
    radius: Float[Array, ""]
    stiffness: Float[Array, ""]
    damping: Float[Array, ""]

    def __init__(self, neighbors: NeighborList, radius, stiffness, damping=0.0):
        if not isinstance(neighbors, NeighborList):
            raise ValueError(f"SoftSpheres.neighbors: expected a jaxparticles.NeighborList, got {type(neighbors).__name__}")
        self.radius = as_float(radius, "SoftSpheres.radius", sign="positive")
        self.stiffness = as_float(stiffness, "SoftSpheres.stiffness", sign="nonnegative")
        self.damping = as_float(damping, "SoftSpheres.damping", sign="nonnegative")
        for name in ("radius", "stiffness", "damping"):
            if getattr(self, name).shape != ():
                raise ValueError(f"SoftSpheres.{name}: expected a scalar, got shape {getattr(self, name).shape}")
        raw = concrete(radius)  # a traced radius (built inside jit) is checked by `check` at run time
        if raw is not None and 2 * float(raw) > neighbors.cutoff + neighbors.skin + 1e-12:
            raise ValueError(f"SoftSpheres.radius: the neighbour list's cutoff {neighbors.cutoff} is shorter than the "
                             f"contact distance 2 * radius = {2 * float(raw)}; build it with cutoff >= 2 * radius")
        self.neighbors = neighbors

    @property
    def pairs(self) -> Int[Array, "C 2"]:
        return self.neighbors.pairs

    def check(self, x):
        if x.shape != self.neighbors.reference.shape:
            raise ValueError(f"SoftSpheres.neighbors: built for positions of shape {self.neighbors.reference.shape}, "
                             f"got {x.shape}")
        if concrete(self.radius) is None:
            reach = self.neighbors.cutoff + self.neighbors.skin + 1e-12
            x = eqx.error_if(x, 2 * self.radius > reach, f"SoftSpheres.radius: 2 * radius exceeds the neighbour "
                             f"list's cutoff {self.neighbors.cutoff}; build it with cutoff >= 2 * radius")
        return x

    def pair_energy(self, l, t):
        del t
        overlap = jnp.maximum(2 * self.radius - safe_norm(l), 0.0)
        return 0.5 * self.stiffness * overlap**2 * self.neighbors.mask

    def pair_dissipation(self, l, l_dot, t):
        del t
        touching = (safe_norm(l) < 2 * self.radius) & self.neighbors.mask
        return jnp.where(touching, spring_dissipation(self.damping, l, l_dot), 0.0)

