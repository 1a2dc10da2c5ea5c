"""Regions of a regular grid of particles: which nodes have a neighbour at a given offset."""


def grid_region(shape, offset):
    """Slices `(a, b)` of a grid of `shape` such that `grid[a]` holds every node whose neighbour
    at `offset` exists and `grid[b]` those neighbours, in the same order."""
    a, b = [], []
    for n, o in zip(shape, offset):
        a.append(slice(0, n - o) if o >= 0 else slice(-o, n))
        b.append(slice(o, n) if o >= 0 else slice(0, n + o))
    return tuple(a), tuple(b)


def grid_region_shape(shape, offset) -> tuple[int, ...]:
    """Shape of the region of nodes of a grid of `shape` whose neighbour at `offset` exists."""
    return tuple(n - abs(o) for n, o in zip(shape, offset))
