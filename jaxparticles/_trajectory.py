import diffrax
import equinox as eqx
from jaxtyping import Array, Bool, Float, Int

from . import _failure


class Trajectory(eqx.Module):
    """The saved states of a simulation.

    **Fields:**

    - `ts`: save times (s), shape `(T,)`.
    - `x`: positions (m), shape `(T, N, d)`.
    - `v`: velocities (m/s), shape `(T, N, d)`.
    - `result`: a `diffrax.RESULTS`: `successful`, or why the solve failed (only seen with
        `simulate(..., throw=False)`; otherwise a failure raises): diffrax's own codes, plus
        `nonfinite` for a state that became NaN or inf and `max_steps_reached` for more impacts
        than [`jaxparticles.ExactImpacts`][]'s `max_impacts`.
    - `num_steps`: number of solver steps taken (accepted and rejected), a scalar, summed over
        every segment of a solve.
    - `impacts`: impact times `(K,)` with [`jaxparticles.ExactImpacts`][] (`inf` where unused);
        `None` otherwise.
    - `lost_pairs`: a boolean scalar, true when a neighbour list overflowed or went stale, so
        contact pairs may have been missed (with `throw=True` that raises).

    `traj.succeeded` is true when neither happened; `traj.message` says what a failure means
    and what to change.

    `traj.x[-1]` is the state at the last save time (`t1` by default).
    """

    ts: Float[Array, " T"]
    x: Float[Array, "T N d"]
    v: Float[Array, "T N d"]
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]
    impacts: Float[Array, " K"] | None = None
    lost_pairs: Bool[Array, ""] | None = None
    # The system's multi-particle energies whose Hessians an implicit step takes as they are
    # (named in `message` for a conjugate-gradient breakdown).
    indefinite_energies: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def succeeded(self) -> Bool[Array, ""]:
        """Whether the solve succeeded: `result` is `successful` and no contact pair was lost."""
        ok = self.result == diffrax.RESULTS.successful
        return ok if self.lost_pairs is None else ok & ~self.lost_pairs

    @property
    def message(self) -> str:
        """What a failed solve's `result` and `lost_pairs` mean and what to change, the text
        `simulate(..., throw=True)` raises; `""` for a solve that succeeded. Needs concrete
        values (outside `jit`)."""
        text = _failure.message(self.result, indefinite=self.indefinite_energies)
        if not text and self.lost_pairs is not None and bool(self.lost_pairs):
            return _failure.LOST_PAIRS
        return text
