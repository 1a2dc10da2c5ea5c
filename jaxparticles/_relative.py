"""Any lineax solver with its tolerances relative to the right-hand side, in derivative solves too.

Iterative lineax solvers stop at `atol + rtol |b|`: `atol` is absolute. Scaling `b` before
`lineax.linear_solve` makes a solve's tolerances relative, but not those of the solves its
derivative rules make (one with the transposed operator per reverse pass, one with the operator
per tangent), whose right-hand sides are cotangents or tangents of any magnitude: against an
absolute `atol` far above them they stop at once with the answer 0, and the gradient is
silently lost. `Relative` scales every right-hand side it is given, those included.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx


def largest_entry(tree):
    """`max |a|` over every leaf of `tree`, or 1 where that is 0 (a zero right-hand side)."""
    scale = jnp.max(jnp.stack([jnp.max(jnp.abs(a)) for a in jax.tree.leaves(tree)]))
    return jnp.where(scale > 0, scale, 1.0)


class Relative(lx.AbstractLinearSolver):
    """`solver` applied to each right-hand side scaled to a largest entry of 1, its solution
    scaled back: the same solution, with `solver`'s tolerances relative to the right-hand side
    in every solve, the derivative rules' too (see `jaxparticles._relative`)."""

    solver: lx.AbstractLinearSolver

    def init(self, operator, options):
        return self.solver.init(operator, options)

    @eqx.filter_jit  # (a compiled-program boundary, as `ConjugateGradient.compute` is)
    def compute(self, state, vector, options):
        scale = largest_entry(vector)
        y, result, stats = self.solver.compute(state, jax.tree.map(lambda b: b / scale, vector), options)
        return jax.tree.map(lambda a: a * scale, y), result, stats

    def transpose(self, state, options):
        return self.solver.transpose(state, options)

    def conj(self, state, options):
        return self.solver.conj(state, options)

    def assume_full_rank(self):
        return self.solver.assume_full_rank()
