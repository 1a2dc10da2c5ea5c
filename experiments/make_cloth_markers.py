"""Make the example marker file `jaxparticles/data/cloth_markers.csv`.

A 4 x 4 cloth (0.3 m square, 0.1 kg, springs of 50 N/m and 0.05 N·s/m), hung from its two top
corners at rest length and released, is simulated by a reference solve (Tsit5, relative and
absolute tolerance 1e-10, float64), not by the solver a fit takes. Six of its particles carry
markers, "tracked" at 30 frames per second for one second: positions in millimetres, with 1 mm
Gaussian noise, and samples lost as a camera loses them (one marker hidden for six frames,
another for three, and four single dropouts).

    python experiments/make_cloth_markers.py           # rewrites the file (bit for bit the same)
"""

import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import diffrax
import jax.numpy as jnp
import numpy as np

import jaxparticles as jp

OUT = pathlib.Path(__file__).resolve().parent.parent / "jaxparticles" / "data" / "cloth_markers.csv"
TRUE = {"stiffness": 50.0, "damping": 0.05}
MARKERS = {"c05": 5, "c06": 6, "c12": 12, "c13": 13, "c14": 14, "c15": 15}


def main():
    p, system = jp.scenes.cloth(nx=4, ny=4, size=0.3, mass=0.1, **TRUE)
    ts = jnp.arange(1, 31) / 30.0
    traj = jp.simulate(system, p, t1=1.0, solver=diffrax.Tsit5(), saveat=ts, max_steps=100_000,
                       stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-10), dt=1e-4)
    rng = np.random.default_rng(0)
    names = list(MARKERS)
    x = np.asarray(traj.x)[:, list(MARKERS.values())] + rng.normal(0.0, 1e-3, (len(ts), len(names), 3))
    lost = np.zeros(x.shape[:2], bool)
    lost[10:16, names.index("c13")] = True  # hidden for six frames
    lost[20:23, names.index("c06")] = True
    for frame, marker in zip(rng.integers(0, len(ts), 4), rng.integers(0, len(names), 4)):
        lost[frame, marker] = True
    lines = ["# A 4 x 4 cloth released from rest, hung from its top corners (particles 0 and 3).",
             "# Made by experiments/make_cloth_markers.py. Positions in mm, times in s; empty: lost.",
             ",".join(["t"] + [f"{n}_{a}" for n in names for a in "xyz"])]
    for k, t in enumerate(np.asarray(ts)):
        cells = [f"{t:.6f}"]
        for m in range(len(names)):
            cells += [""] * 3 if lost[k, m] else [f"{1e3 * c:.3f}" for c in x[k, m]]
        lines.append(",".join(cells))
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}: {len(ts)} frames, {len(names)} markers, {int(lost.sum())} samples lost")


if __name__ == "__main__":
    main()
