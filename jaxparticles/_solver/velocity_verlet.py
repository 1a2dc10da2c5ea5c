import diffrax
import equinox.internal as eqxi
import jax

from .base import AbstractPartitionedSolver, axpy, position_rate


class VelocityVerlet(AbstractPartitionedSolver):
    r"""Velocity Verlet (kick–drift–kick leapfrog), second order with any forces.

    For $y = (x, v)$ with $\dot x = v$, $\dot v = a(x, v, t)$ and step $h$:

    $$\begin{aligned}
    v_{n+1/2} &= v_n + \tfrac h2 a_n, \qquad x_{n+1} = x_n + h\, v_{n+1/2},\\
    a_{n+1} &= a(x_{n+1},\, v_n + h a_n,\, t_{n+1}), \qquad v_{n+1} = v_{n+1/2} + \tfrac h2 a_{n+1}.
    \end{aligned}$$

    With position-only forces $a_{n+1}$ does not depend on its velocity argument and this is the
    classical symplectic velocity Verlet, time-reversible with a bounded energy error. Plain
    velocity Verlet evaluates a velocity-dependent force at $v_{n+1/2}$, which is first order;
    predicting the end velocity $v_n + h a_n$ (error $O(h^2)$, so $O(h^3)$ in the step) keeps
    the method second order with drag and damping. One force evaluation per step: $a_{n+1}$ is
    reused (first same as last) as $a_n$ of the next step; the difference from a fresh
    evaluation is $O(h^2)$ and keeps the order.
    """

    def order(self, terms):
        return 2

    def init(self, terms, t0, t1, y0, args):
        return terms.vf(t0, y0, args)[1]

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        h = terms.contr(t0, t1)
        x0, v0 = y0
        if made_jump is False:
            a0 = solver_state
        else:  # after a jump in the vector field the stored acceleration is stale
            a0 = jax.lax.cond(
                eqxi.unvmap_any(made_jump), lambda: terms.vf(t0, y0, args)[1], lambda: solver_state
            )
        v_half = axpy(0.5 * h, a0, v0)
        dx = position_rate(terms, t0 + 0.5 * h, (x0, v_half), args)  # = v_half for particles
        x1 = axpy(h, dx, x0)
        _, a1 = terms.vf(t1, (x1, axpy(h, a0, v0)), args)
        v1 = axpy(0.5 * h, a1, v_half)
        y1 = (x1, v1)
        return y1, None, dict(y0=y0, y1=y1), a1, diffrax.RESULTS.successful


VelocityVerlet.__init__.__doc__ = """**Arguments:** None"""
