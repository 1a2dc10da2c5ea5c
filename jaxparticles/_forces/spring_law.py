"""The damped spring, written once: its energy and its dissipation as functions of one
separation, used by every spring-like force (`Springs`, `GridSprings`, `SoftSpheres`,
`MouseSpring`)."""

import jax.numpy as jnp

from .._numerics import safe_norm, safe_unit


def spring_energy(stiffness, l, rest_length, axis=-1):
    r"""$\tfrac{k_s}{2}(|l| - r)^2$ (J) for separations `l` (m) along `axis`."""
    return 0.5 * stiffness * (safe_norm(l, axis=axis) - rest_length) ** 2


def spring_dissipation(damping, l, l_dot, axis=-1):
    r"""The damped spring's Rayleigh dissipation $\tfrac{k_d}{2}(\dot l\cdot\hat l)^2$ (W/2), with
    $\hat l = l/|l|$ (0 at $l = 0$): its negative gradient in $\dot l$ is Witkin's damping
    force $-k_d(\dot l\cdot\hat l)\hat l$, along the spring only."""
    return 0.5 * damping * jnp.sum(l_dot * safe_unit(l, axis=axis), axis=axis) ** 2
