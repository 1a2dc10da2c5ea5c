"""What a force is: a potential energy, a dissipation function, or a direct force.

A force never computes `-∂U/∂x` itself. It declares scalar functions and the
[`jaxparticles.System`][] derives every force from them with `jax.grad`, in one place
(`jaxparticles._system`), so the way the gradient is organised can change there alone: a force
may name a faster way to organise its own gradient (`force_kernel`, the pair and grid kernels
of `jaxparticles._kernels`), never a hand-derived formula.
"""

import abc
import functools
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, Scalar

from .. import _hessian, _kernels


class AbstractForce(eqx.Module):
    """Base of every force. A concrete force also derives from one or more of
    [`jaxparticles.AbstractPotential`][], [`jaxparticles.AbstractDissipation`][] and
    [`jaxparticles.AbstractDirectForce`][], and implements their methods."""

    @abc.abstractmethod
    def check(self, x: Float[Array, "N d"]) -> Float[Array, "N d"]:
        """Check the force against the particles it will act on (index ranges, dimensions).

        Raises `ValueError` naming the field when the values are concrete; for traced values,
        returns `x` wrapped in an `eqx.error_if` that fails at run time. Returns `x` otherwise.
        """

    def specialize(self) -> "AbstractForce":
        """The same force, with what is known now about its values (e.g. a coefficient that is a
        concrete 0) kept in static fields, for a solve to call before it traces every leaf. Never
        changes a value or a derivative. Default: `self`."""
        return self

    @property
    def velocity_dependent(self) -> bool:
        """Whether the force may depend on velocity (a dissipation, a direct force). A solver
        that updates velocities without seeing them (`diffrax.SemiImplicitEuler`) would drop it."""
        return False

    def force_kernel(self) -> Callable | None:
        """How this force's `-∂U/∂x - ∂D/∂v` is organised: a function `(x, v, t, *, reverse_mode)
        -> (N, d)` of its own (a kernel of `jaxparticles._kernels`; `reverse_mode`: it may carry
        a reverse-only rule), or `None` (the default) for [`jaxparticles.System`][] to derive it
        with the other forces from their summed energies."""
        return None

    def hessian(self, x: Float[Array, "N d"], v: Float[Array, "N d"], t: Scalar, *, reverse_mode: bool = False):
        """This force's part of the linearisation an implicit step solves with (an
        `AbstractHessian` of `jaxparticles._hessian`: symmetric positive semi-definite products
        with its stiffness and damping), or `None` (the default) for
        [`jaxparticles.System`][] to take the exact Hessians of its energies together with the
        other forces'. Pair and grid interactions return their per-pair blocks, projected.
        `reverse_mode`: it may carry a reverse-only rule (as `force_kernel`'s)."""
        return None


class AbstractPotential(AbstractForce):
    r"""A conservative force $f = -\partial U / \partial x$.

    `definite_hessian` (a class attribute): whether an implicit step's linearisation of it is
    positive semi-definite wherever it is taken — its energy is convex, or its `hessian`
    projects its own blocks. `False` (the default, e.g. `Constraint`, `Potential`): its
    Hessian is taken as it is and may be indefinite, which is named as the likely cause when
    an implicit step's conjugate gradients break down."""

    definite_hessian: ClassVar[bool] = False

    @abc.abstractmethod
    def potential_energy(self, x: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar) -> Scalar:
        """Potential energy `U(x, t)` (J) of positions `x` `(N, d)` with masses `m` `(N,)`."""


class AbstractDissipation(AbstractForce):
    r"""A velocity-dependent force $f = -\partial D / \partial v$ from a Rayleigh dissipation
    function $D(x, v, t) \ge 0$ (W/2: the power dissipated is $2D$ when `D` is quadratic in `v`)."""

    @property
    def velocity_dependent(self) -> bool:
        return True

    @abc.abstractmethod
    def dissipation(
        self, x: Float[Array, "N d"], v: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar
    ) -> Scalar:
        """Dissipation `D(x, v, t)` of state `(x, v)` `(N, d)` with masses `m` `(N,)`."""


class AbstractDirectForce(AbstractForce):
    """A force given directly, for what is neither conservative nor dissipative (wind fields)."""

    @property
    def velocity_dependent(self) -> bool:
        return True

    @abc.abstractmethod
    def direct_force(
        self, x: Float[Array, "N d"], v: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar
    ) -> Float[Array, "N d"]:
        """Force `(N, d)` (N) on each particle."""


class AbstractPairInteraction(AbstractPotential, AbstractDissipation):
    r"""A force between pairs of particles that depends only on each pair's separation
    $l = x_i - x_j$ and relative velocity $\dot l = v_i - v_j$ (springs, pair repulsion).

    A subclass gives the energy and dissipation *per pair*; the totals
    $U = \sum_s e_s(l_s)$ and $D = \sum_s \delta_s(l_s, \dot l_s)$ follow, and remain the
    source of truth. [`jaxparticles.System`][] derives the forces from them the fast way: the
    gradient of each pair's term with respect to its own separation, $g_s = \partial e_s/\partial l_s$,
    then one scalar scatter per component ($f_i \mathrel{-}= g_s$, $f_j \mathrel{+}= g_s$) —
    equal to $-\partial U/\partial x$, without the row scatter `jax.grad` of `x[pairs]` makes.
    A subclass whose `pair_incidence()` returns tables (a
    [`jaxparticles.numerics.PairIncidence`][] of its pairs, as [`jaxparticles.Springs`][] builds)
    has its per-pair gradients gathered per particle instead of scattered, and computed
    components-first: `pair_energy` and `pair_dissipation`
    are then evaluated one pair at a time under `jax.vmap` (with `l` of shape `(1, d)`), which
    takes every array field whose leading axis has length `S` as one value per pair and all
    others as shared. Such a subclass must keep per-pair parameters in that form (scalars or
    leading axis `S`), as `Springs` does.
    """

    definite_hessian: ClassVar[bool] = True  # each pair's block projected to its positive part

    pairs: eqx.AbstractVar[Int[Array, "S 2"]]
    # True when each pair's energy is a function of |l| alone and its dissipation damps along
    # l only (springs, soft spheres): the implicit solvers then project each pair's Hessian in
    # closed form instead of by an eigendecomposition.
    radial: ClassVar[bool] = False

    @abc.abstractmethod
    def pair_energy(self, l: Float[Array, "S d"], t: Scalar) -> Float[Array, " S"]:
        """Energy (J) of each pair, given the separations `l` `(S, d)` (m)."""

    def pair_dissipation(self, l: Float[Array, "S d"], l_dot: Float[Array, "S d"], t: Scalar) -> Float[Array, " S"]:
        """Dissipation (W/2) of each pair, given separations `l` and relative velocities
        `l_dot` `(S, d)`. Default: none."""
        del t
        return jnp.zeros(l.shape[:1], l.dtype)

    def separations(self, x: Float[Array, "N d"]) -> Float[Array, "S d"]:
        """`x[i] - x[j]` `(S, d)` for every pair `(i, j)`."""
        return x[self.pairs[:, 0]] - x[self.pairs[:, 1]]

    def pair_incidence(self):
        """Each particle's pairs as gather tables (a [`jaxparticles.numerics.PairIncidence`][]),
        or `None` (the default: forces are added with segment sums)."""
        return None

    def force_kernel(self):
        return functools.partial(_kernels.pair_force, self)

    def hessian(self, x, v, t, *, reverse_mode=False):
        return _hessian.PairHessian.build(self, x, v, t, reverse_mode=reverse_mode)

    def potential_energy(self, x, m, t):
        del m
        return jnp.sum(self.pair_energy(self.separations(x), t))

    def dissipation(self, x, v, m, t):
        del m
        return jnp.sum(self.pair_dissipation(self.separations(x), self.separations(v), t))


class AbstractGridInteraction(AbstractPotential, AbstractDissipation):
    r"""A pair force among particles laid out on a regular grid of `shape` (particle `p` at node
    `np.unravel_index(p, shape)`, C order), between every node `q` and its neighbour `q + o` for
    each of a few fixed grid `offsets` (a cloth's structural, shear and bend springs).

    Like [`jaxparticles.AbstractPairInteraction`][], a subclass gives the energy and
    dissipation *per pair*, here per offset family `k` on the grid of separations
    $l = x_q - x_{q + o_k}$ of shape `(d, *region)` (components first); the totals remain the
    source of truth. [`jaxparticles.System`][] takes each pair's gradient with respect to its own
    separation and adds it back into shifted slices of a force grid — a stencil, with no index
    arrays, gathers or scatters.
    """

    definite_hessian: ClassVar[bool] = True  # each pair's block projected to its positive part

    shape: eqx.AbstractVar[tuple[int, ...]]
    offsets: eqx.AbstractVar[tuple[tuple[int, ...], ...]]
    radial: ClassVar[bool] = False  # as for `AbstractPairInteraction`

    @abc.abstractmethod
    def pair_energy(self, k: int, l: Float[Array, "d *region"], t: Scalar) -> Float[Array, "*region"]:
        """Energy (J) of each pair of offset family `k`, given separations `l` `(d, *region)` (m)."""

    def pair_dissipation(self, k: int, l: Float[Array, "d *region"], l_dot: Float[Array, "d *region"], t: Scalar) -> Float[Array, "*region"]:
        """Dissipation (W/2) of each pair of family `k`, given separations and relative
        velocities `(d, *region)`. Default: none."""
        del k, l_dot, t
        return jnp.zeros(l.shape[1:], l.dtype)

    def to_grid(self, x: Float[Array, "N d"]) -> Float[Array, "d *shape"]:
        """`(N, d)` particle values as a grid of components `(d, *shape)`."""
        return _kernels.to_grid(self.shape, x)

    def separations(self, X: Float[Array, "d *shape"]) -> list[Float[Array, "d *region"]]:
        """`X[q] - X[q + o]` over each offset family's region, one array per offset."""
        return _kernels.grid_separations(self.shape, self.offsets, X)

    def force_kernel(self):
        return functools.partial(_kernels.grid_force, self)

    def hessian(self, x, v, t, *, reverse_mode=False):
        return _hessian.GridHessian.build(self, x, v, t, reverse_mode=reverse_mode)

    def potential_energy(self, x, m, t):
        del m
        return sum((jnp.sum(self.pair_energy(k, l, t)) for k, l in enumerate(self.separations(self.to_grid(x)))), jnp.zeros((), x.dtype))

    def dissipation(self, x, v, m, t):
        del m
        pairs = zip(self.separations(self.to_grid(x)), self.separations(self.to_grid(v)))
        return sum((jnp.sum(self.pair_dissipation(k, l, l_dot, t)) for k, (l, l_dot) in enumerate(pairs)), jnp.zeros((), x.dtype))


class _StaticFn(eqx.Module):
    """Holds a plain Python function as static data, so a `System` containing it stays a pytree
    of arrays only (`jax.jit`/`jax.grad` accept it). A user function that is itself an
    `eqx.Module` is kept as is, so its parameters remain dynamic, differentiable leaves."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, *args):
        return self.fn(*args)


def wrap_fn(fn, name: str):
    if not callable(fn):
        raise ValueError(f"{name}: expected a callable, got {type(fn).__name__}")
    return fn if isinstance(fn, eqx.Module) else _StaticFn(fn)
