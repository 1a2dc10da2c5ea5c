"""Saving and loading pytrees (`Particles`, `System`, `Trajectory`, `FitResult`, ...) to one file.

The file is a header followed by equinox's serialised leaves (`eqx.tree_serialise_leaves`: each
array leaf as a NumPy `.npy` record, bit for bit). The header is one line of JSON that records
the jaxparticles version and the tree's *structure*: the type of every node and, for every leaf,
its path, kind, shape and dtype. `load` compares that structure with the `like` tree it is given
before reading a byte of data, so a file is never read into a tree it was not written from: a
mismatch is a `ValueError` naming the first leaf that differs.

Static fields (an index layout stored as static, a solver's settings) are not saved: they come
from `like`, which is why `load` needs one built the same way.
"""

import json
import os
import pathlib
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.tree_util as jtu
import numpy as np

_MAGIC = b"jaxparticles-tree\n"
_FORMAT = 1


def _version() -> str:
    from . import __version__

    return __version__


def _leaf_record(path, leaf) -> dict:
    name = jtu.keystr(path)
    if isinstance(leaf, (jax.Array, np.ndarray, np.generic, jax.ShapeDtypeStruct)):
        return {"path": name, "kind": "array", "shape": list(np.shape(leaf)), "dtype": str(np.dtype(leaf.dtype))}
    if isinstance(leaf, (bool, int, float, complex)):
        return {"path": name, "kind": type(leaf).__name__}
    # Not saved by equinox (a function, a string, ...): taken from `like` on load.
    return {"path": name, "kind": "object", "type": type(leaf).__qualname__}


def _node_types(treedef) -> str:
    """The tree's nodes, e.g. `System(tuple(Gravity(*), Springs(*, *)), ...)`: type names only
    (no module paths, so a file outlives a reorganisation of the package's private modules)."""
    if treedef.num_nodes == 1 and treedef.num_leaves == 1:
        return "*"
    data = treedef.node_data()
    name = "?" if data is None else data[0].__qualname__
    return f"{name}({', '.join(_node_types(c) for c in treedef.children())})"


def structure(tree) -> dict:
    """The header's description of `tree`: node types and, per leaf, path, kind, shape and dtype."""
    leaves, treedef = jtu.tree_flatten_with_path(tree)
    return {"nodes": _node_types(treedef), "leaves": [_leaf_record(p, x) for p, x in leaves]}


def _describe(record: dict) -> str:
    if record["kind"] == "array":
        return f"an array of shape {tuple(record['shape'])} and dtype {record['dtype']}"
    if record["kind"] == "object":
        return f"a {record['type']} (not saved)"
    return f"a Python {record['kind']}"


def save(path, tree, *, metadata: Mapping | None = None) -> pathlib.Path:
    """Save `tree` (any pytree: `Particles`, `System`, `Trajectory`, `FitResult`, a tuple of
    them, ...) to `path`; returns the path.

    Array leaves are stored bit for bit (float32 and float64 alike), with the jaxparticles
    version and the tree's structure; read it back with [`jaxparticles.load`][]. `metadata`: a
    JSON-serialisable mapping stored in the header ([`jaxparticles.saved_header`][] reads it).
    The file is written to a temporary name and renamed, so an interrupted save leaves the old
    file (if any) intact.
    """
    path = pathlib.Path(path)
    header = {"format": _FORMAT, "jaxparticles": _version(), **structure(tree)}
    if metadata is not None:
        header["metadata"] = dict(metadata)
    try:
        line = json.dumps(header).encode() + b"\n"
    except TypeError as e:
        raise ValueError(f"save: metadata must be JSON-serialisable ({e})") from None
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(_MAGIC)
        f.write(line)
        eqx.tree_serialise_leaves(f, tree)
    os.replace(tmp, path)
    return path


def _read_header(f, path) -> dict:
    if f.read(len(_MAGIC)) != _MAGIC:
        raise ValueError(f"load: {path} is not a file written by jaxparticles.save")
    try:
        header = json.loads(f.readline())
    except json.JSONDecodeError:
        raise ValueError(f"load: {path} has a damaged header") from None
    if header.get("format") != _FORMAT:
        raise ValueError(f"load: {path} has format {header.get('format')}, this version reads format {_FORMAT}")
    return header


def saved_header(path) -> dict:
    """The header of a file written by [`jaxparticles.save`][]: `jaxparticles` (the version that
    wrote it), `nodes` and `leaves` (its structure), and `metadata` if any."""
    with open(path, "rb") as f:
        return _read_header(f, path)


def load(path, like):
    """Read a tree saved by [`jaxparticles.save`][] into the structure of `like`.

    `like` is a tree of the same structure: built the same way as the saved one (any values),
    or its shape alone, `eqx.filter_eval_shape(build, ...)`, which allocates nothing. Static
    fields come from `like`. A file whose structure differs from `like`'s (another type of
    node, a leaf of another path, shape or dtype) is a `ValueError` naming the first
    difference; nothing is reinterpreted. A float64 file needs float64 enabled
    (`jax.config.update("jax_enable_x64", True)`) before `like` is built.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"load: no file {path}")
    expected = structure(like)
    with open(path, "rb") as f:
        header = _read_header(f, path)
        _compare(header, expected, path)
        try:
            return eqx.tree_deserialise_leaves(f, like)
        except Exception as e:  # a file cut short (an interrupted copy) or damaged after its header
            raise ValueError(f"load: {path} is truncated or damaged: its header describes "
                             f"{len(header['leaves'])} leaves, but their data could not be read "
                             f"({type(e).__name__})") from None


def _compare(header: dict, expected: dict, path) -> None:
    who = f"load: {path} (saved by jaxparticles {header.get('jaxparticles')})"
    saved, wanted = header["leaves"], expected["leaves"]
    for k, (a, b) in enumerate(zip(saved, wanted)):
        if a["path"] != b["path"]:
            raise ValueError(f"{who} has leaf {k} at {a['path'] or 'the root'}, `like` at {b['path'] or 'the root'}")
        if a != b:
            hint = ""
            if a.get("dtype") == "float64" and b.get("dtype") == "float32":
                hint = "; enable float64 before building `like` to load it"
            raise ValueError(f"{who} holds {_describe(a)} at {a['path'] or 'the root'}, `like` {_describe(b)}{hint}")
    if len(saved) != len(wanted):
        k = min(len(saved), len(wanted))
        first = (f"the file's leaf {k} at {saved[k]['path'] or 'the root'} ({_describe(saved[k])}) is not in `like`"
                 if len(saved) > k else
                 f"`like`'s leaf {k} at {wanted[k]['path'] or 'the root'} ({_describe(wanted[k])}) is not in the file")
        raise ValueError(f"{who} holds {len(saved)} leaves, `like` {len(wanted)}: {first}")
    if header["nodes"] != expected["nodes"]:
        raise ValueError(f"{who} holds a tree of nodes {header['nodes']}, `like` is {expected['nodes']}")
