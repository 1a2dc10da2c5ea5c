"""A solver wrapper that projects each step back onto the hard constraints."""

import diffrax
import equinox as eqx

from .._constraints import inverse_masses
from .._vector_field import field_of
from .base import AbstractPartitionedSolver, evaluates_only


class ProjectedSolver(AbstractPartitionedSolver):
    r"""Any fixed-step solver, with each step's end state projected back onto the system's hard
    constraints ([`jaxparticles.HardConstraint`][]): positions onto $C = 0$, then velocities
    onto $\dot C = 0$, along the mass-weighted normal $W J^\top$ (pinned particles stay put).

    The multipliers hold $\ddot C = -k_s C - k_d \dot C$ exactly, but a solver's truncation
    error still lets $C$ drift by its local error each step (first order for symplectic Euler);
    the projection removes it, so long runs stay on the constraints to the projection's
    precision. Gradients flow through the projection (its steps are unrolled).

    **Arguments:**

    - `solver`: the solver to wrap (e.g. `jp.SymplecticEuler()`, `jp.VelocityVerlet()`,
        `diffrax.Tsit5()` with fixed steps).
    - `iterations`: Gauss–Newton steps of the position projection, default 2 (each squares the
        relative error of the previous one from a step's small drift).

    Dense output is linear between the projected step ends.
    """

    solver: diffrax.AbstractSolver
    iterations: int = eqx.field(static=True, default=2)

    def __check_init__(self):
        if not isinstance(self.solver, diffrax.AbstractSolver):
            raise ValueError(f"ProjectedSolver.solver: expected a diffrax solver, got {type(self.solver).__name__}")
        if not isinstance(self.iterations, int) or isinstance(self.iterations, bool) or self.iterations < 1:
            raise ValueError(f"ProjectedSolver.iterations: expected a positive integer, got {self.iterations!r}")

    @property
    def differentiates_field(self) -> bool:
        return not evaluates_only(self.solver)

    @property
    def implicit(self) -> bool:
        return getattr(self.solver, "implicit", False)

    @property
    def term_structure(self):
        return self.solver.term_structure

    def order(self, terms):
        return self.solver.order(terms)

    def init(self, terms, t0, t1, y0, args):
        return self.solver.init(terms, t0, t1, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        y1, error, _, solver_state, result = self.solver.step(terms, t0, t1, y0, args, solver_state, made_jump)
        constraints = field_of(terms, self).constraints
        if constraints is not None:
            x1, v1 = y1
            m, free = args
            y1 = constraints.project(x1, v1, inverse_masses(m, free, x1.dtype), self.iterations)
        return y1, error, dict(y0=y0, y1=y1), solver_state, result

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)
