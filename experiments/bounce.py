"""A dropped ball under the three contact models, side by side.

A ball dropped from 1 m onto the ground with coefficient of restitution 0.7: soft contact (the
damping from `jp.damping_for_restitution`), Witkin's hard model (`contact=jp.HardContact()`)
and exact event-located impacts (`contact=jp.ExactImpacts()`). Prints the impact times, apex heights and
energy after each bounce beside the closed form, and saves one plot of height against time.

    python experiments/bounce.py
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxparticles as jp  # noqa: E402
from _plotting import save, subplots  # noqa: E402

G, H, KR, M = 9.81, 1.0, 0.7, 1.0


def touchdowns(ts, y, tol=1e-4):
    """Times at which the ball reaches the ground, on the saved grid: y falls below `tol` (the
    hard model's distance tolerance; 1e-4 m is 23 us of fall at impact speed)."""
    return ts[1:][(y[:-1] > tol) & (y[1:] <= tol)]


def apexes(ts, y, impacts, t1):
    """The highest point between consecutive impacts."""
    ends = np.append(impacts[1:], t1)
    return np.array([y[(ts > a) & (ts < b)].max() for a, b in zip(impacts, ends)])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--t1", type=float, default=2.0)
    ap.add_argument("--stiffness", type=float, default=1e5, help="soft contact stiffness, N/m")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "out")
    args = ap.parse_args()

    ts = jnp.linspace(0.0, args.t1, 20001)
    p = jp.Particles(jnp.array([[0.0, H]]), m=M)
    gravity = jp.Gravity(jnp.array([0.0, -G]))
    soft = jp.Plane(jnp.zeros(2), jnp.array([0.0, 1.0]), stiffness=args.stiffness,
                    damping=jp.damping_for_restitution(KR, args.stiffness, M), damping_width=0.0, restitution=KR)
    system = jp.System([gravity], colliders=[soft])
    runs = {
        "soft": jp.simulate(system, p, t1=args.t1, dt=1e-5, solver=jp.VelocityVerlet(), saveat=ts),
        "hard": jp.simulate(system, p, t1=args.t1, dt=1e-4, contact=jp.HardContact(), saveat=ts),
        "exact": jp.simulate(system, p, t1=args.t1, dt=1e-3, saveat=ts, contact=jp.ExactImpacts(max_impacts=8)),
    }
    v1 = np.sqrt(2 * G * H)
    n = 4
    closed_t = np.sqrt(2 * H / G) + np.concatenate([[0.0], np.cumsum(2 * KR ** np.arange(1, n) * v1 / G)])
    closed_apex = H * KR ** (2 * np.arange(1, n + 1))
    print(f"ball dropped from {H} m, restitution {KR}; closed form: impacts t_k, apex h k_r^(2k), energy m g apex")
    header = f"{'model':<8}" + "".join(f"{'t_' + str(k + 1):>10}" for k in range(n)) + "".join(f"{'apex_' + str(k + 1):>10}" for k in range(n))
    print(header)
    print(f"{'closed':<8}" + "".join(f"{t:>10.5f}" for t in closed_t) + "".join(f"{a:>10.5f}" for a in closed_apex))
    series = {}
    for name, traj in runs.items():
        t, y = np.asarray(ts), np.asarray(traj.x[:, 0, 1])
        impacts = np.asarray(traj.impacts)[:n] if name == "exact" else touchdowns(t, y)[:n]
        apex = apexes(t, y, impacts, args.t1)
        series[name] = y
        print(f"{name:<8}" + "".join(f"{v:>10.5f}" for v in impacts) + "".join(f"{v:>10.5f}" for v in apex))
    print("\nenergy after bounce k (J) = m g apex_k; closed form " + " ".join(f"{M * G * a:.4f}" for a in closed_apex))
    plot(np.asarray(ts), series, args.out)


def plot(ts, series, out):
    fig, ax = subplots(figsize=(9, 4))
    for (name, y), style in zip(series.items(), ["C0-", "C1--", "k:"]):
        ax.plot(ts, y, style, label=name, lw=1.2)
    ax.set(xlabel="t (s)", ylabel="height (m)", title=f"ball dropped from {H} m, restitution {KR}")
    ax.legend()
    save(fig, out, "bounce.png")


if __name__ == "__main__":
    main()
