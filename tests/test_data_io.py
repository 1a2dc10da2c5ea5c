"""Data in and out: marker files (CSV, NPZ) with missing samples, save/load round trips,
resumable fits (interrupted in a subprocess), and VTK/NPZ export read back with meshio."""

import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp

TS = np.linspace(0.05, 1.0, 20)
WHERE = lambda s: (s.forces[1].stiffness, s.forces[1].damping)


def _rope():
    return jp.scenes.rope(n=4, stiffness=200.0, damping=0.3)


def _observed(true, p):
    return np.asarray(jp.simulate(true, p, t1=1.0, dt=1e-3, saveat=jnp.asarray(TS)).x, float)


def _write_csv(path, t, x, names, lost=(), unit=1.0, time_unit=1.0, comment=True):
    """Wide CSV: t, then <name>_x, <name>_y per marker; cells of `lost` (frame, marker) empty."""
    lines = ["# tracked markers"] if comment else []
    lines.append(",".join(["t"] + [f"{n}_{a}" for n in names for a in "xy"]))
    for k in range(len(t)):
        cells = [repr(float(t[k] / time_unit))]
        for m in range(len(names)):
            for a in range(2):
                cells.append("" if (k, m) in lost else repr(float(x[k, m, a] / unit)))
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")
    return path


# Markers "tip" (particle 3) and "mid" (particle 2); particle 1 has none, 0 is the pin.
MARKERS = {"tip": 3, "mid": 2}
LOST = {(4, 0), (5, 0), (6, 0), (11, 1)}  # the tip lost for three frames, the middle for one


def test_csv_markers_in_mm_and_ms_give_si_observations_and_a_sample_mask(tmp_path, x64):
    p, true = _rope()
    x = _observed(true, p)
    path = _write_csv(tmp_path / "m.csv", TS, x[:, [3, 2]], ["tip", "mid"], LOST, unit=1e-3, time_unit=1e-3)
    obs = jp.Observations.from_csv(path, p, markers=MARKERS, length_unit="mm", time_unit="ms", t1=1.0)
    np.testing.assert_allclose(obs.ts, TS, rtol=1e-15)
    expected = np.zeros((len(TS), 4), bool)
    expected[:, [2, 3]] = True
    for k, m in LOST:
        expected[k, [3, 2][m]] = False
    np.testing.assert_array_equal(obs.mask, expected)
    np.testing.assert_allclose(np.where(expected[..., None], obs.x, 0.0), np.where(expected[..., None], x, 0.0), rtol=1e-14, atol=1e-15)
    # The same markers from an NPZ file (NaN where lost, names stored) give the same observations.
    pos = x[:, [3, 2]].copy()
    for k, m in LOST:
        pos[k, m] = np.nan
    np.savez(tmp_path / "m.npz", t=TS, x=pos, markers=np.array(["tip", "mid"]))
    from_npz = jp.Observations.from_npz(tmp_path / "m.npz", p, markers=MARKERS)
    np.testing.assert_array_equal(from_npz.mask, obs.mask)
    np.testing.assert_allclose(from_npz.x, obs.x, rtol=1e-14, atol=1e-15)


def test_missing_samples_leave_the_loss_and_its_gradient(tmp_path, x64):
    # The loss at the true model is zero with samples lost; its value elsewhere is the mean
    # squared error over the observed samples only (numpy), and its gradient is finite.
    p, true = _rope()
    x = _observed(true, p)
    path = _write_csv(tmp_path / "m.csv", TS, x[:, [3, 2]], ["tip", "mid"], LOST)
    obs = jp.Observations.from_csv(path, p, markers=MARKERS)
    loss = jp.trajectory_loss(obs, p, dt=1e-3)
    assert float(loss(true)) < 1e-24
    other = eqx.tree_at(WHERE, true, (jnp.asarray(150.0), jnp.asarray(0.6)))
    y = np.asarray(jp.simulate(other, p, t1=1.0, dt=1e-3, saveat=jnp.asarray(TS)).x)
    err = np.sum((y - x) ** 2, axis=-1)[np.asarray(obs.mask)]
    value, g = eqx.filter_jit(eqx.filter_value_and_grad(loss))(other)
    np.testing.assert_allclose(value, err.mean(), rtol=1e-12)
    assert np.all(np.isfinite(WHERE(g)))
    # Whatever a missing sample holds (NaN included), it enters neither value nor gradient.
    mask = np.asarray(obs.mask)
    junk = jnp.where(jnp.asarray(mask)[..., None], jnp.asarray(x), jnp.nan)
    value, grad = jax.value_and_grad(lambda y: jp.squared_error(y, junk, mask))(jnp.asarray(y))
    np.testing.assert_allclose(value, err.mean(), rtol=1e-12)
    assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad)[~mask] == 0.0)


GOOD = "t,0_x,0_y,1_x,1_y\n0.1,0,0,1,0\n0.2,0,0,1,0\n"


@pytest.mark.parametrize("text, kwargs, message", [
    ("t,0_x,0_y,1_x,1_y\n0.1,0,0,1,0\n0.2,0,0,1\n", {}, "line 3 has 4 cells"),
    ("t,0_x,0_y,1_x,1_y\n0.1,0,0,1,0\n0.2,0,zero,1,0\n", {}, "line 3, column '0_y'"),
    ("t,0_x,0_y,9_x,9_y\n0.1,0,0,1,0\n", {}, "outside 0..3"),
    ("t,a_x,a_y\n0.1,0,0\n", {}, "marker 'a' is not a particle index"),
    ("t,a_x,a_y,b_x,b_y\n0.1,0,0,1,0\n", {"markers": {"a": 1}}, "marker 'b' of the file is not in markers"),
    ("t,a_x,a_y,b_x,b_y\n0.1,0,0,1,0\n", {"markers": {"a": 1, "b": 1}}, "both particle 1"),
    ("t,0_x,0_y,1_x,1_y\n0.2,0,0,1,0\n0.2,0,0,1,0\n", {}, "strictly increasing"),
    ("t,0_x,0_y,1_x,1_y\n0.3,0,0,1,0\n0.2,0,0,1,0\n", {}, "frame 1 at 0.2 follows 0.3"),
    (GOOD, {"t1": 0.15}, "after t1 = 0.15"),
    (GOOD, {"t0": 0.15}, "before t0 = 0.15"),
    ("time,0_x,0_y\n0.1,0,0\n", {}, "no time column 't'"),
    ("t,0_x,0_y,1_x\n0.1,0,0,1\n", {}, "marker '1' lacks"),
    ("t,0_x,0_y,0_q\n0.1,0,0,1\n", {}, "'0_q' is not <marker>_x"),
    ("t,0_x,0_y,0_z\n0.1,0,0,1\n", {}, "3-D positions, the particles are 2-D"),
    ("t,0_x,0_y\n0.1,,\n", {}, "every sample is missing"),
    ("t,0_x,0_y\n0.1,inf,0\n", {}, "found inf"),
    (GOOD, {"length_unit": "inch"}, "length_unit"),
    (GOOD, {"time_unit": -1.0}, "time_unit"),
])
def test_bad_marker_files_raise_naming_what_is_wrong(tmp_path, text, kwargs, message):
    p, _ = _rope()
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        jp.Observations.from_csv(path, p, **kwargs)


def test_bad_npz_files_raise(tmp_path):
    p, _ = _rope()
    np.savez(tmp_path / "a.npz", t=TS, y=np.zeros((20, 2, 2)))
    with pytest.raises(ValueError, match="expected arrays 't'"):
        jp.Observations.from_npz(tmp_path / "a.npz", p)
    np.savez(tmp_path / "b.npz", t=TS, x=np.zeros((19, 2, 2)))
    with pytest.raises(ValueError, match=r"'x' must have shape \(T, M, d\) with T = 20"):
        jp.Observations.from_npz(tmp_path / "b.npz", p)
    np.savez(tmp_path / "c.npz", t=TS, x=np.zeros((20, 2, 2)), markers=np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="'markers' names 3 markers"):
        jp.Observations.from_npz(tmp_path / "c.npz", p)
    with pytest.raises(ValueError, match="no such file"):
        jp.Observations.from_npz(tmp_path / "none.npz", p)


def test_observation_times_outside_the_simulated_window_raise():
    p, _ = _rope()
    obs = jp.Observations(TS, np.zeros((20, 4, 2)))
    with pytest.raises(ValueError, match="after t1 = 0.5"):
        jp.trajectory_loss(obs, p, dt=1e-3, t1=0.5)
    with pytest.raises(ValueError, match="before t0 = 0.1"):
        jp.trajectory_loss(obs, p, dt=1e-3, t0=0.1)
    with pytest.raises(ValueError, match="Observations.mask"):
        jp.Observations(TS, np.zeros((20, 4, 2)), mask=np.ones((19, 4), bool))


# --- save / load --------------------------------------------------------------------------------


def _things():
    p, system = jp.scenes.cloth(nx=3, ny=3, stiffness=500.0)
    system = jp.System(system.forces, (jp.Plane([0.0, 0.0, -2.0], [0.0, 0.0, 1.0], stiffness=1e4),),
                       constraints=(jp.HardConstraint(jp.Distance(0.5), [[4, 5]]),))
    traj = jp.simulate(system, p, t1=0.05, dt=1e-3, saveat=jnp.linspace(0.0, 0.05, 6))
    return p, system, traj


def _bits(tree):
    return [np.asarray(a).tobytes() for a in jax.tree.leaves(tree)]


@pytest.mark.parametrize("float64", [False, True])
def test_save_load_round_trips_are_bit_exact(tmp_path, float64):
    with jax.enable_x64(float64):
        p, system, traj = _things()
        assert traj.x.dtype == (jnp.float64 if float64 else jnp.float32)
        result = jp.FitResult(model=system, losses=jnp.asarray([3.0, 1.0 / 3.0]), history=jnp.asarray([[1.0, 2.0], [np.pi, np.e]]))
        for k, tree in enumerate([p, system, traj, result, (p, system)]):
            path = jp.save(tmp_path / f"{k}.jpt", tree)
            like = jax.tree.map(jnp.zeros_like, tree)
            back = jp.load(path, like)
            assert jax.tree.structure(back) == jax.tree.structure(tree)
            assert _bits(back) == _bits(tree)
        # `like` may be shapes alone: a simulation's shapes, without running it.
        shapes = eqx.filter_eval_shape(jp.simulate, system, p, t1=0.05, dt=1e-3, saveat=jnp.linspace(0.0, 0.05, 6))
        assert _bits(jp.load(tmp_path / "2.jpt", shapes)) == _bits(traj)
        assert jp.saved_header(tmp_path / "0.jpt")["jaxparticles"] == jp.__version__


def test_loading_into_another_structure_is_a_value_error(tmp_path):
    p, system, traj = _things()
    jp.save(tmp_path / "s.jpt", system)
    _, smaller = jp.scenes.cloth(nx=2, ny=3, stiffness=500.0)
    other = jp.System(smaller.forces, system.colliders, constraints=system.constraints)
    with pytest.raises(ValueError, match=r"forces\[1\].* shape"):
        jp.load(tmp_path / "s.jpt", other)
    with pytest.raises(ValueError, match="leaf 0"):
        jp.load(tmp_path / "s.jpt", p)
    jp.save(tmp_path / "p.jpt", p)
    moved = jp.Particles(p.x, p.v, p.m)  # no pins: a leaf fewer
    with pytest.raises(ValueError, match="leaves|pinned"):
        jp.load(tmp_path / "p.jpt", moved)
    with jax.enable_x64(True):
        p64 = jp.Particles(np.asarray(p.x, float), m=1.0, pinned=[0])
        jp.save(tmp_path / "p64.jpt", p64)
    with pytest.raises(ValueError, match="enable float64"):
        jp.load(tmp_path / "p64.jpt", jp.Particles(p.x, m=1.0, pinned=[0]))
    (tmp_path / "x.jpt").write_bytes(b"not a tree")
    with pytest.raises(ValueError, match="not a file written by jaxparticles.save"):
        jp.load(tmp_path / "x.jpt", p)
    # A file cut short after its header (an interrupted copy) names the file, not equinox's error.
    whole = (tmp_path / "p.jpt").read_bytes()
    (tmp_path / "cut.jpt").write_bytes(whole[:-40])
    with pytest.raises(ValueError, match=r"cut.jpt is truncated or damaged"):
        jp.load(tmp_path / "cut.jpt", p)
    # A `like` with a force more names the first leaf that differs.
    with pytest.raises(ValueError, match=r"has leaf \d+ at ._colliders\[0\].point, `like` at ._forces\[2\].k"):
        jp.load(tmp_path / "s.jpt", jp.System(list(system.forces) + [jp.Drag(0.1)], system.colliders,
                                              constraints=system.constraints))


# --- resumable fits ------------------------------------------------------------------------------

_FIT = textwrap.dedent("""
    import os, sys
    import equinox as eqx, jax.numpy as jnp, numpy as np
    import jaxparticles as jp


    def run(mode, checkpoint):
        # Force matching on a stretched, moving rope: L-BFGS and its line search, at little cost.
        rope, true = jp.scenes.rope(n=4, stiffness=200.0, damping=0.3)
        p = jp.Particles(rope.x * 1.1, jnp.ones_like(rope.x) * jnp.arange(4.0)[:, None], rope.m, rope.pinned)
        loss = lambda s: jp.squared_error(s.force(p)[None], true.force(p)[None])
        where = lambda s: (s.forces[1].stiffness, s.forces[1].damping)
        start = eqx.tree_at(where, true, (jnp.asarray(120.0), jnp.asarray(0.6)))

        class Crash:  # a progress bar whose process dies after three steps, as a killed run would
            n = 0
            def set_postfix(self, **kwargs): pass
            def update(self, k):
                self.n += k
                if mode == "crash" and self.n == 3:
                    os._exit(3)

        kwargs = {} if checkpoint is None else {"checkpoint": checkpoint, "every": 2}
        r = jp.fit(loss, start, where, steps=6, progress=Crash(), **kwargs)
        return {"losses": r.losses, "k": r.model.forces[1].stiffness, "c": r.model.forces[1].damping,
                "history": r.history.forces[1].stiffness}


    if __name__ == "__main__":
        mode, checkpoint, out = sys.argv[1:4]
        np.savez(out, **run(mode, checkpoint))
""")


def test_an_interrupted_fit_resumes_to_the_uninterrupted_iterates(tmp_path):
    # The interrupted and the resumed run are processes of their own; the uninterrupted one runs
    # here, compiled with the same settings (this suite's XLA flags reach the subprocesses
    # through the environment).
    script = tmp_path / "fit.py"
    script.write_text(_FIT)
    ckpt = tmp_path / "fit.ckpt"
    env = {**os.environ, "JAX_DISABLE_MOST_OPTIMIZATIONS": "1" if jax.config.read("jax_disable_most_optimizations") else "0"}
    run = lambda mode: subprocess.run([sys.executable, str(script), mode, str(ckpt), str(tmp_path / f"{mode}.npz")],
                                      capture_output=True, text=True, timeout=600, env=env)
    crashed = run("crash")
    assert crashed.returncode == 3, crashed.stderr
    assert jp.saved_header(ckpt)["metadata"]["fit_checkpoint"]["steps_done"] == 2  # written at step 2, not 3
    resumed = run("resume")
    assert resumed.returncode == 0, resumed.stderr
    resumed = np.load(tmp_path / "resume.npz")
    fit = {}
    exec(compile(_FIT, str(script), "exec"), fit)
    plain = fit["run"]("plain", None)
    for key in ("losses", "k", "c", "history"):
        np.testing.assert_array_equal(resumed[key], plain[key])
    assert plain["losses"][-1] < 1e-2 * plain["losses"][0]  # a fit that made progress
    # A finished fit's checkpoint gives its result again without a step.
    again = fit["run"]("resume", str(ckpt))
    for key in ("losses", "k", "c", "history"):
        np.testing.assert_array_equal(again[key], plain[key])


def test_a_checkpoint_of_another_fit_is_refused(tmp_path):
    p, true = _rope()
    loss = lambda s: (s.forces[1].stiffness - 3.0) ** 2 + (s.forces[1].damping - 1.0) ** 2
    import optax

    jp.fit(loss, true, WHERE, optax.sgd(1e-3), steps=3, checkpoint=tmp_path / "c")
    with pytest.raises(ValueError, match="another starting model"):
        jp.fit(loss, eqx.tree_at(WHERE, true, (jnp.asarray(5.0), jnp.asarray(0.3))), WHERE, optax.sgd(1e-3), steps=3,
               checkpoint=tmp_path / "c")
    with pytest.raises(ValueError, match="more than steps=2"):
        jp.fit(loss, true, WHERE, optax.sgd(1e-3), steps=2, checkpoint=tmp_path / "c")
    with pytest.raises(ValueError, match="other trained leaves or another optimiser"):
        jp.fit(loss, true, WHERE, optax.adam(1e-3), steps=3, checkpoint=tmp_path / "c")
    with pytest.raises(ValueError, match="every must be a positive integer"):
        jp.fit(loss, true, WHERE, optax.sgd(1e-3), steps=3, checkpoint=tmp_path / "d", every=0)
    # A longer run continues the finished one: its first three iterates are the short run's.
    longer = jp.fit(loss, true, WHERE, optax.sgd(1e-3), steps=5, checkpoint=tmp_path / "c")
    fresh = jp.fit(loss, true, WHERE, optax.sgd(1e-3), steps=5)
    np.testing.assert_array_equal(longer.losses, fresh.losses)


# --- export --------------------------------------------------------------------------------------


def test_vtk_series_read_back_with_meshio_matches_the_trajectory(tmp_path):
    import meshio  # the dev extra has it
    p, system, traj = _things()
    pvd = jp.export_vtk(tmp_path / "cloth", traj, system, p)
    frames = ET.parse(pvd).getroot().find("Collection").findall("DataSet")
    assert [float(f.get("timestep")) for f in frames] == [float(t) for t in traj.ts]
    links = jp.links(system)
    assert len(links) == len(system.forces[1].pairs) + 1  # the springs, then the rod
    for k, frame in enumerate(frames):
        mesh = meshio.read(pvd.parent / frame.get("file"))
        np.testing.assert_array_equal(mesh.points, traj.x[k])
        np.testing.assert_array_equal(mesh.cells_dict["line"], links)
        np.testing.assert_array_equal(mesh.cells_dict["vertex"].ravel(), np.arange(p.n))
        q = jp.Particles(traj.x[k], traj.v[k], p.m, p.pinned)
        np.testing.assert_array_equal(mesh.point_data["velocity"], traj.v[k])
        np.testing.assert_allclose(mesh.point_data["speed"], np.linalg.norm(traj.v[k], axis=-1), rtol=1e-6)
        np.testing.assert_allclose(mesh.point_data["force"], system.force(q, traj.ts[k]), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(mesh.point_data["constraint_force"], system.constraint_force(q, traj.ts[k]), rtol=1e-4, atol=1e-3)
        np.testing.assert_array_equal(mesh.point_data["pinned"], np.asarray(p.pinned, np.uint8))


def test_2d_vtk_points_get_a_zero_z_and_npz_export_reads_back_as_observations(tmp_path):
    import meshio  # the dev extra has it
    p, system = _rope()
    traj = jp.simulate(system, p, t1=0.2, dt=1e-3, saveat=jnp.linspace(0.0, 0.2, 5))
    pvd = jp.export_vtk(tmp_path / "rope.pvd", traj, system)
    mesh = meshio.read(pvd.parent / ET.parse(pvd).getroot().find("Collection").findall("DataSet")[-1].get("file"))
    np.testing.assert_array_equal(mesh.points[:, :2], traj.x[-1])
    np.testing.assert_array_equal(mesh.points[:, 2], 0.0)
    path = jp.export_npz(tmp_path / "rope", traj, system, p)
    data = np.load(path)
    # The keys export_npz's docstring names, and no others.
    assert set(data.files) == {"t", "x", "velocity", "speed", "links", "m", "pinned", "force"}
    np.testing.assert_array_equal(data["velocity"], traj.v)
    np.testing.assert_array_equal(data["x"], traj.x)
    np.testing.assert_array_equal(data["links"], system.forces[1].pairs)
    q = jp.Particles(traj.x[2], traj.v[2], p.m, p.pinned)
    np.testing.assert_allclose(data["force"][2], system.force(q, traj.ts[2]), rtol=1e-5, atol=1e-5)
    obs = jp.Observations.from_npz(path, p, t1=0.2)
    np.testing.assert_array_equal(obs.x, traj.x)
    assert bool(np.all(obs.mask))
    with pytest.raises(ValueError, match="particles have positions of shape"):
        jp.export_npz(tmp_path / "x", traj, system, jp.scenes.rope(n=5)[0])
