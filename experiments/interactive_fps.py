"""Frame rate of the interactive window's scenes, headless (Agg), with a drag in progress.

Each frame is what the window does: one compiled step of 1/30 s of simulation (mouse spring
and gravity switch as dynamic inputs), then the moving artists blitted over the static
background. A particle is grabbed and the pointer moved every frame, so the timing includes
dragging. A real window adds the GUI toolkit's painting on top.

    python experiments/interactive_fps.py
    python experiments/interactive_fps.py --frames 300
    python experiments/interactive_fps.py --window cloth     # a real window (needs a screen;
                                                              # e.g. xvfb-run -a python ...)
"""

import argparse
import sys
import time

import matplotlib

if "--window" not in sys.argv:
    matplotlib.use("Agg")

import numpy as np  # noqa: E402

from jaxparticles import interactive  # noqa: E402


def window(name, seconds=10.0):
    """Open the real window (matplotlib's default GUI backend) for `name`, drag a particle with
    synthetic pointer moves through the window's own timer loop, and print the frame rate."""
    import matplotlib.pyplot as plt

    p, system, dt = interactive.scene(name)
    sim = interactive.InteractiveSimulation(p, system, dt=dt, solver=interactive.scene_solver(name))
    state = {"k": 0, "start": None}

    def tick():
        if len(sim.frame_times) < 5:  # still compiling
            return
        if state["start"] is None:
            state["start"] = np.asarray(sim.particles.x[p.n - 1])[list(sim.axes_shown)]
            sim.press(*state["start"])
            state["t0"], state["n0"] = time.perf_counter(), len(sim.frame_times)
        state["k"] += 1
        sim.move(*(state["start"] + 0.3 * np.array([np.sin(state["k"] / 20), 1 - np.cos(state["k"] / 20)])))
        if time.perf_counter() - state["t0"] > seconds:
            frames = len(sim.frame_times) - state["n0"]
            print(f"{name}: {p.n} particles, {frames / (time.perf_counter() - state['t0']):.1f} frames/s in a "
                  f"{matplotlib.get_backend()} window while dragging, {interactive.TRACES[0]} trace(s) in all")
            plt.close(sim.figure)

    timer = sim.figure.canvas.new_timer(interval=50)
    timer.add_callback(tick)
    timer.start()
    sim.run()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--window", choices=interactive.SCENES, help="measure in a real window instead (needs a screen)")
    args = ap.parse_args(argv)
    if args.window:
        window(args.window)
        return
    print(f"{'scene':<12}{'particles':>10}{'steps/frame':>13}{'step (ms)':>11}{'draw (ms)':>11}{'frames/s':>10}{'re-traces while dragging':>26}")
    for name in interactive.SCENES:
        p, system, dt = interactive.scene(name)
        sim = interactive.InteractiveSimulation(p, system, dt=dt, solver=interactive.scene_solver(name))
        for _ in range(3):
            sim.frame()  # compile, first draw
        i = p.n - 1
        start = np.asarray(sim.particles.x[i])[list(sim.axes_shown)]
        sim.press(*start)
        traces = interactive.TRACES[0]
        step_times, frame_times = [], []
        for k in range(args.frames):
            sim.move(*(start + 0.3 * np.array([np.sin(k / 20), 1 - np.cos(k / 20)])))
            t0 = time.perf_counter()
            sim.frame()
            frame_times.append(time.perf_counter() - t0)
        # the step alone, for the split
        for _ in range(30):
            t0 = time.perf_counter()
            x, _ = sim.simulate_frame()
            x.block_until_ready()
            step_times.append(time.perf_counter() - t0)
        step, frame = np.median(step_times), np.median(frame_times)
        print(f"{name:<12}{p.n:>10}{sim.steps:>13}{step * 1e3:>11.1f}{(frame - step) * 1e3:>11.1f}{1 / frame:>10.1f}{interactive.TRACES[0] - traces:>26}")


if __name__ == "__main__":
    main()
