"""Trajectories out: NumPy `.npz` archives, and VTK time series that ParaView reads.

The VTK series is the ParaView collection format: a `.pvd` file listing one `.vtu` unstructured
grid per saved time, each with its own points (the particles move, so each frame carries its
geometry), a vertex cell per particle (so particles render without links), a line cell per
spring or two-particle constraint, and per-particle fields. The `.vtu` files are written by
`meshio` (`pip install "jaxparticles[io]"`).
"""

import pathlib
import xml.etree.ElementTree as ET

import equinox as eqx
import jax
import numpy as np

from ._links import links
from ._particles import Particles
from ._trajectory import Trajectory


def _check(traj, system, particles, who):
    if not isinstance(traj, Trajectory):
        raise ValueError(f"{who}: traj must be a jaxparticles.Trajectory, got {type(traj).__name__}")
    if particles is not None:
        if not isinstance(particles, Particles):
            raise ValueError(f"{who}: particles must be jaxparticles.Particles, got {type(particles).__name__}")
        if particles.x.shape != traj.x.shape[1:]:
            raise ValueError(f"{who}: particles have positions of shape {particles.x.shape}, the trajectory {traj.x.shape[1:]}")
    if system is not None and particles is not None:
        system.check(particles)


def per_frame_forces(traj, system, particles) -> dict:
    """The applied force `(T, N, d)` (N) at every saved state, and the hard constraints' force
    if `system` has constraints, from `system.force` / `system.constraint_force`."""

    def at(t, x, v):
        p = eqx.tree_at(lambda q: (q.x, q.v), particles, (x, v))
        out = {"force": system.force(p, t)}
        if system.constraints:
            out["constraint_force"] = system.constraint_force(p, t)
        return out

    return jax.tree.map(np.asarray, jax.jit(jax.vmap(at))(traj.ts, traj.x, traj.v))


def _fields(traj, system, particles) -> dict:
    fields = {"velocity": np.asarray(traj.v), "speed": np.linalg.norm(np.asarray(traj.v), axis=-1)}
    if system is not None and particles is not None:
        fields.update(per_frame_forces(traj, system, particles))
    return fields


def export_npz(path, traj, system=None, particles=None) -> pathlib.Path:
    """Write `traj` to a NumPy `.npz` archive `path`; returns the path.

    Arrays (the archive's keys): `t` `(T,)` (s), `x` and `velocity` `(T, N, d)` (m, m/s),
    `speed` `(T, N)` (m/s); with
    `system`, `links` `(S, 2)` (springs and two-particle constraints, see
    [`jaxparticles.links`][]); with `particles` (the initial state: masses and pins) also `m`
    `(N,)` (kg) and `pinned` `(N,)`; with both, `force` `(T, N, d)` (N, the applied force at
    each saved state) and, if the system has hard constraints, `constraint_force`. `t` and `x`
    are what [`jaxparticles.Observations.from_npz`][] reads, so an exported trajectory is also
    a set of observations.
    """
    who = "export_npz"
    _check(traj, system, particles, who)
    arrays = {"t": np.asarray(traj.ts), "x": np.asarray(traj.x), **_fields(traj, system, particles)}
    if system is not None:
        arrays["links"] = links(system)
    if particles is not None:
        arrays["m"] = np.asarray(particles.m)
        arrays["pinned"] = np.asarray(particles.free) == 0
    path = pathlib.Path(path)
    np.savez(path, **arrays)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def _meshio():
    try:
        import meshio
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('export_vtk needs meshio: pip install "jaxparticles[io]"') from e
    return meshio


def _three(a: np.ndarray) -> np.ndarray:
    """Vectors `(..., d)` padded with zeros to `(..., 3)`: VTK points and vectors are 3-D."""
    return np.concatenate([a, np.zeros((*a.shape[:-1], 3 - a.shape[-1]), a.dtype)], axis=-1)


def export_vtk(path, traj, system=None, particles=None) -> pathlib.Path:
    """Write `traj` as a VTK time series that ParaView opens: `path` (a `.pvd` collection)
    and one `.vtu` file per saved time in the folder `<stem>_frames` beside it; returns the
    `.pvd` path. Needs `meshio` (`pip install "jaxparticles[io]"`).

    Each frame holds the particles as points (3-D: 1-D and 2-D positions get zero `y`/`z`),
    a `vertex` cell per particle, a `line` cell per link of `system` (springs and
    two-particle constraints, [`jaxparticles.links`][]), and point fields: `velocity` (m/s)
    and `speed` (m/s); `mass` (kg) and `pinned` (0 or 1) with `particles` (the initial state);
    `force` (N, the applied force) and, with hard constraints, `constraint_force`, when
    both `system` and `particles` are given.
    """
    who = "export_vtk"
    _check(traj, system, particles, who)
    meshio = _meshio()
    path = pathlib.Path(path)
    if path.suffix != ".pvd":
        path = path.with_name(path.name + ".pvd")
    folder = path.with_name(path.stem + "_frames")
    folder.mkdir(parents=True, exist_ok=True)
    x, ts = np.asarray(traj.x), np.asarray(traj.ts)
    n = x.shape[1]
    cells = [("vertex", np.arange(n).reshape(n, 1))]
    pairs = links(system)
    if len(pairs):
        cells.append(("line", pairs))
    fields = _fields(traj, system, particles)
    constant = {}
    if particles is not None:
        constant = {"mass": np.asarray(particles.m), "pinned": (np.asarray(particles.free) == 0).astype(np.uint8)}
    collection = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    datasets = ET.SubElement(collection, "Collection")
    for k in range(x.shape[0]):
        point_data = {name: (_three(a[k]) if a.ndim == 3 else a[k]) for name, a in fields.items()}
        name = f"frame_{k:05d}.vtu"
        meshio.write(folder / name, meshio.Mesh(_three(x[k]), cells, point_data={**point_data, **constant}))
        ET.SubElement(datasets, "DataSet", timestep=repr(float(ts[k])), group="", part="0", file=f"{folder.name}/{name}")
    ET.ElementTree(collection).write(path, xml_declaration=True, encoding="utf-8")
    return path
