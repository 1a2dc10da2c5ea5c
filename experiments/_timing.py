"""Timing and memory for the experiments: best-of-n wall time, XLA's planned peak memory."""

import time

import jax


def best_time(f, *args, repeats=3):
    """The best of `repeats` wall times (s) of `f(*args)`, after one warm-up call (compilation)."""
    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def peak_mib(compiled):
    """XLA's buffer assignment for a compiled function: temporaries + arguments + outputs (MiB)."""
    m = compiled.memory_analysis()
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20
