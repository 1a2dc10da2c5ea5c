"""How colliders act: the contact models a simulation chooses from (`simulate(..., contact=)`).

A collider declares geometry (a signed distance) and contact parameters; the contact model
decides what happens when a particle reaches it. One choice, made in one place, for every
collider of the system.
"""

import equinox as eqx
import jax.numpy as jnp

from ._validation import as_float


class AbstractContactModel(eqx.Module):
    """Base of the contact models: [`jaxparticles.SoftContact`][] (the default),
    [`jaxparticles.HardContact`][] and [`jaxparticles.ExactImpacts`][]."""


class SoftContact(AbstractContactModel):
    r"""Soft, differentiable contact (the default): each collider adds a penetration energy
    $\tfrac k2 \delta^2$, normal damping and friction dissipations to the system's forces (see
    [`jaxparticles.Contact`][]), so contact is part of the vector field and every solver,
    adjoint and derivative works through it. Resting contact rests at depth $mg/k$."""


class HardContact(AbstractContactModel):
    r"""The hard contact model of Witkin's *Physically Based Modeling* notes, on a
    symplectic-Euler step ([`jaxparticles.HardContactEuler`][]): a colliding particle has its
    velocity reflected, $v' = v_T - k_r v_N$ ($k_r$ the collider's `restitution`), a resting one
    has the pushing force cancelled and feels linear friction $-k_f(-n\cdot f)v_T$. Fixed steps.
    With [`jaxparticles.HardConstraint`][]s, a step with a particle in contact also applies the
    constraints' impulses, solved with the contacts' (a body of rods bounces as a rigid body).

    **Arguments:**

    - `distance_tol`: $\epsilon_x$ (m), within which a particle is on the surface. Default 1e-4.
    - `velocity_tol`: $\epsilon_v$ (m/s), below which an approach is a landing. Default 1e-2.
    """

    distance_tol: float = 1e-4
    velocity_tol: float = 1e-2

    def __check_init__(self):
        as_float(self.distance_tol, "HardContact.distance_tol", sign="positive")
        as_float(self.velocity_tol, "HardContact.velocity_tol", sign="positive")


class ExactImpacts(AbstractContactModel):
    r"""Exact, event-located point–collider impacts: between impacts the system's forces (not
    the colliders' soft contact) are integrated by `diffrax.diffeqsolve` with a `diffrax.Event`
    per (particle, collider) pair that fires when the signed distance crosses zero downwards; at
    an impact the velocity is reset, $v' = v_T - k_r v_N$, and integration continues. Gradients
    flow through the impact times by the implicit function theorem,
    $\partial t^*/\partial\theta = -(\nabla d\cdot\partial x/\partial\theta)/(\nabla d\cdot v)$,
    and through the reset.

    **Arguments:**

    - `max_impacts`: the most impacts (segments) simulated, `>= 1`. Default 8. Reaching it
        before `t1` is a failure: a ball with $k_r < 1$ bounces infinitely often in finite
        time, so resting contact needs [`jaxparticles.SoftContact`][] or
        [`jaxparticles.HardContact`][].
    - `root_finder`: an `optimistix` root finder for the impact times; default
        `optimistix.Newton` with tolerances 1e-10 (float64) or 1e-5 (float32).

    With this model `simulate`'s default solver is `diffrax.Tsit5()` and its default controller
    `diffrax.PIDController` with `rtol = atol = 1e-8` in float64 and `1e-5` in float32 (a
    float32 state cannot be held to 1e-8). With [`jaxparticles.HardConstraint`][]s an
    impact also applies the constraints' impulses, solved with the impact's (a body of rods
    bounces as a rigid body, by Newton's impact law at its contact point).
    """

    max_impacts: int = eqx.field(default=8, static=True)
    root_finder: object = None

    def __check_init__(self):
        if not isinstance(self.max_impacts, int) or isinstance(self.max_impacts, bool) or self.max_impacts < 1:
            raise ValueError(f"ExactImpacts.max_impacts: expected an integer >= 1, got {self.max_impacts!r}")


def tolerance_for(dtype) -> float:
    """The default root-finding tolerance of the impact times in `dtype`."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5
