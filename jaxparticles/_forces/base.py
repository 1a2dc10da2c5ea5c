"""What a force is: a potential energy, a dissipation function, or a direct force.

A force never computes `-∂U/∂x` itself. It declares scalar functions and the
[`jaxparticles.System`][] derives every force from them with `jax.grad`, in one place
(`jaxparticles._system`), so the way the gradient is organised can change there alone.
"""

import abc
from collections.abc import Callable

import equinox as eqx
from jaxtyping import Array, Float, Scalar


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


class AbstractPotential(AbstractForce):
    r"""A conservative force $f = -\partial U / \partial x$."""

    @abc.abstractmethod
    def potential_energy(self, x: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar) -> Scalar:
        """Potential energy `U(x, t)` (J) of positions `x` `(N, d)` with masses `m` `(N,)`."""


class AbstractDissipation(AbstractForce):
    r"""A velocity-dependent force $f = -\partial D / \partial v$ from a Rayleigh dissipation
    function $D(x, v, t) \ge 0$ (W/2: the power dissipated is $2D$ when `D` is quadratic in `v`)."""

    @abc.abstractmethod
    def dissipation(
        self, x: Float[Array, "N d"], v: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar
    ) -> Scalar:
        """Dissipation `D(x, v, t)` of state `(x, v)` `(N, d)` with masses `m` `(N,)`."""


class AbstractDirectForce(AbstractForce):
    """A force given directly, for what is neither conservative nor dissipative (wind fields)."""

    @abc.abstractmethod
    def direct_force(
        self, x: Float[Array, "N d"], v: Float[Array, "N d"], m: Float[Array, " N"], t: Scalar
    ) -> Float[Array, "N d"]:
        """Force `(N, d)` (N) on each particle."""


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
