import jax
import jax.numpy as jnp

from .base import AbstractDirectForce, AbstractPotential, wrap_fn


class ForceField(AbstractDirectForce):
    r"""A position- and time-dependent force field $f = F(x, t)$ (wind, a vortex, a user force).

    **Arguments:**

    - `fn`: `fn(x, t) -> f`. By default `x` is all positions `(N, d)` and `f` is `(N, d)` or
        broadcasts to it (a constant wind `(d,)`). With `per_particle=True`, `fn` takes one
        position `(d,)` and returns `(d,)`, and is vectorised with `jax.vmap`. Forces in N.
        `fn` may be an `eqx.Module`; its array fields are then parameters `jax.grad` sees.
    - `per_particle`: see above. Default `False`.

    A field is not a gradient of anything in general (wind can do net work around a loop), so it
    is a direct force.
    """

    fn: object
    per_particle: bool = False

    def __init__(self, fn, per_particle: bool = False):
        self.fn = wrap_fn(fn, "ForceField.fn")
        self.per_particle = bool(per_particle)

    @property
    def velocity_dependent(self) -> bool:
        return False  # fn(x, t)

    def check(self, x):
        return x

    def direct_force(self, x, v, m, t):
        del v, m
        f = jax.vmap(self.fn, in_axes=(0, None))(x, t) if self.per_particle else self.fn(x, t)
        f = jnp.asarray(f)
        try:
            return jnp.broadcast_to(f, x.shape).astype(x.dtype)
        except ValueError as e:
            raise ValueError(f"ForceField.fn: returned shape {f.shape}, which does not broadcast to the positions' {x.shape}") from e


class Potential(AbstractPotential):
    r"""Any potential energy $U(x, t)$; its force $-\partial U/\partial x$ comes from `jax.grad`.

    **Arguments:**

    - `fn`: `fn(x, t) -> U`, with `x` all positions `(N, d)` and `U` a scalar (J). May be an
        `eqx.Module` whose array fields are differentiable parameters.
    """

    fn: object

    def __init__(self, fn):
        self.fn = wrap_fn(fn, "Potential.fn")

    def check(self, x):
        return x

    def potential_energy(self, x, m, t):
        del m
        u = jnp.asarray(self.fn(x, t))
        if u.shape != ():
            raise ValueError(f"Potential.fn: must return a scalar energy, got shape {u.shape}")
        return u
