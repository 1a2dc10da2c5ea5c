"""Which pairs each particle belongs to: gather tables that replace the pair force's scatter."""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._validation import concrete


class PairIncidence(eqx.Module):
    """The pairs of a pair interaction grouped by particle, as two gather tables.

    `first[k, q]` is the index of the `k`-th pair whose first end (`pairs[:, 0]`) is particle
    `q`, `second[k, q]` the same for the second end; unused slots hold `S` (the number of
    pairs), which reads an appended zero. Within a particle the pairs keep their order in
    `pairs`, so the sums below add in the same order as a `segment_sum` over the pairs.

    Adding per-pair values into their particles then needs no scatter: each particle gathers
    its own pairs (`accumulate`), a gather, where a segment sum is a scatter (slow on XLA:CPU;
    `benchmarks/benchmark.py` times both).

    Built from concrete `pairs` `(S, 2)` outside `jit` (`PairIncidence.build`); the tables are
    integer arrays of shapes `(K1, N')` and `(K2, N')`, `K` the largest number of pairs at one
    end of a particle and `N' = max(pairs) + 1`.
    """

    first: Int[Array, "K1 N"]
    second: Int[Array, "K2 N"]

    @classmethod
    def build(cls, pairs) -> "PairIncidence | None":
        """The tables for concrete integer `pairs` `(S, 2)` (NumPy), or `None` when `pairs` is
        traced (its values are needed to build them)."""
        p = concrete(pairs)
        if p is None:
            return None
        p = p.astype(np.int64).reshape(-1, 2)
        n = _particle_count(p)
        return cls(_table(p[:, 0], n), _table(p[:, 1], n))

    @property
    def n(self) -> int:
        """Number of particles the tables cover, `max(pairs) + 1`."""
        return self.first.shape[1]

    def accumulate(self, a: Float[Array, "S d"], n: int) -> Float[Array, "N d"]:
        """`f[pairs[s, 1]] += a[s]`, `f[pairs[s, 0]] -= a[s]` for every pair `s`, into `n >=
        self.n` particles: each particle sums its pairs' values, per component."""
        return self.accumulate_by_component(a.T, n)

    def accumulate_by_component(self, a: Float[Array, "d S"] | Sequence[Float[Array, " S"]], n: int) -> Float[Array, "N d"]:
        """`accumulate` of per-pair values laid out components-first: a `(d, S)` array or a
        sequence of `d` rows `(S,)` (each particle gathers from contiguous rows: how `System`
        adds its pair forces).

        Each row gets its own appended zero, so XLA:CPU computes each row's values in a kernel of
        their own, split evenly over its threads; one padded `(d, S + 1)` block would be split
        along its `d` rows (2:1 for 3 components on two threads)."""
        zero = jnp.zeros((1,), a[0].dtype)
        rows = [jnp.concatenate([row, zero]) for row in a]
        f = jnp.stack([jnp.sum(row[self.second], 0) - jnp.sum(row[self.first], 0) for row in rows], axis=1)
        return jnp.pad(f, ((0, n - self.n), (0, 0))) if n > self.n else f

    def mismatch(self, pairs) -> str | None:
        """Why these tables are not those of the concrete `pairs` (e.g. `pairs` was replaced with
        `eqx.tree_at` after the tables were built), or `None` if they are. O(S), NumPy."""
        p, first, second = concrete(pairs), concrete(self.first), concrete(self.second)
        if p is None or first is None or second is None:
            return None
        p = p.reshape(-1, 2)
        for col, table in ((0, first), (1, second)):
            used = table < p.shape[0]
            s = table[used]
            owner = np.broadcast_to(np.arange(table.shape[1]), table.shape)[used]
            ok = (s.size == p.shape[0] and table.shape[1] == _particle_count(p)
                  and np.all(p[s, col] == owner) and np.all(np.bincount(s, minlength=p.shape[0]) == 1))
            if not ok:
                return "the incidence tables do not match the pairs (were the pairs replaced after construction?)"
        return None


def _particle_count(pairs: np.ndarray) -> int:
    """Particles the tables of concrete `pairs` `(S, 2)` cover: `max(pairs) + 1` (0 for none)."""
    return int(pairs.max()) + 1 if pairs.size else 0


def _table(ends: np.ndarray, n: int) -> np.ndarray:
    """`(K, n)` table: column `q` lists, in order, the indices of the pairs whose end is `q`."""
    s = ends.shape[0]
    counts = np.bincount(ends, minlength=n)
    k = int(counts.max()) if n else 0
    order = np.argsort(ends, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(s) - starts[ends[order]]
    table = np.full((k, n), s, np.int32)
    table[rank, ends[order]] = order
    return table
