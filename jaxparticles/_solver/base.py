"""Shared pieces of the partitioned (position, velocity) solvers."""

from typing import ClassVar

import diffrax
import jax.tree_util as jtu

from .._vector_field import VectorField, innermost_vector_field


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


def constraints_of(terms):
    """The hard constraints (a `ConstraintSet`) of the jaxparticles vector field of diffrax
    `terms`, or `None`: for a field without them, or for any other vector field (which has none)."""
    vf = innermost_vector_field(terms)
    return vf.constraints if isinstance(vf, VectorField) else None


def position_rate(terms, t, y, args):
    r"""$\dot x$ at `(t, y)`: the first part of the vector field of `terms` at `y = (x, v)`.

    A jaxparticles vector field's is the velocity, $\dot x = v$: it is read from `y` without
    evaluating the forces, which would otherwise be traced and differentiated with the step and
    only then removed by XLA as unused. Any other vector field is evaluated whole.
    """
    if isinstance(innermost_vector_field(terms), VectorField):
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
