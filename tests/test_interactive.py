"""The interactive window, driven headless with synthetic matplotlib mouse and key events."""

import matplotlib

matplotlib.use("Agg")

import re  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.backend_bases import KeyEvent, MouseEvent  # noqa: E402

from jaxparticles import interactive  # noqa: E402


def _mouse(sim, name, xy, button=1):
    """Send a matplotlib mouse event at data coordinates `xy` through the canvas's callbacks."""
    px, py = sim.ax.transData.transform(xy)
    event = MouseEvent(name, sim.figure.canvas, px, py, button=button)
    sim.figure.canvas.callbacks.process(name, event)


def _key(sim, key):
    sim.figure.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", sim.figure.canvas, key))


@pytest.fixture
def rope_window():
    p, system, dt = interactive.scene("rope")
    sim = interactive.InteractiveSimulation(p, system, dt=dt)
    sim.frame()  # the first frame: draws the figure, so the data-to-pixel transform is set
    return sim


def test_drag_pulls_the_grabbed_particle_to_the_pointer_and_release_lets_it_fall(rope_window, tmp_path):
    sim = rope_window
    traces = interactive.TRACES[0]
    sim.savefig(tmp_path / "first_frame.png")
    image = matplotlib.image.imread(tmp_path / "first_frame.png")
    assert image.ndim == 3 and image.shape[0] > 100 and np.ptp(image) > 0  # a drawn picture
    end = sim.initial.n - 1
    start = np.asarray(sim.particles.x[end])
    _mouse(sim, "button_press_event", start)
    assert sim.grabbed == end
    pointer = np.array([1.0, 0.8])  # up and to the left of the free end
    _mouse(sim, "motion_notify_event", pointer)
    np.testing.assert_allclose(sim.mouse.anchor, pointer, rtol=1e-5)
    for _ in range(30):
        sim.frame()
    pulled = np.asarray(sim.particles.x[end])
    assert np.linalg.norm(pulled - pointer) < 0.15 * np.linalg.norm(start - pointer)
    _mouse(sim, "button_release_event", pointer)
    assert sim.grabbed is None and float(sim.mouse.active) == 0.0
    # Released, it falls: after 10 frames (0.33 s) it is well below where it was held. (Not
    # sooner: on the stiff mouse spring the end oscillates, and its vertical velocity at release,
    # up to ~1.5 m/s either way, depends on float32 rounding; within 5 frames it had fallen 0.03
    # or 0.1 m depending on the order of the spring force's sums.)
    for _ in range(10):
        sim.frame()
    assert sim.particles.x[end, 1] < pulled[1] - 0.2
    assert sim.particles.v[end, 1] < 0.0
    assert interactive.TRACES[0] == traces  # the first frame's compiled step served all of it


def test_a_press_away_from_every_particle_grabs_nothing(rope_window):
    sim = rope_window
    _mouse(sim, "button_press_event", (1.4, 0.4))
    assert sim.grabbed is None and float(sim.mouse.active) == 0.0


def test_keys_pause_reset_and_toggle_gravity(rope_window):
    sim = rope_window
    for _ in range(5):
        sim.frame()
    _key(sim, " ")
    frozen = np.asarray(sim.particles.x)
    sim.frame()
    np.testing.assert_array_equal(sim.particles.x, frozen)
    _key(sim, " ")
    _key(sim, "r")
    np.testing.assert_array_equal(sim.particles.x, sim.initial.x)
    _key(sim, "g")
    assert float(sim.gravity_on) == 0.0
    for _ in range(5):
        sim.frame()
    # no gravity, no drag from the mouse, starting from rest at rest length: it stays put
    np.testing.assert_allclose(sim.particles.x, sim.initial.x, atol=1e-6)
    _key(sim, "g")
    assert float(sim.gravity_on) == 1.0
    # the status line shows the frame rate over the frames before the last one drawn (frames
    # per second of wall time), and the state
    shown = re.fullmatch(r"\s*([0-9.]+) fps  (\d+) particles  (gravity on|gravity off|paused)", sim.text.get_text())
    assert shown is not None, sim.text.get_text()
    before = sim.frame_times[-31:-1]
    np.testing.assert_allclose(float(shown.group(1)), len(before) / sum(before), atol=0.051)
    assert int(shown.group(2)) == sim.initial.n


@pytest.mark.parametrize("name", ["cloth", "cloud", "stiff-cloth", "rigid-chain", "drape"])
def test_the_other_scenes_run_and_can_be_dragged(name):
    p, system, dt = interactive.scene(name)
    sim = interactive.InteractiveSimulation(p, system, dt=dt, solver=interactive.scene_solver(name))
    sim.frame()
    i = int(np.argmax(np.asarray(p.x)[:, -1]))  # the top particle (a free one for the cloud)
    if name in ("cloth", "stiff-cloth", "rigid-chain", "drape"):
        i = p.n - 1  # the bottom corner (the chain's free end, the draped cloth's far corner)
    start = np.asarray(sim.particles.x[i])[list(sim.axes_shown)]
    assert sim.press(*start) is not None
    # (the chain starts straight, at full reach from its pin: pulled back towards it)
    target = start + np.array([-0.3 if name == "rigid-chain" else 0.3, 0.2])
    sim.move(*target)
    for _ in range(15):
        sim.frame()
    now = np.asarray(sim.particles.x[sim.grabbed])[list(sim.axes_shown)]
    assert np.linalg.norm(now - target) < 0.5 * np.linalg.norm(start - target)
    if name == "drape":  # drawn as its mesh: 11 x 12 edges each way and 11 x 11 diagonals
        from jaxparticles import viz

        assert len(viz.links(system)) == 2 * 11 * 12 + 11 * 11
    if name == "rigid-chain":  # dragged, the links kept their length
        x = np.asarray(sim.particles.x)
        np.testing.assert_allclose(np.linalg.norm(np.diff(x, axis=0), axis=1), 0.075, atol=1e-5)


def test_unknown_scene_is_a_clear_error():
    with pytest.raises(ValueError, match="scene must be one of"):
        interactive.scene("teapot")
