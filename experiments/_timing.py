"""Timing and memory for the experiments: best-of-n wall time, XLA's planned peak memory."""

import time

import jax


def best_time(f, *args, repeats=3):
    """The best of `repeats` wall times (s) of `f(*args)`, after one warm-up call (compilation)."""
    return interleaved_best_times({"f": lambda: f(*args)}, repeats)["f"]


def interleaved_best_times(calls, repeats=5):
    """The best of `repeats` wall times (s) of each zero-argument `calls[name]()`, after one
    warm-up call each, taken round-robin (one call of each per round): a machine whose speed
    drifts during the run then biases no row against another."""
    for call in calls.values():
        jax.block_until_ready(call())
    best = {name: float("inf") for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(call())
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def peak_mib(compiled):
    """XLA's buffer assignment for a compiled function: temporaries + arguments + outputs (MiB)."""
    m = compiled.memory_analysis()
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20


def cpu_model() -> str:
    """The CPU's model name (Linux: `/proc/cpuinfo`) and its core count, for a benchmark's header."""
    import os
    import platform

    name = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            name = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{name}, {os.cpu_count()} cores"
