import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._numerics import safe_norm
from .._validation import as_float, as_index, check_index_range, check_scalar_or
from .._hessian import ElementHessian, element_blocks
from .base import AbstractDissipation, AbstractPotential, wrap_fn


class Coincidence(eqx.Module):
    r"""Witkin's behaviour function $c(x_1, x_2) = x_1 - x_2$: the two particles should
    be at the same place. Call with positions `(2, d)`; returns `(d,)`."""

    def __call__(self, xs):
        return xs[0] - xs[1]


class Distance(eqx.Module):
    r"""Witkin's behaviour function $c(x_1, x_2) = |x_1 - x_2| - r$: the particles should
    be `r` apart. Call with positions `(2, d)`; returns a scalar. `r` (m) is a differentiable leaf.
    Finite, with finite gradients, at $x_1 = x_2$.

    In a [`jaxparticles.Constraint`][] or [`jaxparticles.HardConstraint`][] over `(M, 2)`
    indices, `r` is a scalar (every row the same length) or `(M,)`, one length per row, as for
    `Springs`' rest lengths; any other shape is a `ValueError` there."""

    r: Float[Array, ""]

    def __init__(self, r):
        r = as_float(r, "Distance.r", sign="nonnegative")
        self.r = r

    def __call__(self, xs):
        return safe_norm(xs[0] - xs[1]) - self.r


class AbstractRowBehaviour(eqx.Module):
    """A behaviour function with parameters of its own for every row of a constraint's `(M, k)`
    indices (e.g. a triangle's rest shape): each array leaf has leading dimension `M`, and
    `__call__(xs)` is written for one row, its leaves without that dimension, and positions
    `xs` `(k, d)`. A [`jaxparticles.Constraint`][] maps it over its rows with them."""

    @abc.abstractmethod
    def __call__(self, xs):
        """The behaviour `c` of one row's positions `xs` `(k, d)`."""


def row_axes(fn, indices, owner: str):
    """`jax.vmap`'s `in_axes` for `fn` over the rows of `(M, k)` `indices`: `None` (every row
    shares `fn`), or, for a [`jaxparticles.Distance`][] with one length per row or an
    `AbstractRowBehaviour`, its leaves mapped over the rows. Raises `ValueError` naming `owner`
    for a leaf of any other shape."""
    if isinstance(fn, AbstractRowBehaviour):
        if indices.ndim != 2:
            raise ValueError(f"{owner}.indices: {type(fn).__name__} has one set of parameters per row; expected (M, k) "
                             f"indices, got shape {indices.shape}")
        for leaf in jax.tree.leaves(fn):
            if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != indices.shape[0]:
                raise ValueError(f"{owner}.fn: {type(fn).__name__} has a leaf of shape {jnp.shape(leaf)}; expected a "
                                 f"leading dimension of {indices.shape[0]}, one per row of the indices")
        return jax.tree.map(lambda _: 0, fn)
    if not isinstance(fn, Distance):
        return None
    r_shape = jnp.shape(fn.r)
    if r_shape == ():
        return None
    if indices.ndim == 2 and r_shape == (indices.shape[0],):
        return jax.tree.map(lambda _: 0, fn)
    rows = "one constraint, so a scalar" if indices.ndim == 1 else f"a scalar or one per row, ({indices.shape[0]},)"
    raise ValueError(f"{owner}.fn: Distance.r has shape {r_shape}; expected {rows}")


def rows_applied(f, fn, axes, *arrays):
    """`f(fn, *rows)` for each row of `arrays` `(M, ...)` (`jax.vmap`), `fn` mapped by `axes`."""
    return jax.vmap(f, in_axes=(axes,) + (0,) * len(arrays))(fn, *arrays)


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
        the same function (vectorised with `jax.vmap`; a `Distance` may have one length per
        row).
    - `stiffness`: $k_s$, `>= 0`, a scalar or `(M,)`. Units: N per unit of `c` per unit of `c`
        per metre, i.e. N/m when `c` is a length.
    - `damping`: $k_d$, `>= 0`, scalar or `(M,)`. Default 0.
    - `hessian_mode`: how an implicit step linearises it (the forces are the same either way).
        `"projected"` (default): each constraint's own $(kd) \times (kd)$ Hessian block
        $k_s (J^\top J + \sum_i c_i \nabla^2 c_i)$, $J = \partial c/\partial x$ of its `k`
        particles, projected to its positive part (an eigendecomposition per constraint;
        Teran et al., SCA 2005); `"gauss-newton"`: $k_s J^\top J$ (Baraff & Witkin, 1998),
        cheaper, without the curvature of `c`. Either is positive semi-definite, so the step's
        conjugate gradients cannot break down on it, however stiff the constraint; the damping's
        block $k_d J^\top J$ is exact.
    """

    fn: object
    indices: Int[Array, "*M k"]
    stiffness: Float[Array, "*M"]
    damping: Float[Array, "*M"]
    hessian_mode: str = eqx.field(static=True)

    definite_hessian: ClassVar[bool] = True  # each constraint's block projected (or Gauss-Newton)

    def __init__(self, fn, indices, stiffness, damping=0.0, hessian_mode="projected"):
        if hessian_mode not in ("projected", "gauss-newton"):
            raise ValueError(f"Constraint.hessian_mode: expected 'projected' or 'gauss-newton', got {hessian_mode!r}")
        self.hessian_mode = hessian_mode
        self.fn = wrap_fn(fn, "Constraint.fn")
        indices = as_index(indices, "Constraint.indices")
        if indices.ndim not in (1, 2) or indices.shape[-1] == 0:
            raise ValueError(f"Constraint.indices: expected shape (k,) or (M, k), got shape {indices.shape}")
        self.indices = indices
        row_axes(self.fn, indices, "Constraint")
        shape = indices.shape[:-1]
        for name, value in (("stiffness", stiffness), ("damping", damping)):
            a = check_scalar_or(as_float(value, f"Constraint.{name}", sign="nonnegative"), shape, f"Constraint.{name}", "one per constraint")
            setattr(self, name, a)

    def check(self, x):
        return check_index_range(self.indices, x.shape[0], "Constraint.indices", x)

    def _batched(self, f, *arrays):
        # One constraint: indices (k,). Many: (M, k), the function vmapped over M (a Distance's
        # lengths with it, where there is one per row). `f(fn, *rows)`.
        if self.indices.ndim == 1:
            return f(self.fn, *(a[self.indices] for a in arrays))
        return rows_applied(f, self.fn, row_axes(self.fn, self.indices, "Constraint"),
                            *(a[self.indices] for a in arrays))

    def _sum_sq(self, coef, c):
        c = jnp.asarray(c)
        if self.indices.ndim == 1:
            return 0.5 * coef * jnp.sum(c * c)
        return 0.5 * jnp.sum(coef * jnp.sum(c.reshape(c.shape[0], -1) ** 2, axis=-1))

    def potential_energy(self, x, m, t):
        del m, t
        return self._sum_sq(self.stiffness, self._batched(lambda fn, xs: fn(xs), x))

    def dissipation(self, x, v, m, t):
        del m, t
        c_dot = self._batched(lambda fn, xs, vs: jax.jvp(fn, (xs,), (vs,))[1], x, v)
        return self._sum_sq(self.damping, c_dot)

    def hessian(self, x, v, t, *, reverse_mode=False):
        del v, t, reverse_mode
        indices = self.indices if self.indices.ndim == 2 else self.indices[None]
        m = indices.shape[0]
        mapped = self.indices.ndim == 2 and row_axes(self.fn, self.indices, "Constraint") is not None
        row_fn = (lambda e: jax.tree.map(lambda a: a[e], self.fn)) if mapped else (lambda e: self.fn)
        ks = jnp.broadcast_to(self.stiffness, (m,))
        kd = jnp.broadcast_to(self.damping, (m,))
        behaviour = lambda xs, e: jnp.ravel(row_fn(e)(xs))
        energy = lambda xs, e: 0.5 * ks[e] * jnp.sum(behaviour(xs, e) ** 2)
        stiff, damp = element_blocks(energy, behaviour, x[indices], ks, kd, self.hessian_mode)
        return ElementHessian(indices, stiff, damp, x.shape[0])
