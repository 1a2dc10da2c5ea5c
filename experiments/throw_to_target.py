"""Throw a ball so that it bounces once off the ground and lands on a target: gradient descent
through the contact, for the soft and the exact contact models.

The ball starts 1 m up; the unknown is its launch velocity (vx, vy). The loss is the squared
distance between the ball at time T and the target on the ground, so a solution touches down
once before T and lands on the target at T (soft contact: is in its landing contact at T).
L-BFGS (optax) runs until the miss is under 1 mm. Prints iterations, the launch velocity, the
miss, and the times of the fitted throw's first two touchdowns (the bounce, then the landing:
the soft ball enters its landing contact a little before T and sinks to the target at T).

    python experiments/throw_to_target.py [--target 4.0] [--T 2.0]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import jaxparticles as jp  # noqa: E402

G, KR, M, K = 9.81, 0.8, 1.0, 1e4


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # T = 1.3 s leaves time for exactly one bounce before the landing, so the solution is unique.
    ap.add_argument("--target", type=float, default=2.6, help="target distance along the ground, m")
    ap.add_argument("--T", type=float, default=1.3, help="landing time, s")
    ap.add_argument("--iterations", type=int, default=60)
    args = ap.parse_args()
    target = jnp.array([args.target, 0.0])
    # Soft contact resolved in time: the damping switches on over 1 cm of depth (of ~4 cm at
    # these speeds), crossed in ~20 steps, so the discrete map is smooth enough for its gradient.
    plane = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=K,
                     damping=jp.damping_for_restitution(KR, K, M), damping_width=1e-2, restitution=KR)
    system = jp.System([jp.Gravity(jnp.array([0.0, -G]))], colliders=[plane])
    ts = jnp.linspace(0.0, args.T, 401)

    def trajectory(model, v0, t1=args.T):
        p = jp.Particles(jnp.array([[0.0, 1.0]]), v0[None], m=M)
        saveat = ts * (t1 / args.T)
        if model == "soft":
            return jp.simulate(system, p, t1=t1, dt=1e-4, solver=jp.VelocityVerlet(), saveat=saveat)
        return jp.simulate_exact(system, p, t1=t1, dt=1e-3, saveat=saveat, max_impacts=4, throw=False)

    print(f"target {args.target} m along the ground at T = {args.T} s, restitution {KR}, start (0, 1) m, initial guess v = (1, 2) m/s")
    print(f"{'model':<7}{'iterations':>11}{'vx':>10}{'vy':>10}{'miss (m)':>11}{'bounce (s)':>11}{'landing':>11}")
    for model in ("soft", "exact"):
        loss = jax.jit(lambda v0: jnp.sum((trajectory(model, v0).x[-1, 0] - target) ** 2))
        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(loss)

        @jax.jit
        def step(v0, state):
            value, grad = value_and_grad(v0, state=state)
            updates, state = opt.update(grad, state, v0, value=value, grad=grad, value_fn=loss)
            return optax.apply_updates(v0, updates), state

        v0 = jnp.array([1.0, 2.0])
        state = opt.init(v0)
        for it in range(1, args.iterations + 1):
            v0, state = step(v0, state)
            miss = float(jnp.sqrt(loss(v0)))
            if miss < 1e-3:
                break
        # Touchdowns of the fitted throw, simulated a little past T: the bounce, then the landing.
        traj = trajectory(model, v0, args.T + 0.1)
        if model == "exact":
            touch = np.asarray(traj.impacts)
        else:
            y = np.asarray(traj.x[:, 0, 1])
            touch = np.asarray(ts * (args.T + 0.1) / args.T)[1:][(y[:-1] > 0) & (y[1:] <= 0)]
        touch = np.append(touch[np.isfinite(touch)], [np.nan, np.nan])[:2]
        print(f"{model:<7}{it:>11}{float(v0[0]):>10.4f}{float(v0[1]):>10.4f}{miss:>11.2e}{touch[0]:>11.3f}{touch[1]:>11.3f}")


if __name__ == "__main__":
    main()
