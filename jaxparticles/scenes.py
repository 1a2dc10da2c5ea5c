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
from ._forces.springs import Springs
from ._particles import Particles
from ._system import System


def _gravity(dim: int, g: float):
    vec = np.zeros(dim)
    vec[-1] = -g  # "down" is the last axis: y in 2-D, z in 3-D
    return Gravity(jnp.asarray(vec))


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
):
    """A square 3-D cloth of `nx * ny` particles (total `mass`) in the vertical x–z plane,
    hung from its two top corners, with structural springs (and shear diagonals and bend springs
    over two cells when asked), all at rest length. Gravity acts along -z.

    Particle `(i, j)` (column `i` along x, row `j` down from the top) has index `j * nx + i`.
    Returns `(Particles, System)` with forces `(Gravity, Springs[, Drag])`.
    """
    if nx < 2 or ny < 2:
        raise ValueError(f"cloth: nx and ny must be >= 2, got {nx}, {ny}")
    h = size / (max(nx, ny) - 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    x = np.stack([i.ravel() * h, np.zeros(nx * ny), -j.ravel() * h], axis=1)
    idx = lambda a, b: b * nx + a
    pairs = []
    for b in range(ny):
        for a in range(nx):
            if a + 1 < nx:
                pairs.append((idx(a, b), idx(a + 1, b)))
            if b + 1 < ny:
                pairs.append((idx(a, b), idx(a, b + 1)))
            if shear and a + 1 < nx and b + 1 < ny:
                pairs += [(idx(a, b), idx(a + 1, b + 1)), (idx(a + 1, b), idx(a, b + 1))]
            if bend and a + 2 < nx:
                pairs.append((idx(a, b), idx(a + 2, b)))
            if bend and b + 2 < ny:
                pairs.append((idx(a, b), idx(a, b + 2)))
    pairs = np.asarray(pairs)
    rest = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    p = Particles(jnp.asarray(x), m=mass / (nx * ny), pinned=jnp.asarray([0, nx - 1]))
    forces = [_gravity(3, gravity), Springs(pairs, stiffness, damping, rest)]
    if drag:
        forces.append(Drag(drag))
    return p, System(forces)
