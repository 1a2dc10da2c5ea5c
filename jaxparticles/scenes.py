"""Ready-made scenes: each builder returns `(particles, system)`.

```python
import jaxparticles as jp
p, system = jp.scenes.rope(n=10)
traj = jp.simulate(system, p, t1=2.0, dt=1e-3)
```
"""

import jax.numpy as jnp
import numpy as np

from ._forces.drag import Drag
from ._forces.gravity import Gravity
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
