"""Colliders: geometry given by a signed distance, with a contact model.

The soft contact model (the default, differentiable everywhere) is an energy and a dissipation
like every other force, so `System` derives its forces with `jax.grad` in the same one place.
"""

import abc

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Scalar

from .._forces.base import AbstractDissipation, AbstractPotential
from .._hessian import ElementHessian, diagonal_blocks, psd_part
from .._numerics import safe_unit
from .._validation import as_float, concrete


class Contact(eqx.Module):
    r"""Parameters of a collider's contact, every one a differentiable leaf.

    Soft model (used by `jp.simulate` with any solver):

    - `stiffness` $k$ (N/m): penetration energy $\tfrac k2 \delta^2$ for depth $\delta = \max(0, -d)$,
        i.e. a normal force $k\delta$. At rest under gravity the depth is $mg/k$.
    - `damping` $c$ (N·s/m): normal damping force $-c\, s(\delta)\, v_N$, switched on smoothly
        over the first `damping_width` of depth ($s$ rises from 0 to 1 as a smoothstep).
        [`jaxparticles.damping_for_restitution`][] gives $c$ for a wanted restitution.
    - `friction` $k_f$ (s/m, Witkin's linear model): $f_f = -k_f N v_T$ with $N = k\delta$.
    - `mu` $\mu$ (Coulomb, dimensionless): $f_f = -\mu N v_T / \sqrt{|v_T|^2 + \varepsilon^2}$.
    - `friction_eps` $\varepsilon$ (m/s): the Coulomb smoothing speed, `> 0`. A particle held by
        static friction creeps at a speed of order $\varepsilon$.
    - `damping_width` (m): see `damping`; 0 switches damping on abruptly at contact.

    Hard model (Witkin's, [`jaxparticles.HardContactEuler`][]): `restitution` $k_r$ in
    [0, 1] in $v' = v_T - k_r v_N$, and `friction` $k_f$ in $f_f = -k_f(-n\cdot f)v_T$.
    """

    stiffness: Float[Array, ""]
    damping: Float[Array, ""]
    friction: Float[Array, ""]
    mu: Float[Array, ""]
    friction_eps: Float[Array, ""]
    damping_width: Float[Array, ""]
    restitution: Float[Array, ""]
    # Which of damping, friction, mu were concrete zeros when a solve was set up (`specialize`):
    # inside the solve's loop every leaf is traced, so this is how the dissipation can still
    # leave those terms out. Empty for a Contact built by a user.
    known_zero: frozenset = eqx.field(static=True)

    def __init__(self, stiffness=1e4, damping=0.0, friction=0.0, mu=0.0, friction_eps=1e-2,
                 damping_width=1e-3, restitution=1.0, *, owner="Contact", known_zero=()):
        values = dict(stiffness=stiffness, damping=damping, friction=friction, mu=mu,
                      friction_eps=friction_eps, damping_width=damping_width, restitution=restitution)
        for name, value in values.items():
            a = as_float(value, f"{owner}.{name}", sign="positive" if name == "friction_eps" else "nonnegative")
            if a.shape != ():
                raise ValueError(f"{owner}.{name}: expected a scalar, got shape {a.shape}")
            setattr(self, name, a)
        kr = concrete(restitution)
        if kr is not None and float(kr) > 1.0:
            raise ValueError(f"{owner}.restitution: must lie in [0, 1], got {float(kr)}")
        known_zero = frozenset(known_zero)
        for name in known_zero:
            if name not in _ZERO_SKIPPABLE:
                raise ValueError(f"{owner}.known_zero: {name!r} is not one of {_ZERO_SKIPPABLE}")
            if (value := concrete(values[name])) is not None and np.any(value != 0):
                raise ValueError(f"{owner}.known_zero: {name} is {float(value)}, not 0")
        self.known_zero = known_zero

    def specialize(self) -> "Contact":
        """The same contact, remembering which of `damping`, `friction`, `mu` are concrete zeros
        now (a static field, so it survives a solve's tracing and their terms cost nothing)."""
        zeros = frozenset(name for name in _ZERO_SKIPPABLE if _is_concrete_zero(getattr(self, name)))
        values = {name: getattr(self, name) for name in CONTACT_FIELDS}
        return Contact(**values, known_zero=self.known_zero | zeros)


CONTACT_FIELDS = ("stiffness", "damping", "friction", "mu", "friction_eps", "damping_width", "restitution")
_ZERO_SKIPPABLE = ("damping", "friction", "mu")


class AbstractCollider(AbstractPotential, AbstractDissipation):
    """A collider: a signed distance `d(x)` (positive outside, m) and a [`jaxparticles.Contact`][].

    Its outward normal is $\\nabla d$, computed with `jax.grad`. Subclasses implement
    `signed_distance` for one point and the `dim` property; the soft contact energy and dissipation
    are shared here.
    """

    definite_hessian: ClassVar[bool] = True  # each particle's block projected (flat colliders: convex)
    # Whether the signed distance is linear in x (a plane): its penalty is then convex and its
    # Hessian is taken as it is; a curved surface's is not (see `hessian`).
    flat: ClassVar[bool] = False

    contact: eqx.AbstractVar[Contact]

    @abc.abstractmethod
    def signed_distance(self, x: Float[Array, " d"]) -> Scalar:
        """Signed distance (m) of one point `x` `(d,)` from the surface: > 0 outside."""

    @property
    @abc.abstractmethod
    def dim(self) -> int | None:
        """The spatial dimension the geometry is defined in, or None for any (a property, as
        [`jaxparticles.Particles.dim`][] is)."""

    def check(self, x):
        d = self.dim
        if d is not None and d != x.shape[-1]:
            raise ValueError(f"{type(self).__name__}: is {d}-dimensional but the particles have dimension {x.shape[-1]}")
        return x

    def specialize(self):
        return eqx.tree_at(lambda c: c.contact, self, self.contact.specialize())

    def normal(self, x: Float[Array, " d"]) -> Float[Array, " d"]:
        """Unit outward normal at `x`: the normalised gradient of the signed distance."""
        return safe_unit(jax.grad(self.signed_distance)(x))

    # Convenient read access: `plane.stiffness` is `plane.contact.stiffness`.
    stiffness = property(lambda self: self.contact.stiffness)
    damping = property(lambda self: self.contact.damping)
    friction = property(lambda self: self.contact.friction)
    mu = property(lambda self: self.contact.mu)
    restitution = property(lambda self: self.contact.restitution)

    def depth(self, x: Float[Array, "N d"]) -> Float[Array, " N"]:
        """Penetration depth `max(0, -d)` (m) of each particle."""
        d = jax.vmap(self.signed_distance)(x)
        # (`where`, not `maximum`: the same value and derivative away from d = 0, without the
        # tie-splitting select and divide jax's `maximum` derivative costs at every particle.)
        return jnp.where(d < 0, -d, 0.0)

    def potential_energy(self, x, m, t):
        del m, t
        return 0.5 * self.contact.stiffness * jnp.sum(self.depth(x) ** 2)

    def hessian(self, x, v, t, *, reverse_mode=False):
        r"""The contact's part of an implicit step's matrix, particle by particle. The penalty
        $\tfrac{k}{2}\delta^2$ of the depth $\delta = -d(x) > 0$ has the Hessian
        $k(\nabla d \nabla d^\top - \delta\, \nabla^2 d)$; for a ball
        $\nabla^2 d = (I - n n^\top)/|x - c|$, so a penetrating particle gets $-k\delta/|x - c|$
        across the normal: negative, and at large $h^2 k$ larger than its mass, which breaks
        the conjugate gradients down. Each particle's $d \times d$ block (the energy is a sum
        over particles) is therefore projected to its positive part (`psd_part`); the
        dissipations' blocks (convex in $v$) are taken as they are. A `flat` collider (a plane)
        is convex and left to the exact Hessian-vector products (`None`)."""
        del reverse_mode
        if self.flat:
            return None
        stiff = psd_part(diagonal_blocks(lambda y: self.potential_energy(y, None, t), x))
        damp = diagonal_blocks(lambda w: self.dissipation(x, w, None, t), v)
        return ElementHessian(None, stiff, damp, x.shape[0])

    def dissipation(self, x, v, m, t):
        del m, t
        c = self.contact
        # A term whose coefficient was a concrete 0 when the solve was set up (not a parameter
        # being traced, vmapped or differentiated; `Contact.specialize`) is
        # exactly 0 with all its derivatives in x and v: leave it out of the trace. A plain
        # ground (stiffness only) then costs no normals, projections or square roots per particle.
        damped, linear, coulomb = (name not in c.known_zero for name in _ZERO_SKIPPABLE)
        if not (damped or linear or coulomb):
            return jnp.zeros((), x.dtype)
        depth = self.depth(x)
        n = jax.vmap(self.normal)(x)
        vn = jnp.sum(n * v, axis=-1)
        total = jnp.zeros((), x.dtype)
        if damped:
            width = jnp.where(c.damping_width > 0, c.damping_width, 1.0)
            u = jnp.where(c.damping_width > 0, jnp.clip(depth / width, 0.0, 1.0), (depth > 0).astype(depth.dtype))
            switch = u * u * (3.0 - 2.0 * u)
            total = total + jnp.sum(0.5 * c.damping * switch * vn**2)
        if linear or coulomb:
            vt = v - vn[:, None] * n
            normal_force = c.stiffness * depth
            vt_sq = jnp.sum(vt * vt, axis=-1)
            if linear:
                total = total + jnp.sum(0.5 * c.friction * normal_force * vt_sq)
            if coulomb:
                total = total + jnp.sum(c.mu * normal_force * jnp.sqrt(vt_sq + c.friction_eps**2))
        return total


def _is_concrete_zero(coefficient) -> bool:
    """Whether a coefficient's value is known now and is exactly 0."""
    value = concrete(coefficient)
    return value is not None and not np.any(value != 0)


def damping_for_restitution(restitution, stiffness, mass):
    r"""Normal damping $c$ (N·s/m) that gives coefficient of restitution `restitution` $e$ to a
    particle of `mass` $m$ (kg) on soft contact of `stiffness` $k$ (N/m).

    The contact is a damped linear oscillator while the particle penetrates; it leaves after half a
    damped period with its speed multiplied by $e = \exp(-\zeta\pi/\sqrt{1 - \zeta^2})$,
    $\zeta = c / (2\sqrt{km})$. Inverting,
    $c = 2\sqrt{km}\,(-\ln e)/\sqrt{\pi^2 + \ln^2 e}$. Exact when damping acts over the whole
    contact (`damping_width=0`) and gravity is small against the contact force; the smooth switch-on
    makes the actual restitution slightly higher.
    """
    e = jnp.asarray(restitution)
    log_e = jnp.log(e)
    zeta = -log_e / jnp.sqrt(jnp.pi**2 + log_e**2)
    return 2.0 * zeta * jnp.sqrt(stiffness * mass)


def restitution_for_damping(damping, stiffness, mass):
    r"""The inverse of [`jaxparticles.damping_for_restitution`][]: $e = \exp(-\zeta\pi/\sqrt{1-\zeta^2})$
    (0 when the contact is critically damped or more)."""
    zeta = damping / (2.0 * jnp.sqrt(stiffness * mass))
    safe = jnp.minimum(zeta, 1.0 - 1e-7)
    return jnp.where(zeta < 1.0, jnp.exp(-jnp.pi * safe / jnp.sqrt(1.0 - safe**2)), 0.0)
