import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._numerics import safe_norm
from .._validation import as_float, as_index, check_index_range, check_scalar_or
from .base import AbstractDissipation, AbstractPotential, wrap_fn


class Coincidence(eqx.Module):
    r"""Witkin's behaviour function $c(x_1, x_2) = x_1 - x_2$: the two particles should
    be at the same place. Call with positions `(2, d)`; returns `(d,)`."""

    def __call__(self, xs):
        return xs[0] - xs[1]


class Distance(eqx.Module):
    r"""Witkin's behaviour function $c(x_1, x_2) = |x_1 - x_2| - r$: the particles should
    be `r` apart. Call with positions `(2, d)`; returns a scalar. `r` (m) is a differentiable leaf.
    Finite, with finite gradients, at $x_1 = x_2$."""

    r: Float[Array, ""]

    def __init__(self, r):
        r = as_float(r, "Distance.r", sign="nonnegative")
        self.r = r

    def __call__(self, xs):
        return safe_norm(xs[0] - xs[1]) - self.r


class Constraint(AbstractPotential, AbstractDissipation):
    r"""A behaviour function made a force: Witkin's generalised spring.

    For a behaviour function $c$ of the positions of the chosen particles (zero when things are
    "happy"), the energy $E = \tfrac{k_s}{2} c \cdot c$ and the dissipation
    $D = \tfrac{k_d}{2} \dot c \cdot \dot c$ with $\dot c = \tfrac{\partial c}{\partial x} v$
    give, by `jax.grad`, Witkin's
    $f_i = \tfrac{\partial c}{\partial x_i}^{\!\top} (-k_s c - k_d \dot c)$.

    **Arguments:**

    - `fn`: the behaviour function `fn(xs) -> c`, with `xs` the chosen positions `(k, d)` and `c`
        a scalar or an array. E.g. [`jaxparticles.Coincidence`][]`()` or
        [`jaxparticles.Distance`][]`(r)`, or any function (an `eqx.Module` keeps its parameters
        differentiable).
    - `indices`: which particles, `(k,)` for one constraint, or `(M, k)` for `M` constraints of
        the same function (vectorised with `jax.vmap`).
    - `stiffness`: $k_s$, `>= 0`, a scalar or `(M,)`. Units: N per unit of `c` per unit of `c`
        per metre, i.e. N/m when `c` is a length.
    - `damping`: $k_d$, `>= 0`, scalar or `(M,)`. Default 0.
    """

    fn: object
    indices: Int[Array, "*M k"]
    stiffness: Float[Array, "*M"]
    damping: Float[Array, "*M"]

    def __init__(self, fn, indices, stiffness, damping=0.0):
        self.fn = wrap_fn(fn, "Constraint.fn")
        indices = as_index(indices, "Constraint.indices")
        if indices.ndim not in (1, 2) or indices.shape[-1] == 0:
            raise ValueError(f"Constraint.indices: expected shape (k,) or (M, k), got shape {indices.shape}")
        self.indices = indices
        shape = indices.shape[:-1]
        for name, value in (("stiffness", stiffness), ("damping", damping)):
            a = check_scalar_or(as_float(value, f"Constraint.{name}", sign="nonnegative"), shape, f"Constraint.{name}", "one per constraint")
            setattr(self, name, a)

    def check(self, x):
        return check_index_range(self.indices, x.shape[0], "Constraint.indices", x)

    def _batched(self, f, *arrays):
        # One constraint: indices (k,). Many: (M, k), the same function vmapped over M.
        if self.indices.ndim == 1:
            return f(*(a[self.indices] for a in arrays))
        return jax.vmap(f)(*(a[self.indices] for a in arrays))

    def _sum_sq(self, coef, c):
        c = jnp.asarray(c)
        if self.indices.ndim == 1:
            return 0.5 * coef * jnp.sum(c * c)
        return 0.5 * jnp.sum(coef * jnp.sum(c.reshape(c.shape[0], -1) ** 2, axis=-1))

    def potential_energy(self, x, m, t):
        del m, t
        return self._sum_sq(self.stiffness, self._batched(self.fn, x))

    def dissipation(self, x, v, m, t):
        del m, t
        c_dot = self._batched(lambda xs, vs: jax.jvp(self.fn, (xs,), (vs,))[1], x, v)
        return self._sum_sq(self.damping, c_dot)
