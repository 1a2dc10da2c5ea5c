"""Shared pieces of the partitioned (position, velocity) solvers."""

from typing import ClassVar

import diffrax
import jax.tree_util as jtu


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
