"""The particle pairs a system joins: what plots, the live window and exports draw as lines."""

import numpy as np

from ._constraints import HardConstraint
from ._forces.cloth import StretchCondition, mesh_edges
from ._forces.constraint import Constraint
from ._forces.grid_springs import GridSprings
from ._forces.springs import Springs


def spring_pairs(system) -> np.ndarray:
    """Every spring of `system` (`Springs`, `GridSprings`) as particle index pairs `(S, 2)`
    (an empty `(0, 2)` array without springs)."""
    if system is None:
        return np.zeros((0, 2), int)
    pairs = [np.asarray(f.pairs) for f in system.forces if isinstance(f, (Springs, GridSprings))]
    return np.concatenate(pairs).astype(int) if pairs else np.zeros((0, 2), int)


def links(system) -> np.ndarray:
    """Particle pairs `(S, 2)` joined in `system`: every spring ([`spring_pairs`][jaxparticles.viz.spring_pairs]),
    then every two-particle `Constraint` and `HardConstraint` (rods, pins between particles),
    then the edges of every triangle mesh (the triangles of its warp `StretchCondition`);
    `(0, 2)` for none."""
    if system is None:
        return np.zeros((0, 2), int)
    pairs = [spring_pairs(system)]
    for c in (*system.forces, *system.constraints):
        if isinstance(c, (Constraint, HardConstraint)) and np.shape(c.indices)[-1] == 2:
            pairs.append(np.asarray(c.indices).reshape(-1, 2).astype(int))
        elif isinstance(c, Constraint) and isinstance(c.fn, StretchCondition) and c.fn.axis == 0:
            pairs.append(mesh_edges(np.asarray(c.indices)).astype(int))
    return np.concatenate(pairs)
