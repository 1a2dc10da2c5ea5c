from typing import ClassVar

from jaxtyping import Array, Float, Int

from .._numerics import safe_norm
from .._validation import as_float, as_index, check_index_range, check_scalar_or
from .base import AbstractPairInteraction
from .incidence import PairIncidence
from .spring_law import spring_dissipation, spring_energy


class Springs(AbstractPairInteraction):
    r"""Damped springs between pairs of particles (Witkin's damped spring), vectorised.

    With $l = x_1 - x_2$ for each pair, the energy and the dissipation are

    $$U = \sum_s \tfrac{k_s}{2} (|l| - r)^2, \qquad D = \sum_s \tfrac{k_d}{2} \Big(\dot l \cdot \tfrac{l}{|l|}\Big)^2,$$

    whose negative gradients are Witkin's force law
    $f_1 = -\big[k_s(|l| - r) + k_d\, \dot l \cdot l/|l|\big]\, l/|l|$, $f_2 = -f_1$.
    At $l = 0$ (coincident ends) the direction is undefined; the force along it is taken as 0
    and every value and gradient stays finite.

    **Arguments:**

    - `pairs`: particle indices `(S, 2)`, integers in `[0, N)`.
    - `stiffness`: $k_s$ (N/m), `>= 0`, a scalar shared by all springs or shape `(S,)`.
    - `damping`: $k_d$ (N·s/m), `>= 0`, scalar or `(S,)`. Default 0.
    - `rest_length`: $r$ (m), `>= 0`, scalar or `(S,)`. Default 0 (a zero-length spring).

    From concrete `pairs` the springs also build their `incidence` (each particle's springs, a
    [`jaxparticles.numerics.PairIncidence`][]), so forces are gathered per particle instead of
    scattered (faster on CPU). Build a new `Springs` to change the pairs: replacing `pairs` in place
    (`eqx.tree_at`) leaves stale tables, which `check` (run by `simulate` and `System.force`)
    reports as a `ValueError`.
    """

    radial: ClassVar[bool] = True

    pairs: Int[Array, "S 2"]
    stiffness: Float[Array, "*S"]
    damping: Float[Array, "*S"]
    rest_length: Float[Array, "*S"]
    incidence: PairIncidence | None

    def __init__(self, pairs, stiffness, damping=0.0, rest_length=0.0):
        pairs = as_index(pairs, "Springs.pairs")
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"Springs.pairs: expected shape (S, 2), got shape {pairs.shape}")
        s = pairs.shape[0]
        for name, value in (("stiffness", stiffness), ("damping", damping), ("rest_length", rest_length)):
            a = check_scalar_or(as_float(value, f"Springs.{name}", sign="nonnegative"), (s,), f"Springs.{name}", "one per spring")
            setattr(self, name, a)
        self.pairs = pairs
        self.incidence = PairIncidence.build(pairs)

    @classmethod
    def from_positions(cls, pairs, x, stiffness, damping=0.0):
        """Springs at rest in the configuration `x` `(N, d)`: `rest_length = |x[i] - x[j]|`."""
        pairs = as_index(pairs, "Springs.pairs")
        x = as_float(x, "x")
        check_index_range(pairs, x.shape[0], "Springs.pairs")
        rest = safe_norm(x[pairs[:, 0]] - x[pairs[:, 1]])
        return cls(pairs, stiffness, damping, rest)

    def check(self, x):
        if self.incidence is not None and (why := self.incidence.mismatch(self.pairs)) is not None:
            raise ValueError(f"Springs.incidence: {why}; build a new Springs(pairs, ...) to change the pairs")
        return check_index_range(self.pairs, x.shape[0], "Springs.pairs", x)

    def pair_incidence(self):
        return self.incidence

    def pair_energy(self, l, t):
        del t
        return spring_energy(self.stiffness, l, self.rest_length)

    def pair_dissipation(self, l, l_dot, t):
        del t
        return spring_dissipation(self.damping, l, l_dot)
