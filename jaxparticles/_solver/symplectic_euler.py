from .base import AbstractPartitionedSolver, axpy, position_rate
import diffrax


class SymplecticEuler(AbstractPartitionedSolver):
    r"""Symplectic (semi-implicit) Euler that accepts velocity-dependent forces.

    For $y = (x, v)$ with $\dot x = v$, $\dot v = a(x, v, t)$:

    $$v_{n+1} = v_n + h\, a(x_n, v_n, t_n), \qquad x_{n+1} = x_n + h\, v_{n+1}.$$

    For forces that depend on position only this is the symplectic Euler method (bounded
    energy error, no drift); with drag or damping it stays first order and sees the velocity,
    where `diffrax.SemiImplicitEuler` would drop it. Order 1, one force evaluation a step.

    Works on any partitioned `y = (q, p)`: the position update uses the vector field's first
    component at `(q_n, p_{n+1})`.
    """

    def order(self, terms):
        return 1

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = terms.contr(t0, t1)
        x0, v0 = y0
        _, a0 = terms.vf(t0, y0, args)
        v1 = axpy(h, a0, v0)
        dx = position_rate(terms, t1, (x0, v1), args)  # = v1 for particles
        x1 = axpy(h, dx, x0)
        y1 = (x1, v1)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful


SymplecticEuler.__init__.__doc__ = """**Arguments:** None"""
