"""Batches across devices: a parameter sweep or a set of initial states split over every device."""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec


def sharded_map(fn: Callable, *batched, devices=None):
    """`jax.vmap(fn)(*batched)`, with the batch split across `devices` (default: all of
    `jax.devices()`) by `jax.shard_map`: each device runs `fn` on its own slice, with no
    communication, and the results are gathered into one batch.

    **Arguments:**

    - `fn`: a function of one batch element of each argument (any pytrees of arrays), e.g.
        `lambda k: jp.simulate(with_stiffness(k), p, t1=1.0, dt=1e-3).x[-1]`.
    - `*batched`: pytrees whose array leaves share a leading batch axis of size `B`. `B` need
        not divide the device count: the batch is padded with copies of its first element and
        the padding dropped from the result.
    - `devices`: a sequence of devices; default all. On several hosts (after
        `jax.distributed.initialize()`), `jax.devices()` lists every host's devices, and the
        same call splits the batch across all of them.

    **Returns:** `fn`'s outputs stacked along a leading axis of size `B`, as `jax.vmap` would.
    """
    devices = list(jax.devices() if devices is None else devices)
    leaves = jax.tree_util.tree_leaves(batched)
    if not leaves:
        raise ValueError("sharded_map: no batched arrays given")
    sizes = {np.shape(a)[0] if np.ndim(a) else None for a in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"sharded_map: every batched leaf needs the same leading batch axis, got sizes {sorted(map(str, sizes))}")
    b = sizes.pop()
    if b == 0:
        raise ValueError("sharded_map: the batch is empty")
    k = len(devices)
    pad = (-b) % k
    if pad:
        batched = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), batched)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    spec = PartitionSpec("batch")
    if hasattr(jax, "shard_map"):
        # check_vma=False: with the varying-axis checks on (jax 0.10), a diffrax solve inside
        # shard_map returned wrong numbers (0.7 m off on a rope); without them it matches vmap.
        mapped = jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
        out = _across_processes(mapped, batched, mesh, spec) if _spans_processes(devices) else mapped(*batched)
    else:  # older jax: let GSPMD partition the vmapped computation along the sharded batch
        sharding = jax.sharding.NamedSharding(mesh, spec)
        out = jax.jit(jax.vmap(fn), out_shardings=sharding)(*jax.device_put(batched, sharding))
    return jax.tree_util.tree_map(lambda a: a[:b], out) if pad else out


def _spans_processes(devices) -> bool:
    return len({d.process_index for d in devices}) > 1


def _across_processes(mapped, batched, mesh, spec):
    """`mapped` (the jitted `shard_map`) over devices of several processes (hosts). Every
    process holds the whole batch (each runs the same script); each builds the global batch from
    it, runs its own devices' slices, and gathers every slice back, so that each process gets
    the whole result, as on one host."""
    from jax.experimental import multihost_utils

    sharding = jax.sharding.NamedSharding(mesh, spec)

    def global_array(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    out = mapped(*jax.tree_util.tree_map(global_array, batched))
    return jax.tree_util.tree_map(jnp.asarray, multihost_utils.process_allgather(out, tiled=True))
