"""Ready-made scenes: each builder returns `(particles, system)`.

```python
import jaxparticles as jp
p, system = jp.scenes.rope(n=10)
traj = jp.simulate(system, p, t1=2.0, dt=1e-3)
```
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._forces.cloth import BendCondition, ShearCondition, StretchCondition, hinges
from ._forces.constraint import Constraint
from ._forces.drag import Drag
from ._forces.gravity import Gravity
from ._forces.self_collision import SelfCollision, self_collision_neighbors
from ._forces.grid_springs import GridSprings
from ._forces.springs import Springs
from ._particles import Particles
from ._system import System


def _gravity(dim: int, g: float):
    vec = np.zeros(dim)
    vec[-1] = -g  # "down" is the last axis: y in 2-D, z in 3-D
    return Gravity(jnp.asarray(vec))


def _check_layout(layout, scene):
    if layout not in ("pairs", "grid"):
        raise ValueError(f"{scene}: layout must be 'pairs' (Springs) or 'grid' (GridSprings), got {layout!r}")


def rope(
    n: int = 10,
    length: float = 1.0,
    mass: float = 1.0,
    stiffness=500.0,
    damping=1.0,
    drag: float = 0.0,
    gravity: float = 9.81,
    dim: int = 2,
    pin_ends: bool = False,
):
    """A rope of `n` particles (total `mass`, kg) and `n - 1` damped springs, laid straight along
    the first axis from the origin, at rest length, pinned at particle 0 (and at `n - 1` with
    `pin_ends=True`), hanging under `gravity` (m/s², along the last axis).

    `stiffness` (N/m) and `damping` (N·s/m) are scalars or `(n - 1,)`. Returns
    `(Particles, System)`; the system's forces are `(Gravity, Springs[, Drag])`.
    """
    if n < 2:
        raise ValueError(f"rope: n must be >= 2, got {n}")
    if not 1 <= dim <= 3:
        raise ValueError(f"rope: dim must be 1, 2 or 3, got {dim}")
    seg = length / (n - 1)
    x = np.zeros((n, dim))
    x[:, 0] = np.arange(n) * seg
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    pinned = [0, n - 1] if pin_ends else [0]
    p = Particles(jnp.asarray(x), m=mass / n, pinned=jnp.asarray(pinned))
    forces = [_gravity(dim, gravity), Springs(pairs, stiffness, damping, seg)]
    if drag:
        forces.append(Drag(drag))
    return p, System(forces)


def cloth(
    nx: int = 8,
    ny: int = 8,
    size: float = 1.0,
    mass: float = 1.0,
    stiffness=800.0,
    damping=1.0,
    shear: bool = True,
    bend: bool = False,
    drag: float = 0.0,
    gravity: float = 9.81,
    layout: str = "pairs",
):
    """A square 3-D cloth of `nx * ny` particles (total `mass`) in the vertical x–z plane,
    hung from its two top corners, with structural springs (and shear diagonals and bend springs
    over two cells when asked), all at rest length. Gravity acts along -z.

    Particle `(i, j)` (column `i` along x, row `j` down from the top) has index `j * nx + i`.
    Returns `(Particles, System)` with forces `(Gravity, Springs[, Drag])`.

    `layout="grid"` declares the regular grid: the springs are one
    [`jaxparticles.GridSprings`][] of shape `(ny, nx)` instead of `Springs` — the same energy and
    forces, evaluated as a stencil of shifted slices (no gather/scatter; faster on CPU, as the
    benchmarks page measures).
    """
    if nx < 2 or ny < 2:
        raise ValueError(f"cloth: nx and ny must be >= 2, got {nx}, {ny}")
    _check_layout(layout, "cloth")
    h = size / (max(nx, ny) - 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    x = np.stack([i.ravel() * h, np.zeros(nx * ny), -j.ravel() * h], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)  # idx[b, a] = b * nx + a
    groups = [(idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])]  # structural: along x, along z
    if shear:
        groups += [(idx[:-1, :-1], idx[1:, 1:]), (idx[:-1, 1:], idx[1:, :-1])]
    if bend:
        groups += [(idx[:, :-2], idx[:, 2:]), (idx[:-2, :], idx[2:, :])]
    p = Particles(jnp.asarray(x), m=mass / (nx * ny), pinned=jnp.asarray([0, nx - 1]))
    if layout == "grid":
        offsets = [(0, 1), (1, 0)] + [(1, 1), (1, -1)] * shear + [(0, 2), (2, 0)] * bend  # (row, column)
        springs = GridSprings.from_positions((ny, nx), offsets, x, stiffness, damping)
        return p, System([_gravity(3, gravity), springs] + ([Drag(drag)] if drag else []))
    pairs = np.concatenate([np.stack([a.ravel(), b.ravel()], axis=1) for a, b in groups])
    rest = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    forces = [_gravity(3, gravity), Springs(pairs, stiffness, damping, rest)]
    if drag:
        forces.append(Drag(drag))
    return p, System(forces)


def cloth_mesh(
    nx: int = 16,
    ny: int = 16,
    size: float = 1.0,
    mass: float = 0.5,
    *,
    vertices=None,
    triangles=None,
    uv=None,
    height: float = 0.0,
    stretch=(1e3, 1e3),
    shear=1e2,
    bend=1e-3,
    stretch_damping=0.1,
    shear_damping=0.1,
    bend_damping=0.0,
    pinned=None,
    gravity: float = 9.81,
    hessian_mode: str = "projected",
    thickness=None,
    self_collision=0.0,
):
    r"""A triangle-mesh cloth with Baraff–Witkin stretch and shear and discrete-shell bending
    (`jaxparticles._forces.cloth`), under gravity along -z.

    From a grid (default): an `nx * ny` square of side `size` (m) in the horizontal plane
    `z = height`, vertex `(i, j)` (column `i` along x, row `j` along y) at index `j * nx + i`,
    each cell split into two right triangles along the same diagonal; its rest-space
    coordinates are its rest positions, `uv = (x, y)`, so u (the warp) runs along x and v (the
    weft) along y. Or from your own `vertices` `(N, 3)`, `triangles` `(T, 3)` and `uv` `(N, 2)`
    (m); the rest shape is then the vertices as given (their bending rest angles included).

    The materials are per unit area, so the same cloth behaves alike at any resolution:

    - `stretch`: `(warp, weft)` membrane stiffness (N/m; a scalar for both): a triangle of rest
      area $a$ gets the stiffness $Y / a$ on its `StretchCondition` $c = a(|w| - 1)$, an
      energy $	frac{Y}{2}\, a\, (|w| - 1)^2$;
    - `shear`: shear stiffness $G$ (N/m), likewise on $c = a\, w_u \cdot w_v$;
    - `bend`: bending stiffness $k$ (J) of the `BendCondition` on every interior edge;
    - `stretch_damping`, `shear_damping` (N·s/m, per unit area like the stiffness) and
      `bend_damping` (J·s): the conditions' damping $	frac{k_d}{2}\dot c\cdot\dot c$;
    - `hessian_mode`: the `Constraint`s' linearisation in implicit steps.
    - `thickness` (m) and `self_collision` (N/m): with a `self_collision` stiffness > 0, a
      [`jaxparticles.SelfCollision`][] of the mesh within `thickness` is added last, with its
      neighbour list from [`jaxparticles.self_collision_neighbors`][] (run with
      `simulate(..., rebuild_every=)` to keep it up to date). The thickness must be > 0 and
      less than the distance between non-adjacent elements of the rest shape (about 0.7 of a
      grid's spacing): a `ValueError` otherwise, naming the nearest pair.

    Masses are lumped: each vertex gets a third of its triangles' rest area, scaled so the
    total is `mass` (kg). `pinned`: vertex indices held still (default none). Returns
    `(Particles, System)` with forces `(Gravity, Constraint[warp], Constraint[weft],
    Constraint[shear], Constraint[bend])` (no bending constraint for a mesh without interior
    edges). Bad meshes (a repeated vertex, a triangle of zero rest area, an index out of range,
    an edge of three triangles) are a `ValueError` naming the triangle or edge.
    """
    if vertices is None:
        if triangles is not None or uv is not None:
            raise ValueError("cloth_mesh: give vertices, triangles and uv together, or none of them for the grid")
        if nx < 2 or ny < 2:
            raise ValueError(f"cloth_mesh: nx and ny must be >= 2, got {nx}, {ny}")
        h = size / (max(nx, ny) - 1)
        i, j = np.meshgrid(np.arange(nx), np.arange(ny))
        x = np.stack([i.ravel() * h, j.ravel() * h, np.full(nx * ny, float(height))], axis=1)
        idx = np.arange(nx * ny).reshape(ny, nx)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        tri = np.concatenate([np.stack([a, b, d], axis=1), np.stack([a, d, c], axis=1)])
        rest_uv = x[:, :2]
    else:
        if triangles is None or uv is None:
            raise ValueError("cloth_mesh: vertices need their triangles and uv")
        x = np.asarray(vertices, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or not np.all(np.isfinite(x)):
            raise ValueError(f"cloth_mesh.vertices: expected finite positions of shape (N, 3), got {x.shape}")
        tri = np.asarray(triangles)
        rest_uv = np.asarray(uv, dtype=np.float64)
        if rest_uv.shape != (x.shape[0], 2):
            raise ValueError(f"cloth_mesh.uv: expected shape ({x.shape[0]}, 2), one (u, v) per vertex, got {rest_uv.shape}")
    warp = StretchCondition(tri, rest_uv, 0)
    weft = StretchCondition(tri, rest_uv, 1)
    shear_c = ShearCondition(tri, rest_uv)
    area = np.asarray(warp.area)
    k_u, k_v = (stretch, stretch) if np.ndim(stretch) == 0 else stretch
    c_u, c_v = (stretch_damping, stretch_damping) if np.ndim(stretch_damping) == 0 else stretch_damping
    per_area = lambda value: jnp.asarray(value) / jnp.asarray(area, jnp.asarray(1.0).dtype)
    forces = [_gravity(3, gravity),
              Constraint(warp, tri, per_area(k_u), per_area(c_u), hessian_mode=hessian_mode),
              Constraint(weft, tri, per_area(k_v), per_area(c_v), hessian_mode=hessian_mode),
              Constraint(shear_c, tri, per_area(shear), per_area(shear_damping), hessian_mode=hessian_mode)]
    hinge = hinges(tri)
    if len(hinge):
        forces.append(Constraint(BendCondition(hinge, x), hinge, bend, bend_damping, hessian_mode=hessian_mode))
    lumped = np.zeros(x.shape[0])
    np.add.at(lumped, tri.ravel(), np.repeat(area / 3.0, 3))
    if np.any(lumped <= 0):
        raise ValueError(f"cloth_mesh: vertex {int(np.argmin(lumped))} belongs to no triangle (it would have no mass)")
    masses = mass * lumped / lumped.sum()
    p = Particles(jnp.asarray(x), m=jnp.asarray(masses), pinned=None if pinned is None else jnp.asarray(pinned))
    if self_collision is not None and np.any(np.asarray(self_collision) != 0):
        if thickness is None:
            raise ValueError("cloth_mesh.thickness: self_collision needs a thickness (m)")
        forces.append(_self_collision(x, tri, thickness, self_collision))
    return p, System(forces)


def _self_collision(x, tri, thickness, stiffness):
    """The mesh's `SelfCollision` (which checks the thickness's value), after checking that its
    rest shape `x` keeps every non-adjacent pair farther apart than `thickness`."""
    collision = SelfCollision(tri, self_collision_neighbors(x, tri, thickness), thickness, stiffness)
    rows, _, gap = eqx.filter_jit(collision._gaps)(jnp.asarray(x, jnp.result_type(float)))
    gap = np.asarray(gap)
    if np.any(gap > 0):
        r, h = int(np.argmax(gap)), collision.thickness
        raise ValueError(f"cloth_mesh.thickness: {h:g} m is more than the rest distance "
                         f"{h - gap[r]:g} m between the non-adjacent elements of vertices "
                         f"{np.asarray(rows[r]).tolist()}: the cloth would push itself apart at rest")
    return collision


_LATTICE_OFFSETS = np.array([
    (1, 0, 0), (0, 1, 0), (0, 0, 1),  # edges
    (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1),  # face diagonals
    (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1),  # body diagonals
])


def lattice(
    nx: int = 5,
    ny: int = 5,
    nz: int = 5,
    spacing: float = 0.1,
    mass: float = 1.0,
    stiffness=2000.0,
    damping=1.0,
    origin=(0.0, 0.0, 0.0),
    gravity: float = 9.81,
    layout: str = "pairs",
):
    """A 3-D soft body: an `nx * ny * nz` lattice of particles (total `mass`, kg) `spacing` m
    apart from `origin`, each joined to its 26 neighbours (edges, face and body diagonals) by
    damped springs at rest length, under gravity along -z; nothing pinned.

    Particle `(a, b, c)` has index `(c * ny + b) * nx + a`. Returns `(Particles, System)` with
    forces `(Gravity, Springs)`; with `layout="grid"`, `(Gravity, GridSprings)` of shape
    `(nz, ny, nx)` (the same forces as a stencil, see `cloth`).
    """
    if min(nx, ny, nz) < 2:
        raise ValueError(f"lattice: nx, ny and nz must be >= 2, got {nx}, {ny}, {nz}")
    _check_layout(layout, "lattice")
    a, b, c = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    grid = np.stack([a, b, c], -1).reshape(-1, 3)  # (a, b, c) per particle, in any order
    index = lambda g: (g[:, 2] * ny + g[:, 1]) * nx + g[:, 0]
    order = np.argsort(index(grid))
    grid = grid[order]
    shape = np.array([nx, ny, nz])
    pairs = []
    for off in _LATTICE_OFFSETS:
        other = grid + off
        ok = np.all((other >= 0) & (other < shape), axis=1)
        pairs.append(np.stack([index(grid[ok]), index(other[ok])], 1))
    pairs = np.concatenate(pairs)
    x = np.asarray(origin, float) + spacing * grid
    p = Particles(jnp.asarray(x), m=mass / len(x))
    if layout == "grid":
        offsets = [tuple(int(o) for o in off[::-1]) for off in _LATTICE_OFFSETS]  # (c, b, a) axes
        springs = GridSprings.from_positions((nz, ny, nx), offsets, x, stiffness, damping)
        return p, System([_gravity(3, gravity), springs])
    rest = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    return p, System([_gravity(3, gravity), Springs(pairs, stiffness, damping, rest)])


def cloud(
    n: int = 1000,
    radius: float = 0.5,
    mass: float = 1.0,
    center=(0.0, 0.0, 1.0),
    speed: float = 0.0,
    dim: int = 3,
    gravity: float = 9.81,
    seed: int = 0,
):
    """A cloud of `n` particles (total `mass`) uniformly inside a ball of `radius` m about
    `center`, with random velocities of magnitude up to `speed` (m/s), under gravity along the
    last axis; no springs (add colliders, or pair contact, to make it interesting). Positions
    and velocities are drawn with numpy's generator seeded by `seed`, so a scene is reproducible.
    Returns `(Particles, System)` with forces `(Gravity,)`.
    """
    if n < 1:
        raise ValueError(f"cloud: n must be >= 1, got {n}")
    if not 1 <= dim <= 3:
        raise ValueError(f"cloud: dim must be 1, 2 or 3, got {dim}")
    center = np.asarray(center, float)
    if center.shape != (dim,):
        raise ValueError(f"cloud: center must have {dim} coordinates, got shape {center.shape}")
    rng = np.random.default_rng(seed)
    ball = lambda: (lambda u: u / np.linalg.norm(u, axis=1, keepdims=True))(rng.normal(size=(n, dim))) * rng.random((n, 1)) ** (1 / dim)
    x = center + radius * ball()
    v = speed * ball()
    return Particles(jnp.asarray(x), jnp.asarray(v), m=mass / n), System([_gravity(dim, gravity)])
