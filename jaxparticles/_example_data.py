"""The example data files shipped with the package (`jaxparticles/data/`)."""

import pathlib

_DATA = pathlib.Path(__file__).resolve().parent / "data"


def example_data(name: str) -> pathlib.Path:
    """The path of an example data file shipped with jaxparticles.

    - `"cloth_markers.csv"`: six tracked markers on a 4 × 4 cloth (0.3 m, 0.1 kg) released
        from rest, hung from its two top corners: 30 frames over 1 s, positions in mm with
        1 mm noise, some samples lost. Synthetic: made by `experiments/make_cloth_markers.py`
        from a reference solve with springs of 50 N/m and 0.05 N·s/m.
    """
    path = _DATA / name
    if not path.is_file():
        known = sorted(p.name for p in _DATA.iterdir() if p.is_file())
        raise ValueError(f"example_data: no file {name!r}; the examples are {known}")
    return path
