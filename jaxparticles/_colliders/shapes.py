from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._forces.base import wrap_fn
from .._numerics import safe_norm
from .._validation import as_float, concrete
from .base import CONTACT_FIELDS, AbstractCollider, Contact


def _point(value, name, dim=None, sign=None):
    a = as_float(value, name, sign=sign)
    if a.ndim != 1 or not 1 <= a.shape[0] <= 3 or (dim is not None and a.shape[0] != dim):
        want = f"({dim},)" if dim is not None else "(d,) with d in 1..3"
        raise ValueError(f"{name}: expected shape {want}, got shape {a.shape}")
    return a


_CONTACT_DOC = """
    Contact keywords, the same on every collider (see [`jaxparticles.Contact`][]): `stiffness`
    (N/m, default 1e4), `damping` (N·s/m, default 0), `friction` (the linear $k_f$ of Witkin's
    notes, default 0), `mu` (Coulomb, default 0), `friction_eps` (m/s, default 0.01),
    `damping_width` (m, default 1e-3), `restitution` (hard and exact models, default 1). Or pass
    a ready `contact=jp.Contact(...)`.
"""


def _contact(owner, contact, kwargs):
    if contact is not None:
        if kwargs:
            raise ValueError(f"{owner}: pass either contact= or contact keywords ({', '.join(kwargs)}), not both")
        if not isinstance(contact, Contact):
            raise ValueError(f"{owner}.contact: expected a jaxparticles.Contact, got {type(contact).__name__}")
        return contact
    unknown = sorted(set(kwargs) - set(CONTACT_FIELDS))
    if unknown:
        raise ValueError(f"{owner}: unknown contact keyword(s) {', '.join(unknown)}; the contact keywords are "
                         f"{', '.join(CONTACT_FIELDS)}")
    return Contact(owner=owner, **kwargs)


class Plane(AbstractCollider):
    r"""The plane through `point` with normal `normal`; `d(x) = (x - p)\cdot n/|n|` (> 0 on the
    side the normal points to). A line in 2-D, a point with a direction in 1-D.

    **Arguments:** `point` `(d,)` (m), `normal` `(d,)` (nonzero; normalised here), then the
    contact keywords.
    """

    flat: ClassVar[bool] = True  # d is linear in x: the penalty is convex

    point: Float[Array, " d"]
    normal_vector: Float[Array, " d"]
    contact: Contact

    def __init__(self, point, normal, *, contact=None, **kwargs):
        self.point = _point(point, "Plane.point")
        n = _point(normal, "Plane.normal", self.point.shape[0])
        raw = concrete(normal)
        if raw is not None and not np.sum(raw.astype(float) ** 2) > 0:
            raise ValueError("Plane.normal: must be nonzero")
        self.normal_vector = n / safe_norm(n)
        self.contact = _contact("Plane", contact, kwargs)

    @property
    def dim(self):
        return self.point.shape[0]

    def signed_distance(self, x):
        return jnp.sum((x - self.point) * self.normal_vector, axis=-1)

    def normal(self, x):
        # The gradient of the signed distance is the (unit) normal vector everywhere: the same
        # value `jax.grad` gives, without normalising it again at every particle.
        return jnp.broadcast_to(self.normal_vector, jnp.shape(x)).astype(jnp.result_type(x, self.normal_vector))


class Sphere(AbstractCollider):
    r"""A ball (a disc in 2-D) of `radius` around `center`: `d(x) = |x - c| - r` outside it, or,
    with `inside=True`, a spherical container (a bowl): `d(x) = r - |x - c|`.

    **Arguments:** `center` `(d,)` (m), `radius` (m, > 0), `inside` (default False), then contact
    parameters.
    """

    center: Float[Array, " d"]
    radius: Float[Array, ""]
    inside: bool = eqx.field(static=True)  # chooses the geometry; a leaf would be traced under jit
    contact: Contact

    def __init__(self, center, radius, inside: bool = False, *, contact=None, **kwargs):
        self.center = _point(center, "Sphere.center")
        radius = as_float(radius, "Sphere.radius", sign="positive")
        if radius.shape != ():
            raise ValueError(f"Sphere.radius: expected a scalar, got shape {radius.shape}")
        self.radius, self.inside = radius, bool(inside)
        self.contact = _contact("Sphere", contact, kwargs)

    @property
    def dim(self):
        return self.center.shape[0]

    def signed_distance(self, x):
        d = safe_norm(x - self.center) - self.radius
        return -d if self.inside else d


class Box(AbstractCollider):
    r"""An axis-aligned box with `center` and `half_extents`, as an obstacle (`d > 0` outside),
    or, with `inside=True`, a container (`d > 0` inside). The exact box signed distance:
    $q = |x - c| - h$, $d = |\max(q, 0)| + \min(\max_i q_i, 0)$.

    **Arguments:** `center` `(d,)`, `half_extents` `(d,)` (m, > 0), `inside`, contact parameters.
    """

    center: Float[Array, " d"]
    half_extents: Float[Array, " d"]
    inside: bool = eqx.field(static=True)  # chooses the geometry; a leaf would be traced under jit
    contact: Contact

    def __init__(self, center, half_extents, inside: bool = False, *, contact=None, **kwargs):
        self.center = _point(center, "Box.center")
        self.half_extents = _point(half_extents, "Box.half_extents", self.center.shape[0], sign="positive")
        self.inside = bool(inside)
        self.contact = _contact("Box", contact, kwargs)

    @property
    def dim(self):
        return self.center.shape[0]

    def signed_distance(self, x):
        q = jnp.abs(x - self.center) - self.half_extents
        d = safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q), 0.0)
        return -d if self.inside else d


class SDF(AbstractCollider):
    r"""Any geometry given as a signed distance function `fn(x) -> d` of one point `x` `(d,)`
    (m; > 0 outside). `fn` may be an `eqx.Module` with differentiable parameters. The normal is
    `jax.grad(fn)`, so `fn` should be a true distance (|∇d| = 1) near the surface for the contact
    stiffness to mean N/m.

    **Arguments:** `fn`, then contact parameters.
    """

    fn: object
    contact: Contact

    def __init__(self, fn, *, contact=None, **kwargs):
        self.fn = wrap_fn(fn, "SDF.fn")
        self.contact = _contact("SDF", contact, kwargs)

    @property
    def dim(self):
        return None

    def signed_distance(self, x):
        d = jnp.asarray(self.fn(x))
        if d.shape != ():
            raise ValueError(f"SDF.fn: must return a scalar distance for one point, got shape {d.shape}")
        return d


# The contact keywords, the same on every collider, in each collider's docstring.
for _cls in (Plane, Sphere, Box, SDF,):
    _cls.__doc__ = _cls.__doc__.rstrip() + "\n" + _CONTACT_DOC
