"""An interactive window: the simulation runs live and the mouse pulls particles around.

    python -m jaxparticles.interactive                 # a hanging rope
    python -m jaxparticles.interactive --scene cloth   # a 32 x 32 cloth (1024 particles)
    python -m jaxparticles.interactive --scene cloud   # 1000 particles bouncing in a box
    python -m jaxparticles.interactive --scene stiff-cloth   # k = 1e5 N/m, implicit steps of 1/60 s
    python -m jaxparticles.interactive --scene rigid-chain   # hard constraints: 20 rigid links
    python -m jaxparticles.interactive --scene drape   # a bending triangle cloth on a ball, implicit steps

Press on a particle and drag: a [`jaxparticles.MouseSpring`][] pulls it toward the pointer;
release to let go. Keys: space pauses, `r` resets, `g` toggles gravity. The frame rate is shown
in the corner. One compiled step function advances every frame: the mouse spring's anchor,
particle and on/off switch, and the gravity switch, are its dynamic inputs, so nothing is
re-traced while dragging.

The window is a matplotlib figure; [`jaxparticles.interactive.InteractiveSimulation`][] can be
driven without a screen (Agg backend) by sending it matplotlib events, as the tests do.
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import scenes
from ._colliders.shapes import Box, Plane, Sphere
from ._constraints import HardConstraint
from ._forces.constraint import Distance
from ._forces.drag import Drag
from ._forces.gravity import Gravity
from ._forces.mouse import MouseSpring
from ._particles import Particles
from ._simulate import simulate
from ._solver.implicit import ImplicitEuler
from ._solver.projected import ProjectedSolver
from ._solver.velocity_verlet import VelocityVerlet
from ._system import System

SCENES = ("rope", "cloth", "cloud", "stiff-cloth", "rigid-chain", "drape")
# The scenes stepped by another solver than symplectic Euler (see `scene_solver`).
_SOLVERS = {"stiff-cloth": ImplicitEuler, "drape": ImplicitEuler, "rigid-chain": lambda: ProjectedSolver(VelocityVerlet())}


def scene_solver(name: str):
    """The solver a scene is stepped with: `None` (symplectic Euler) for every scene but three.
    "stiff-cloth"'s springs (k = 1e5 N/m on 1 g particles, an explicit limit of about 5e-5 s)
    and "drape"'s triangle cloth are stepped by [`jaxparticles.ImplicitEuler`][] at 1/60 s
    (300 times the stiff cloth's limit). "rigid-chain"'s
    hard constraints by velocity Verlet, projected back onto the links after every step
    ([`jaxparticles.ProjectedSolver`][])."""
    return _SOLVERS[name]() if name in _SOLVERS else None


def scene(name: str):
    """The interactive scenes: `(particles, system, dt)` for "rope", "cloth", "cloud",
    "stiff-cloth", "rigid-chain" or "drape" (step it with `scene_solver(name)`). "drape": a
    12 x 12 triangle cloth (`scenes.cloth_mesh`, with bending) lying on a ball, to drag over it;
    without self-collision, which would take the steps below the window's frame rate."""
    if name == "rope":
        p, system = scenes.rope(n=30, length=1.5, mass=0.3, stiffness=2000.0, damping=0.5, drag=0.02)
        ground = Plane(jnp.array([0.0, -1.6]), jnp.array([0.0, 1.0]), stiffness=2e3, damping=5.0, friction=0.3)
        return p, System(system.forces, colliders=[ground]), 1e-3
    if name == "cloth":
        p, system = scenes.cloth(nx=32, ny=32, size=1.0, mass=1.0, stiffness=50.0, damping=0.02, shear=True,
                                 drag=0.01, layout="grid")
        ground = Plane(jnp.array([0.0, 0.0, -1.3]), jnp.array([0.0, 0.0, 1.0]), stiffness=1e3, damping=2.0)
        return p, System(system.forces, colliders=[ground]), 1e-3
    if name == "stiff-cloth":
        # Hung from the middle of its top edge: nearly inextensible, it swings as a sheet.
        p, system = scenes.cloth(nx=31, ny=31, size=1.0, mass=1.0, stiffness=1e5, damping=0.05, shear=True,
                                 layout="grid")
        p = Particles(p.x, p.v, p.m, pinned=[15])
        ground = Plane(jnp.array([0.0, 0.0, -1.3]), jnp.array([0.0, 0.0, 1.0]), stiffness=1e4, damping=2.0)
        return p, System(system.forces, colliders=[ground]), 1 / 60
    if name == "cloud":
        p, system = scenes.cloud(n=1000, radius=0.4, mass=1.0, center=(0.0, 0.3), speed=2.0, dim=2)
        box = Box(jnp.array([0.0, 0.0]), jnp.array([1.0, 1.0]), inside=True, stiffness=2e3, damping=0.5)
        return p, System(system.forces, colliders=[box]), 1e-3
    if name == "rigid-chain":
        # 20 rigid links of 7.5 cm (hard constraints, Lagrange multipliers) hung from a pin.
        n, link = 21, 0.075
        x = jnp.stack([link * jnp.arange(n) - 0.75, jnp.zeros(n)], axis=1)
        p = Particles(x, m=0.05, pinned=[0])
        links = HardConstraint(Distance(link), jnp.stack([jnp.arange(n - 1), jnp.arange(1, n)], axis=1))
        ground = Plane(jnp.array([0.0, -1.6]), jnp.array([0.0, 1.0]), stiffness=2e3, damping=5.0, friction=0.3)
        return p, System([Gravity(jnp.array([0.0, -9.81])), Drag(0.01)], colliders=[ground], constraints=[links]), 2e-3
    if name == "drape":
        p, system = scenes.cloth_mesh(12, 12, size=1.0, mass=0.3, height=0.27, stretch=(500.0, 500.0), shear=50.0,
                                      bend=2e-3, bend_damping=1e-4)
        p = Particles(p.x - jnp.array([0.5, 0.5, 0.0], p.x.dtype), p.v, p.m, p.pinned)
        ball = Sphere(jnp.zeros(3), 0.25, stiffness=1e3, damping=1.0)
        floor = Plane(jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 0.0, 1.0]), stiffness=1e3, damping=2.0)
        return p, System(system.forces, colliders=[ball, floor]), 1 / 60
    raise ValueError(f"interactive: scene must be one of {SCENES}, got {name!r}")


TRACES = [0]  # how often the frame step has been traced (compiled): once per scene and frame length


@eqx.filter_jit
def _advance(system, mouse, gravity_on, particles, steps_dt, solver):
    """`steps_dt = (steps, dt)` and the solver are static; everything else is dynamic: one
    compilation serves every frame, drag, release and gravity toggle."""
    TRACES[0] += 1
    steps, dt = steps_dt
    forces = tuple(eqx.tree_at(lambda g: g.g, f, f.g * gravity_on) if isinstance(f, Gravity) else f for f in system.forces)
    live = System(forces + (mouse,), system.colliders, system.constraints, system.constraint_solver)
    traj = simulate(live, particles, t1=steps * dt, dt=dt, solver=solver)
    return traj.x[-1], traj.v[-1]


class InteractiveSimulation:
    """A live simulation in a matplotlib figure, pulled with the mouse.

    **Arguments:**

    - `particles`, `system`: the scene ([`jaxparticles.Particles`][], [`jaxparticles.System`][]).
    - `dt`: the time step (s).
    - `fps`: frames per second aimed at; each frame advances `1/fps` s of simulated time (real
        time when the machine keeps up). Default 30.
    - `mouse_stiffness`, `mouse_damping`: the mouse spring's $k_s$ (N/m) and $k_d$ (N·s/m);
        default: as stiff as the explicit step allows with margin, for the mean particle mass
        `m`: `k_s = 0.5 m/dt²` (`ω dt ≈ 0.7`), `k_d = 0.2 m/dt`; with an implicit `solver`
        or hard constraints, 100 N/m per kg of the scene's total mass `M`, `k_d = 2 sqrt(k_s m)`.
    - `axes`: which two coordinates are shown, default `(0, d - 1)` (x–y in 2-D, x–z in 3-D:
        "down" is the last axis); in 3-D the hidden coordinate of the anchor follows the particle.
    - `figure`: an existing figure to draw into (default: a new one).
    - `max_lines`: at most this many links (springs, rods) are drawn, the first ones (for the
        scenes' cloth, the structural springs): drawing is what limits the frame rate. Default
        2000.
    - `solver`: the solver of every frame's `jp.simulate`; default `None` (symplectic Euler).
        An implicit one ([`jaxparticles.ImplicitEuler`][]) takes steps far beyond the explicit
        limit; the mouse spring is then in its linearisation too.

    Methods `press`, `move`, `release` take data coordinates (the same as the mouse events);
    `advance()` runs one frame; `reset()`, `toggle_gravity()`, `toggle_pause()` are the keys.
    """

    def __init__(self, particles, system, dt=1e-3, fps=30, mouse_stiffness=None, mouse_damping=None, axes=None, figure=None, max_lines=2000,
                 solver=None):
        import matplotlib.pyplot as plt

        from . import viz

        for key, keymap in (("g", "keymap.grid"), ("r", "keymap.home"), ("p", "keymap.pan")):
            plt.rcParams[keymap] = [k for k in plt.rcParams[keymap] if k != key]
        self.initial = particles
        self.particles = particles
        self.solver = solver
        self.system = system
        self.dim = particles.x.shape[1]
        self.axes_shown = tuple(axes) if axes is not None else (0, self.dim - 1)
        self.steps = max(1, int(round(1.0 / (fps * dt))))
        self.dt = float(dt)
        m = float(np.mean(np.asarray(particles.m)))
        if getattr(solver, "implicit", False) or system.constraints:
            # Implicit steps have no stability limit; with hard constraints a stiff mouse spring
            # would pull the whole constrained body through one particle (a taut chain's tension
            # makes it stiff across): strong enough to swing the whole scene (100 N/m per kg).
            k_s = 100.0 * float(np.sum(np.asarray(particles.m)))
            k_d = 2.0 * np.sqrt(k_s * m)
        else:
            k_s, k_d = 0.5 * m / dt**2, 0.2 * m / dt
        self.mouse = MouseSpring(self.dim, k_s if mouse_stiffness is None else mouse_stiffness,
                                 k_d if mouse_damping is None else mouse_damping)
        self.gravity_on = jnp.asarray(1.0, particles.x.dtype)
        self.paused = False
        self.grabbed: int | None = None
        self.frame_times: list[float] = []

        self.figure = figure if figure is not None else plt.figure(figsize=(6, 6))
        self.ax = self.figure.add_subplot()
        x = np.asarray(particles.x)
        self._pairs = viz.links(system)[:max_lines]
        lo, hi = viz.limits(x[None][..., list(self.axes_shown)], margin=0.5)
        viz.draw_colliders(self.ax, self._view_system(), lo, hi)
        self.points, self.lines = viz.plot_frame(self.ax, x[:, list(self.axes_shown)], self._pairs)
        (self.pointer_line,) = self.ax.plot([], [], "r-", lw=1.5)
        self.ax.set_xlim(lo[0], hi[0])
        self.ax.set_ylim(lo[1], hi[1])
        self.ax.set_aspect("equal")
        self.text = self.ax.text(0.02, 0.98, "", transform=self.ax.transAxes, va="top", family="monospace")
        self.ax.set_title("drag a particle · space: pause · r: reset · g: gravity")
        self._dynamic = (self.points, self.lines, self.pointer_line, self.text)
        for a in self._dynamic:
            a.set_animated(True)  # drawn by blitting over a saved background (see `frame`)
        self._background = None
        canvas = self.figure.canvas
        canvas.mpl_connect("draw_event", self._on_draw)
        canvas.mpl_connect("button_press_event", self._on_press)
        canvas.mpl_connect("motion_notify_event", self._on_motion)
        canvas.mpl_connect("button_release_event", self._on_release)
        canvas.mpl_connect("key_press_event", self._on_key)
        self._timer = None

    def _view_system(self):
        """The colliders as seen in the shown plane (for drawing; 2-D scenes as they are)."""
        if self.dim == 2:
            return self.system
        ax = np.array(self.axes_shown)
        shown = []
        for c in self.system.colliders:
            # A plane seen edge-on is a line in the shown plane; one parallel to it is not drawn
            # (nor, yet, are 3-D spheres and boxes).
            n = np.asarray(c.normal_vector)[ax] if isinstance(c, Plane) else None
            if n is not None and np.linalg.norm(n) > 1e-6:
                shown.append(Plane(np.asarray(c.point)[ax], n))
        return System((), shown)

    # -- interaction ------------------------------------------------------------------------

    def _anchor(self, xdata, ydata):
        a = np.array(self.particles.x[self.grabbed] if self.grabbed is not None else np.zeros(self.dim), float)
        a[self.axes_shown[0]], a[self.axes_shown[1]] = xdata, ydata
        return jnp.asarray(a, self.particles.x.dtype)

    def press(self, xdata, ydata) -> int | None:
        """Grab the particle nearest to `(xdata, ydata)` (within 5% of the view); returns its
        index, or None when no particle is near."""
        x = np.asarray(self.particles.x)[:, list(self.axes_shown)]
        d = np.hypot(x[:, 0] - xdata, x[:, 1] - ydata)
        i = int(np.argmin(d))
        (x0, x1), (y0, y1) = self.ax.get_xlim(), self.ax.get_ylim()
        if d[i] > 0.05 * max(x1 - x0, y1 - y0):
            return None
        self.grabbed = i
        self.mouse = self.mouse.grab(i, self._anchor(xdata, ydata))
        return i

    def move(self, xdata, ydata) -> None:
        """Move the pointer (the anchor of the mouse spring, while a particle is grabbed)."""
        if self.grabbed is not None:
            self.mouse = self.mouse.move(self._anchor(xdata, ydata))

    def release(self) -> None:
        """Let go of the grabbed particle."""
        self.grabbed = None
        self.mouse = self.mouse.release()

    def reset(self) -> None:
        """Back to the initial state (gravity and pause unchanged)."""
        self.release()
        self.particles = self.initial
        self._draw()

    def toggle_gravity(self) -> None:
        self.gravity_on = 1.0 - self.gravity_on

    def toggle_pause(self) -> None:
        self.paused = not self.paused

    def _on_press(self, event):
        if event.inaxes is self.ax and event.button == 1:
            self.press(event.xdata, event.ydata)

    def _on_motion(self, event):
        if event.inaxes is self.ax and event.xdata is not None:
            self.move(event.xdata, event.ydata)

    def _on_release(self, event):
        if event.button == 1:
            self.release()

    def _on_key(self, event):
        if event.key == " ":
            self.toggle_pause()
        elif event.key == "r":
            self.reset()
        elif event.key == "g":
            self.toggle_gravity()

    # -- the frame loop ---------------------------------------------------------------------

    def simulate_frame(self):
        """The positions and velocities `(N, d)` one frame (`1/fps` s of simulation) from now,
        with the mouse spring and gravity as they are; changes nothing (`advance` keeps them)."""
        return _advance(self.system, self.mouse, self.gravity_on, self.particles, (self.steps, self.dt), self.solver)

    def advance(self) -> None:
        """One frame: `1/fps` s of simulation (unless paused), then the drawing is updated."""
        start = time.perf_counter()
        if not self.paused:
            x, v = self.simulate_frame()
            self.particles = Particles(x, v, self.particles.m, self.particles.pinned)
        self._draw()
        self.frame_times.append(time.perf_counter() - start)

    @property
    def fps(self) -> float:
        """Frames per second over the last 30 frames (simulation + drawing + painting)."""
        recent = self.frame_times[-30:]
        return len(recent) / sum(recent) if recent else 0.0

    def _draw(self):
        from . import viz  # (matplotlib is imported only with the window)

        x = np.asarray(self.particles.x)[:, list(self.axes_shown)]
        viz.set_frame_data(self.points, self.lines, x, self._pairs)
        if self.grabbed is not None:
            a = np.asarray(self.mouse.anchor)[list(self.axes_shown)]
            self.pointer_line.set_data([x[self.grabbed, 0], a[0]], [x[self.grabbed, 1], a[1]])
        else:
            self.pointer_line.set_data([], [])
        state = "paused" if self.paused else ("gravity on" if float(self.gravity_on) else "gravity off")
        self.text.set_text(f"{self.fps:5.1f} fps  {self.initial.n} particles  {state}")

    def _on_draw(self, event):
        # A full redraw (first show, resize): keep the static part, to blit the rest over it.
        self._background = self.figure.canvas.copy_from_bbox(self.figure.bbox)
        for a in self._dynamic:
            self.ax.draw_artist(a)

    def frame(self) -> None:
        """`advance()` and paint the figure (what the timer calls in a window): the moving
        artists are blitted over the saved static background instead of redrawing the whole
        figure (the interactive frame-rate experiment times the draw)."""
        start = time.perf_counter()
        self.advance()
        canvas = self.figure.canvas
        if self._background is None:
            canvas.draw()  # saves the background through `_on_draw`
        else:
            canvas.restore_region(self._background)
            for a in self._dynamic:
                self.ax.draw_artist(a)
            canvas.blit(self.figure.bbox)
        canvas.flush_events()
        self.frame_times[-1] = time.perf_counter() - start

    def savefig(self, path, **kwargs) -> None:
        """Save the current frame, moving artists included, as an image (PNG, …)."""
        for a in self._dynamic:
            a.set_animated(False)
        try:
            self.figure.savefig(path, **kwargs)
        finally:
            for a in self._dynamic:
                a.set_animated(True)
            self._background = None

    def run(self):
        """Open the window and run until it is closed."""
        import matplotlib.pyplot as plt

        self._timer = self.figure.canvas.new_timer(interval=1)
        self._timer.add_callback(self.frame)
        self._timer.start()
        plt.show()


def main(argv=None):
    ap = argparse.ArgumentParser(description="jaxparticles: a live simulation pulled with the mouse")
    ap.add_argument("--scene", choices=SCENES, default="rope")
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--frames", type=int, default=0, help="run this many frames without a window and print the frame rate (0: open the window)")
    args = ap.parse_args(argv)
    if args.frames:
        import matplotlib

        matplotlib.use("Agg")
    p, system, dt = scene(args.scene)
    sim = InteractiveSimulation(p, system, dt=dt, fps=args.fps, solver=scene_solver(args.scene))
    if args.frames:
        for _ in range(args.frames):
            sim.frame()
        steady = sim.frame_times[min(5, len(sim.frame_times) - 1):]  # past compilation
        print(f"{args.scene}: {p.n} particles, {len(steady) / sum(steady):.1f} frames/s headless (Agg), "
              f"{sim.steps} steps of {dt} s per frame")
        return
    sim.run()


if __name__ == "__main__":
    main()
