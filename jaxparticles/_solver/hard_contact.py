import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._constraints import inverse_masses
from .._validation import as_float
from .base import AbstractPartitionedSolver, constraints_of


class HardContactEuler(AbstractPartitionedSolver):
    r"""Witkin's hard contact model on a symplectic-Euler step, for point–collider contact.

    Each step of size $h$, for every collider (signed distance $d$, normal $n = \nabla d$):

    1. **Resting contact.** A particle on the surface, $|d| < \epsilon_x$ and $|n\cdot v| < \epsilon_v$,
       that is pushed into it ($n\cdot f < 0$) has the pushing force cancelled, $f_c = (-n\cdot f)\,n$
       ("the wall pushes back"), and feels Witkin's linear friction
       $f_f = -k_f\,(-n\cdot f)\,v_T$; what is left of its (tiny) approach speed is dropped.
    2. **Step.** $v \leftarrow v + h f/m$, $x \leftarrow x + h v$ (order 1).
    3. **Colliding contact.** A particle with $d < \epsilon_x$ moving into the surface ($n\cdot v < 0$)
       has its velocity reflected, $v' = v_T - k_r v_N$ (with $k_r = 0$ for an approach slower than
       $\epsilon_v$: a landing), and a penetrating one is put back on the surface, $x \leftarrow x - d\,n$.

    4. **Hard constraints** ([`jaxparticles.HardConstraint`][]), if the system has any: after a
       step with a particle in resting or colliding contact, the velocities get the impulses of
       the constraints and contacts together
       ($v \leftarrow v + W A^\top\mu$ with $J v = 0$, each contact keeping its reset normal
       velocity; see `ConstraintSet.contact_impulse` in `jaxparticles._constraints`): a rigid body of rods
       bounces as a rigid body, its contact point with restitution $k_r$.

    $k_r$ is each collider's `restitution`, $k_f$ its `friction`. Colliders' soft-contact energies
    are not used. Everything is `jnp.where`, so the step stays `jit`-, `vmap`- and
    `grad`-compatible; gradients are those of the discrete map (exact between changes of contact
    state).

    **Arguments:**

    - `colliders`: the colliders; `None` (default) takes the system's when used in
        `jp.simulate`. With `diffrax.diffeqsolve` directly, pass them, the term must be a
        particle vector field without the colliders, and `args=(m, free)`.
    - `distance_tol`: $\epsilon_x$ (m), default 1e-4.
    - `velocity_tol`: $\epsilon_v$ (m/s), default 1e-2.
    """

    colliders: tuple | None = None
    distance_tol: jax.Array = eqx.field(default=1e-4, converter=lambda a: jnp.asarray(a))
    velocity_tol: jax.Array = eqx.field(default=1e-2, converter=lambda a: jnp.asarray(a))

    def __check_init__(self):
        as_float(self.distance_tol, "HardContactEuler.distance_tol", sign="positive")
        as_float(self.velocity_tol, "HardContactEuler.velocity_tol", sign="positive")

    def order(self, terms):
        return 1

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        if self.colliders is None:
            raise ValueError("HardContactEuler: no colliders (jp.simulate supplies the system's; diffeqsolve needs colliders=)")
        h = terms.contr(t0, t1)
        x0, v0 = y0
        free = args[1][:, None] > 0
        _, a = terms.vf(t0, y0, args)
        v = v0
        touching = []
        for c in self.colliders:
            v, a, pushed = self._resting(c, x0, v, a)
            touching.append(pushed)
        v1 = v + h * a * free
        x1 = x0 + h * v1
        for k, c in enumerate(self.colliders):
            x1, v1, hit = self._colliding(c, x1, v1, free)
            touching[k] = (touching[k] | hit) & free[:, 0]
        constraints = constraints_of(terms)
        if constraints is not None and self.colliders:  # (without colliders there is no impulse)
            normals = jnp.stack([jax.vmap(c.normal)(x1) for c in self.colliders])
            w = inverse_masses(args[0], args[1], x1.dtype)
            v1 = constraints.contact_impulse(x1, v1, w, normals, jnp.stack(touching))
        y1 = (x1, v1)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def _geometry(self, c, x):
        d = jax.vmap(c.signed_distance)(x)
        n = jax.vmap(c.normal)(x)
        return d, n

    def _resting(self, c, x, v, a):
        d, n = self._geometry(c, x)
        vn = jnp.sum(n * v, axis=-1)
        an = jnp.sum(n * a, axis=-1)
        pushed = (jnp.abs(d) < self.distance_tol) & (jnp.abs(vn) < self.velocity_tol) & (an < 0)
        vt = v - vn[:, None] * n
        # f_c = (-n.f) n cancels the push; f_f = -k_f (-n.f) v_T, per unit mass: k_f (n.a) v_T.
        correction = -an[:, None] * n + c.contact.friction * an[:, None] * vt
        # A resting particle has no normal approach speed left (|n.v| < velocity_tol): drop it,
        # so that it stays where it came to rest instead of creeping into the surface.
        v = jnp.where(pushed[:, None], v - jnp.minimum(vn, 0.0)[:, None] * n, v)
        return v, a + jnp.where(pushed[:, None], correction, 0.0), pushed

    def _colliding(self, c, x, v, free):
        d, n = self._geometry(c, x)
        vn = jnp.sum(n * v, axis=-1)
        hit = (d < self.distance_tol) & (vn < 0) & free[:, 0]
        # v' = v_T - k_r v_N; an approach slower than velocity_tol is a landing, not a bounce
        # (k_r = 0), so the particle comes to rest instead of micro-bouncing at the tolerance.
        kr = jnp.where(vn > -self.velocity_tol, 0.0, c.contact.restitution)
        v_new = v - (1.0 + kr)[:, None] * vn[:, None] * n
        x_new = x - jnp.minimum(d, 0.0)[:, None] * n                  # back onto the surface
        return jnp.where(hit[:, None], x_new, x), jnp.where(hit[:, None], v_new, v), hit


HardContactEuler.__init__.__doc__ = None
