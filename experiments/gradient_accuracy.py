"""Accuracy and cost of every adjoint against central finite differences, in float64.

One problem: a rope of 6 particles (stiffness, damping, drag) released under gravity, observed
at 20 times over 1 s; the loss is the squared distance of the observed positions from those of
a reference rope. Its gradient with respect to (stiffness, damping, drag) is taken with each
diffrax adjoint (reverse mode: RecursiveCheckpoint, Direct, Backsolve; forward mode:
`jax.jacfwd` with ForwardMode) and compared with central differences of the same solve
(relative step 1e-4, Richardson-extrapolated). Prints the largest relative error over the three entries and the time
of one gradient (after compilation); and the largest relative difference from the forward-mode
gradient of the same solve (exact for the discrete solve, so this column shows an adjoint's own
error below the finite differences' ~1e-9-1e-8).

Discretise-then-differentiate adjoints (RecursiveCheckpoint, Direct, ForwardMode) give the
exact gradient of the discrete solve, so they agree with finite differences to round-off.
BacksolveAdjoint solves the continuous adjoint equation backwards: its error is that of the
backward solve (set by dt, or by the tolerances with an adaptive controller).

    python experiments/gradient_accuracy.py
"""


import diffrax
import equinox as eqx
import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxparticles as jp  # noqa: E402
from _timing import best_time  # noqa: E402

TS = jnp.linspace(0.05, 1.0, 20)
WHERE = lambda s: (s.forces[1].stiffness, s.forces[1].damping, s.forces[2].k)


def make_loss(**kw):
    p, system = jp.scenes.rope(n=6, stiffness=300.0, damping=0.5, drag=0.2)
    p = jp.Particles(p.x, p.v.at[-1, 1].set(1.5), p.m, p.pinned)
    target = jp.simulate(eqx.tree_at(WHERE, system, (250.0, 0.6, 0.1)), p, t1=1.0, dt=1e-3, saveat=TS).x

    def loss(theta):
        s = eqx.tree_at(WHERE, system, tuple(theta))
        return jp.squared_error(jp.simulate(s, p, t1=1.0, saveat=TS, **kw).x, target)

    return loss


def central(f, theta, rel=1e-4):
    """Central differences with relative step `rel`, Richardson-extrapolated from steps h and
    h/2: truncation error O(h^4) instead of O(h^2), so a step large enough to keep round-off
    small (about 1e-16 / h relative) is still accurate."""

    def d(h):
        g = np.zeros(len(theta))
        for i in range(len(theta)):
            e = np.zeros(len(theta))
            e[i] = h * float(theta[i])
            g[i] = (float(f(theta + e)) - float(f(theta - e))) / (2 * e[i])
        return g

    return (4 * d(rel / 2) - d(rel)) / 3


def main():
    theta = jnp.array([300.0, 0.5, 0.2])
    tsit = diffrax.Tsit5()
    pid = dict(solver=tsit, stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12), dt=1e-3)
    cases = [
        ("SymplecticEuler, dt=1e-3", dict(dt=1e-3), [
            ("RecursiveCheckpointAdjoint", diffrax.RecursiveCheckpointAdjoint(), "rev"),
            ("DirectAdjoint", diffrax.DirectAdjoint(), "rev"),
            ("ForwardMode (jacfwd)", diffrax.ForwardMode(), "fwd"),
        ]),
        ("Tsit5, dt=1e-3", dict(solver=tsit, dt=1e-3), [
            ("RecursiveCheckpointAdjoint", diffrax.RecursiveCheckpointAdjoint(), "rev"),
            ("DirectAdjoint", diffrax.DirectAdjoint(), "rev"),
            ("BacksolveAdjoint (Tsit5, same steps)", diffrax.BacksolveAdjoint(solver=tsit), "rev"),
            ("ForwardMode (jacfwd)", diffrax.ForwardMode(), "fwd"),
        ]),
        ("Tsit5, PID rtol=1e-6", dict(pid, stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8)), [
            ("RecursiveCheckpointAdjoint", diffrax.RecursiveCheckpointAdjoint(), "rev"),
            ("BacksolveAdjoint (PID rtol=1e-6)", diffrax.BacksolveAdjoint(solver=tsit, stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8)), "rev"),
        ]),
        ("Tsit5, PID rtol=1e-10", pid, [
            ("RecursiveCheckpointAdjoint", diffrax.RecursiveCheckpointAdjoint(), "rev"),
            ("BacksolveAdjoint (PID rtol=1e-10)", diffrax.BacksolveAdjoint(solver=tsit, stepsize_controller=pid["stepsize_controller"]), "rev"),
            ("ForwardMode (jacfwd)", diffrax.ForwardMode(), "fwd"),
        ]),
    ]
    print("float64; rope of 6 particles; gradient of the loss w.r.t. (stiffness, damping, drag)\n")
    print(f"{'forward solve':<26}{'adjoint':<40}{'vs FD':>12}{'vs jacfwd':>14}{'time (ms)':>11}")
    for label, kw, adjoints in cases:
        fd = central(jax.jit(make_loss(**kw)), theta)
        exact = np.asarray(jax.jit(jax.jacfwd(make_loss(adjoint=diffrax.ForwardMode(), **kw)))(theta))
        for name, adjoint, mode in adjoints:
            loss = make_loss(adjoint=adjoint, **kw)
            grad = jax.jit(jax.grad(loss) if mode == "rev" else jax.jacfwd(loss))
            g = np.asarray(grad(theta))
            err = np.max(np.abs(g - fd) / np.abs(fd))
            diff = np.max(np.abs(g - exact) / np.abs(exact))
            print(f"{label:<26}{name:<40}{err:>12.2e}{diff:>14.2e}{best_time(grad, theta) * 1e3:>11.2f}", flush=True)
        print()


if __name__ == "__main__":
    main()
