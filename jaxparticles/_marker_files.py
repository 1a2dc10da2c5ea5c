"""Reading tracked markers (positions over time, some samples missing) from CSV and NPZ files.

Both readers return the times `(T,)` (s), the positions `(T, N, d)` (m) of the simulated
particles and a sample mask `(T, N)`; `Observations.from_csv` / `.from_npz` wrap them. A sample
is missing where any of its coordinates is an empty cell or NaN; particles without a marker
are unobserved at every time.
"""

import csv
import math
import pathlib
from collections.abc import Mapping

import numpy as np

_AXES = ("x", "y", "z")
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
TIME_UNITS = {"s": 1.0, "ms": 1e-3}


def _factor(unit, table: dict, name: str) -> float:
    if isinstance(unit, str):
        if unit not in table:
            raise ValueError(f"{name}: expected one of {sorted(table)} or a positive number, got {unit!r}")
        return table[unit]
    if isinstance(unit, bool) or not isinstance(unit, (int, float)) or not (math.isfinite(unit) and unit > 0):
        raise ValueError(f"{name}: expected one of {sorted(table)} or a positive number, got {unit!r}")
    return float(unit)


def _size(particles, who: str) -> tuple[int, int | None]:
    """(N, d) of the simulated particles: a `Particles` gives both, a count only N."""
    x = getattr(particles, "x", None)
    if x is not None:
        return int(x.shape[0]), int(x.shape[1])
    if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)) or particles < 1:
        raise ValueError(f"{who}: particles must be the simulated jaxparticles.Particles or their count, got {particles!r}")
    return int(particles), None


def _indices(names: list, markers, n: int, who: str) -> np.ndarray:
    """The particle index of each marker name: `markers[name]`, or the name itself as an
    integer when `markers` is None."""
    out = []
    for name in names:
        if markers is None:
            try:
                index = int(str(name))
            except ValueError:
                raise ValueError(
                    f"{who}: marker {name!r} is not a particle index; pass markers={{name: index}} to map names to particles"
                ) from None
        else:
            if not isinstance(markers, Mapping):
                raise ValueError(f"{who}: markers must be a mapping from marker name to particle index, got {type(markers).__name__}")
            if str(name) not in markers:
                raise ValueError(f"{who}: marker {name!r} of the file is not in markers (it maps {sorted(markers)})")
            index = markers[str(name)]
            if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
                raise ValueError(f"{who}: markers[{name!r}] must be an integer particle index, got {index!r}")
        if not 0 <= int(index) < n:
            raise ValueError(f"{who}: marker {name!r} is particle {int(index)}, outside 0..{n - 1} for {n} particles")
        out.append(int(index))
    seen = {}
    for name, index in zip(names, out):
        if index in seen:
            raise ValueError(f"{who}: markers {seen[index]!r} and {name!r} are both particle {index}")
        seen[index] = name
    return np.asarray(out, int)


def _assemble(t, pos, names, particles, markers, length_unit, time_unit, t0, t1, who, dtype=np.float64):
    """From file values `t` `(T,)`, `pos` `(T, M, d)` (NaN missing) to SI times, positions
    `(T, N, d)` and mask `(T, N)`, checked."""
    n, d = _size(particles, who)
    if d is not None and pos.shape[2] != d:
        raise ValueError(f"{who}: the file has {pos.shape[2]}-D positions, the particles are {d}-D")
    if t.shape[0] == 0:
        raise ValueError(f"{who}: the file has no frames")
    if not np.all(np.isfinite(t)):
        k = int(np.argmin(np.isfinite(t)))
        raise ValueError(f"{who}: time of frame {k} is missing or not finite")
    if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
        k = int(np.argmin(np.diff(t) > 0)) + 1
        raise ValueError(f"{who}: times must be strictly increasing; frame {k} at {t[k]} follows {t[k - 1]}")
    if np.any(np.isinf(pos)):
        raise ValueError(f"{who}: positions must be finite or missing (found inf)")
    index = _indices(names, markers, n, who)
    t = t * _factor(time_unit, TIME_UNITS, f"{who}: time_unit")
    pos = pos * _factor(length_unit, LENGTH_UNITS, f"{who}: length_unit")
    # Compared in the file's precision: float32 times of 0.2 s are not after t1 = 0.2 s.
    lo = float(t0)
    if t[0].astype(dtype) < np.asarray(lo, dtype):
        raise ValueError(f"{who}: the first time {t[0]} s is before t0 = {lo} s, outside the simulated window")
    if t1 is not None and t[-1].astype(dtype) > np.asarray(t1, dtype):
        raise ValueError(f"{who}: the last time {t[-1]} s is after t1 = {float(t1)} s, outside the simulated window")
    seen = ~np.any(np.isnan(pos), axis=-1)  # (T, M)
    if not seen.any():
        raise ValueError(f"{who}: every sample is missing")
    x = np.zeros((t.shape[0], n, pos.shape[2]))
    mask = np.zeros((t.shape[0], n), bool)
    x[:, index] = np.where(seen[..., None], pos, 0.0)
    mask[:, index] = seen
    return t, x, mask


def read_csv(path, particles, *, markers, time_column, length_unit, time_unit, t0, t1, delimiter):
    who = f"Observations.from_csv({str(path)!r})"
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"{who}: no such file")
    with open(path, newline="") as f:
        rows = [(k, row) for k, row in enumerate(csv.reader(f, delimiter=delimiter), start=1)
                if row and not row[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{who}: the file is empty")
    (_, head), body = rows[0], rows[1:]
    head = [h.strip() for h in head]
    if time_column not in head:
        raise ValueError(f"{who}: no time column {time_column!r} in the header {head}")
    names, columns = [], {}
    for j, h in enumerate(head):
        if j == head.index(time_column):
            continue
        name, _, axis = h.rpartition("_")
        if not name or axis not in _AXES:
            raise ValueError(f"{who}: header column {h!r} is not <marker>_x, <marker>_y or <marker>_z")
        if (name, axis) in columns:
            raise ValueError(f"{who}: header column {h!r} appears twice")
        if name not in names:
            names.append(name)
        columns[name, axis] = j
    axes = sorted({a for _, a in columns}, key=_AXES.index)
    d = len(axes)
    if axes != list(_AXES[:d]):
        raise ValueError(f"{who}: the axes must be x, (x, y) or (x, y, z); the header has {axes}")
    for name in names:
        if [a for a in _AXES[:d] if (name, a) in columns] != list(_AXES[:d]):
            raise ValueError(f"{who}: marker {name!r} lacks some of the columns {[f'{name}_{a}' for a in _AXES[:d]]}")
    t = np.empty(len(body))
    pos = np.empty((len(body), len(names), d))
    tj = head.index(time_column)
    for i, (line, row) in enumerate(body):
        if len(row) != len(head):
            raise ValueError(f"{who}: line {line} has {len(row)} cells, the header {len(head)} (a ragged file)")
        t[i] = _cell(row[tj], line, time_column, who)
        for m, name in enumerate(names):
            for a, axis in enumerate(_AXES[:d]):
                pos[i, m, a] = _cell(row[columns[name, axis]], line, f"{name}_{axis}", who)
    return _assemble(t, pos, names, particles, markers, length_unit, time_unit, t0, t1, who)


def _cell(text: str, line: int, column: str, who: str) -> float:
    text = text.strip()
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{who}: line {line}, column {column!r}: {text!r} is not a number") from None


def read_npz(path, particles, *, markers, length_unit, time_unit, t0, t1):
    who = f"Observations.from_npz({str(path)!r})"
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"{who}: no such file")
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        if not {"t", "x"} <= keys:
            raise ValueError(f"{who}: expected arrays 't' (T,) and 'x' (T, M, d) (and optionally 'markers' (M,)), the file has {sorted(keys)}")
        dtype = data["t"].dtype if data["t"].dtype.kind == "f" else np.float64
        t, pos = np.asarray(data["t"], float), np.asarray(data["x"], float)
        names = list(data["markers"]) if "markers" in keys else None
    if t.ndim != 1:
        raise ValueError(f"{who}: 't' must have shape (T,), got {t.shape}")
    if pos.ndim != 3 or pos.shape[0] != t.shape[0] or not 1 <= pos.shape[2] <= 3:
        raise ValueError(f"{who}: 'x' must have shape (T, M, d) with T = {t.shape[0]} and d in 1..3, got {pos.shape}")
    if names is None:
        names = [str(k) for k in range(pos.shape[1])]
    elif len(names) != pos.shape[1]:
        raise ValueError(f"{who}: 'markers' names {len(names)} markers, 'x' holds {pos.shape[1]}")
    names = [str(n) for n in names]
    return _assemble(t, pos, names, particles, markers, length_unit, time_unit, t0, t1, who, dtype)
