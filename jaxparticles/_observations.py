"""Observed motion, and the loss of a simulation against it (one trajectory or a batch)."""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._particles import Particles
from ._simulate import simulate
from ._system import System
from ._validation import as_float, concrete


class Observations(eqx.Module):
    r"""Observed positions (and optionally velocities) of particles at known times.

    **Arguments:**

    - `ts`: observation times (s), shape `(T,)`, strictly increasing, after the start `t0`.
    - `x`: observed positions (m), shape `(T, N, d)`, or `(B, T, N, d)` for `B` trajectories
        observed at the same times (a batch: [`jaxparticles.trajectory_loss`][] then takes the
        mean over them with `jax.vmap`).
    - `v`: observed velocities (m/s), the shape of `x`, or `None` (default: positions only).
    - `mask`: which particles are observed, a boolean `(N,)` (default: all). Unobserved
        particles are simulated but do not enter the loss.
    """

    ts: Float[Array, " T"]
    x: Float[Array, "*B T N d"]
    v: Float[Array, "*B T N d"] | None
    mask: Bool[Array, " N"] | None

    def __init__(self, ts, x, v=None, mask=None):
        ts = as_float(ts, "Observations.ts")
        if ts.ndim != 1 or ts.shape[0] == 0:
            raise ValueError(f"Observations.ts: expected shape (T,) with T >= 1, got shape {ts.shape}")
        raw = concrete(ts)
        if raw is not None and ts.shape[0] > 1 and not np.all(np.diff(np.asarray(raw, float)) > 0):
            raise ValueError("Observations.ts: times must be strictly increasing")
        x = as_float(x, "Observations.x")
        if x.ndim not in (3, 4) or x.shape[-3] != ts.shape[0] or not 1 <= x.shape[-1] <= 3:
            raise ValueError(
                f"Observations.x: expected shape (T, N, d) or (B, T, N, d) with T = len(ts) = "
                f"{ts.shape[0]} and d in 1..3, got shape {x.shape}"
            )
        if v is not None:
            v = as_float(v, "Observations.v")
            if v.shape != x.shape:
                raise ValueError(f"Observations.v: expected shape {x.shape} like x, got shape {v.shape}")
        if mask is not None:
            raw_mask = concrete(mask)
            mask = np.asarray(raw_mask) if raw_mask is not None else jnp.asarray(mask)
            if mask.shape != (x.shape[-2],) or mask.dtype != bool:
                raise ValueError(f"Observations.mask: expected a boolean array of shape ({x.shape[-2]},), got {mask.dtype} of shape {mask.shape}")
            if raw_mask is not None and not mask.any():
                raise ValueError("Observations.mask: no particle is observed")
        self.ts, self.x, self.v, self.mask = ts, x, v, mask

    @property
    def batched(self) -> bool:
        """Whether `x` holds a batch of trajectories `(B, T, N, d)`."""
        return self.x.ndim == 4


def squared_error(predicted: Float[Array, "T N d"], observed: Float[Array, "T N d"], mask=None):
    r"""Mean squared distance $\frac{1}{T N_\text{obs}} \sum_{t, i \in \text{obs}} |x_{ti} - y_{ti}|^2$
    (m²) between predicted and observed positions (or velocities, (m/s)²), over the particles
    with `mask` `(N,)` true (default: all)."""
    err = jnp.sum((predicted - observed) ** 2, axis=-1)  # (T, N)
    if mask is None:
        return jnp.mean(err)
    w = jnp.asarray(mask, err.dtype)
    return jnp.sum(err * w) / (err.shape[0] * jnp.sum(w))


def trajectory_loss(
    observed: Observations,
    particles: Particles | Sequence[Particles] | None = None,
    *,
    velocity_weight=1.0,
    scale=1.0,
    **simulate_kwargs,
) -> Callable:
    r"""The loss of a model against observations, as a function `model -> scalar` for
    [`jaxparticles.fit`][] (or `jax.grad`).

    For one trajectory the loss is

    $$L = \Big[\mathrm{SE}(x, x_\text{obs}) + w_v\, \mathrm{SE}(v, v_\text{obs})\Big] / \text{scale}$$

    with $\mathrm{SE}$ the masked [`jaxparticles.squared_error`][] over the observation times
    and $w_v$ = `velocity_weight` (s²; the velocity term only when `observed.v` is given). For a
    batch it is the mean of the per-trajectory losses, evaluated with `jax.vmap`.

    **Arguments:**

    - `observed`: the [`jaxparticles.Observations`][].
    - `particles`: the initial state. `Particles` for one trajectory; a sequence of `B` of
        them (same particle count, masses broadcast per trajectory, same pins) for a batch. With
        `None` the model is a pair `(system, particles)`, so masses or the initial state can be
        trained too (one trajectory only).
    - `velocity_weight`: $w_v$ (s²), `>= 0`. Default 1.
    - `scale`: divides the loss (e.g. the mean squared observed position, for a loss of order 1).
    - `**simulate_kwargs`: passed to [`jaxparticles.simulate`][] (`dt`, `solver`, `adjoint`,
        `t0`, ...); `t1` defaults to the last observation time, `saveat` is the observation times.

    A solve that fails (a step too large for a stiffness the optimiser tried, a step budget
    spent) gives a NaN loss instead of raising, so a line search (`optax.lbfgs`'s zoom) backs
    off from it; `jp.simulate(..., throw=True)` on the fitted model still reports why.
    """
    if not isinstance(observed, Observations):
        raise ValueError(f"trajectory_loss: observed must be jaxparticles.Observations, got {type(observed).__name__}")
    for name in ("saveat", "throw"):
        if name in simulate_kwargs:
            raise ValueError(f"trajectory_loss: {name}= is set by the loss (saveat=observed.ts, throw=False)")
    w_v = as_float(velocity_weight, "trajectory_loss: velocity_weight", sign="nonnegative")
    scale = as_float(scale, "trajectory_loss: scale", sign="positive")
    ts = observed.ts
    t1 = simulate_kwargs.pop("t1", ts[-1])

    def one(system, p, x_obs, v_obs):
        traj = simulate(system, p, t1=t1, saveat=ts, throw=False, **simulate_kwargs)
        loss = squared_error(traj.x, x_obs, observed.mask)
        if v_obs is not None:
            loss = loss + w_v * squared_error(traj.v, v_obs, observed.mask)
        ok = traj.succeeded & jnp.isfinite(loss)
        return jnp.where(ok, loss, jnp.nan) / scale

    if not observed.batched:
        if particles is None:
            return lambda model: one(*_split(model), observed.x, observed.v)
        if not isinstance(particles, Particles):
            raise ValueError("trajectory_loss: for one observed trajectory pass one Particles (or None to train it)")
        _check_particles(particles, observed.x.shape[-2:], "particles")
        return lambda system: one(system, particles, observed.x, observed.v)

    if isinstance(particles, Particles) or particles is None:
        raise ValueError(
            f"trajectory_loss: observed holds a batch of {observed.x.shape[0]} trajectories; pass "
            "a sequence of as many initial Particles"
        )
    particles = list(particles)
    if len(particles) != observed.x.shape[0]:
        raise ValueError(f"trajectory_loss: {len(particles)} initial Particles for {observed.x.shape[0]} observed trajectories")
    template = particles[0]
    for k, p in enumerate(particles):
        _check_particles(p, observed.x.shape[-2:], f"particles[{k}]")
        if not np.array_equal(np.asarray(p.pinned), np.asarray(template.pinned)):
            raise ValueError(f"trajectory_loss: particles[{k}] pins other particles than particles[0]; a batch shares its pins")
    x0 = jnp.stack([p.x for p in particles])
    v0 = jnp.stack([p.v for p in particles])
    m0 = jnp.stack([p.m for p in particles])

    def batched(system):
        def per(x, v, m, x_obs, v_obs):
            p = eqx.tree_at(lambda q: (q.x, q.v, q.m), template, (x, v, m))
            return one(system, p, x_obs, v_obs)

        v_axis = None if observed.v is None else 0
        return jnp.mean(jax.vmap(per, in_axes=(0, 0, 0, 0, v_axis))(x0, v0, m0, observed.x, observed.v))

    return batched


def _split(model):
    if not (isinstance(model, tuple) and len(model) == 2 and isinstance(model[0], System) and isinstance(model[1], Particles)):
        raise ValueError("trajectory_loss: with particles=None the model must be a pair (system, particles)")
    return model


def _check_particles(p, shape, name):
    if not isinstance(p, Particles):
        raise ValueError(f"trajectory_loss: {name} must be jaxparticles.Particles, got {type(p).__name__}")
    if p.x.shape != tuple(shape):
        raise ValueError(f"trajectory_loss: {name} has positions of shape {p.x.shape}, the observations {tuple(shape)}")
