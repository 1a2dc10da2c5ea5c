"""Shared pieces of the partitioned (position, velocity) solvers."""

from typing import ClassVar

import diffrax
import jax.tree_util as jtu


# Solvers that only evaluate the vector field, never its Jacobian (a whitelist: implicit and
# any future Jacobian-using solvers must see a vector field that supports `jax.jvp`), besides
# the partitioned solvers that say they are explicit.
_EXPLICIT_SOLVERS = (diffrax.AbstractERK, diffrax.Euler, diffrax.SemiImplicitEuler, diffrax.ReversibleHeun)


def is_explicit(solver) -> bool:
    """Whether `solver` only evaluates the vector field (never differentiates it), so that the
    forces may carry reverse-only rules."""
    if isinstance(solver, AbstractPartitionedSolver):
        return not solver.implicit
    return isinstance(solver, _EXPLICIT_SOLVERS)


def vector_field_of(terms, solver):
    """The jaxparticles `VectorField` inside diffrax `terms`, for a solver that needs more than
    its values (a linearisation, the hard constraints); `solver` names itself in the error."""
    from .._system import System, VectorField

    term = terms
    while hasattr(term, "term"):  # diffrax's wrappers (WrapTerm, ...) hold the user's term
        term = term.term
    vf = getattr(term, "vector_field", None)
    if isinstance(vf, VectorField):
        return vf
    if isinstance(getattr(vf, "__self__", None), System):  # diffrax.ODETerm(system.vector_field)
        return vf.__self__.prepare(solver)
    raise ValueError(
        f"{type(solver).__name__}: needs a jaxparticles vector field, got a term whose vector field is "
        f"{type(vf).__name__}; use jaxparticles.simulate, or diffrax.ODETerm(system.prepare(solver))")


class AbstractPartitionedSolver(diffrax.AbstractSolver):
    r"""A fixed-step solver for a state split as `y = (x, v)`, with one `diffrax.ODETerm` whose
    vector field returns `(dx/dt, dv/dt)`; unlike `diffrax.SemiImplicitEuler`, the velocity
    update sees the velocity, so drag, damping and friction are integrated correctly.

    Errors are not estimated, so these solvers take `diffrax.ConstantStepSize` (or `StepTo`).
    Dense output is linear between steps.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation
    # Whether a step differentiates the vector field (`jax.jvp`): then the forces must not carry
    # their reverse-only rules (see `jaxparticles.System.prepare`).
    implicit: ClassVar[bool] = False

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def axpy(a, x, y):
    """`y + a * x` over matching pytrees."""
    return jtu.tree_map(lambda xi, yi: yi + a * xi, x, y)
