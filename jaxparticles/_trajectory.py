import diffrax
import equinox as eqx
from jaxtyping import Array, Float, Int


class Trajectory(eqx.Module):
    """The saved states of a simulation.

    **Fields:**

    - `ts`: save times (s), shape `(T,)`.
    - `x`: positions (m), shape `(T, N, d)`.
    - `v`: velocities (m/s), shape `(T, N, d)`.
    - `result`: a `diffrax.RESULTS`: `successful`, or why the solve stopped (only seen with
        `simulate(..., throw=False)`; otherwise a failure raises).
    - `num_steps`: number of solver steps taken (accepted and rejected), a scalar; for
        `simulate_exact`, the number of impacts.
    - `impacts`: impact times `(K,)` from [`jaxparticles.simulate_exact`][] (`inf` where unused);
        `None` otherwise.

    `traj.x[-1]` is the state at the last save time (`t1` by default).
    """

    ts: Float[Array, " T"]
    x: Float[Array, "T N d"]
    v: Float[Array, "T N d"]
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]
    impacts: Float[Array, " K"] | None = None
