"""Shared pieces of the partitioned (position, velocity) solvers."""

from typing import ClassVar

import diffrax
import jax.tree_util as jtu


# Solvers that only evaluate the vector field, never its Jacobian (a whitelist: implicit and
# any future Jacobian-using solvers must see a vector field that supports `jax.jvp`), besides
# the partitioned solvers that say they do not differentiate it.
_EXPLICIT_SOLVERS = (diffrax.AbstractERK, diffrax.Euler, diffrax.SemiImplicitEuler, diffrax.ReversibleHeun)


def evaluates_only(solver) -> bool:
    """Whether `solver` only evaluates the vector field's forces and linearisation (never
    differentiates them in forward mode: `jax.jvp`), so that they may carry reverse-only rules."""
    if isinstance(solver, AbstractPartitionedSolver):
        return not solver.differentiates_field
    return isinstance(solver, _EXPLICIT_SOLVERS)


def _innermost_vector_field(terms):
    """The vector field of the term inside diffrax's wrappers (`WrapTerm`, ...), or None."""
    term = terms
    while hasattr(term, "term"):  # diffrax's wrappers hold the user's term
        term = term.term
    return getattr(term, "vector_field", None)


def _is_jaxparticles_field(vf) -> bool:
    from .._system import System, VectorField

    return isinstance(vf, VectorField) or isinstance(getattr(vf, "__self__", None), System)


def vector_field_of(terms, solver):
    """The jaxparticles `VectorField` inside diffrax `terms`, for a solver that needs more than
    its values (a linearisation, the hard constraints); `solver` names itself in the error."""
    from .._system import VectorField

    vf = _innermost_vector_field(terms)
    if isinstance(vf, VectorField):
        return vf
    if _is_jaxparticles_field(vf):  # diffrax.ODETerm(system.vector_field)
        return vf.__self__.prepare(solver)
    raise ValueError(
        f"{type(solver).__name__}: needs a jaxparticles vector field, got a term whose vector field is "
        f"{type(vf).__name__}; use jaxparticles.simulate, or diffrax.ODETerm(system.prepare(solver))")


def hard_constraints_of(terms, solver):
    """`(constraints, constraint_solver)` of the jaxparticles vector field inside diffrax
    `terms`, or `(None, None)` for any other vector field (which has none)."""
    if not _is_jaxparticles_field(_innermost_vector_field(terms)):
        return None, None
    field = vector_field_of(terms, solver)
    return field.constraints, field.constraint_solver


def position_rate(terms, t, y, args):
    r"""$\dot x$ at `(t, y)`: the first part of the vector field of `terms` at `y = (x, v)`.

    A jaxparticles vector field's is the velocity, $\dot x = v$: it is read from `y` without
    evaluating the forces, which would otherwise be traced and differentiated with the step and
    only then removed by XLA as unused. Any other vector field is evaluated whole.
    """
    if _is_jaxparticles_field(_innermost_vector_field(terms)):
        return y[1]
    return terms.vf(t, y, args)[0]


class AbstractPartitionedSolver(diffrax.AbstractSolver):
    r"""A fixed-step solver for a state split as `y = (x, v)`, with one `diffrax.ODETerm` whose
    vector field returns `(dx/dt, dv/dt)`; unlike `diffrax.SemiImplicitEuler`, the velocity
    update sees the velocity, so drag, damping and friction are integrated correctly.

    Errors are not estimated, so these solvers take `diffrax.ConstantStepSize` (or `StepTo`).
    Dense output is linear between steps.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation
    # Whether a step differentiates the vector field's forces or linearisation (`jax.jvp`): then
    # they must not carry their reverse-only rules (see `jaxparticles.System.prepare`).
    differentiates_field: ClassVar[bool] = False
    # Whether the steps are implicit: stable at any step size.
    implicit: ClassVar[bool] = False

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def axpy(a, x, y):
    """`y + a * x` over matching pytrees."""
    return jtu.tree_map(lambda xi, yi: yi + a * xi, x, y)
