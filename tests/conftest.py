import os
import pathlib
import sys

import jax
import pytest

# Most of the suite's time is XLA compiling many small programs once each. The tests compile at
# XLA's default optimisation level, as users' programs do: with `jax_disable_most_optimizations`
# (backend optimisation level 0) XLA:CPU computed wrong motion for two programs the suite checks
# against runs that must agree, `tests/test_solver_matrix.py`'s chunked solve with projected hard
# constraints (0.4 m off after two chunks; with the elemental emitters below) and its hard-contact
# lattice (particles 1 m off, lost pairs reported; with the fusion emitters), where the default
# level and eager evaluation agree to 1e-7.
# XLA:CPU's elemental emitters compile these many small programs faster than its fusion emitters
# (the same operations, differently generated loops; the suite takes about a third less time).
# LLVM's optimisation level 1 (`--xla_backend_optimization_level=1`) would compile the large
# gradient programs about a sixth faster, but float32 results then differ in their last bits
# (the conjugate-gradient tests at the rounding floor, `tests/test_cg.py`, fail): the tests
# compile at XLA's default level, as users' programs do.
# XLA reads the flag when the backend starts, which is after this file is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

# The experiments' problem definitions (`experiments/problems.py`), shared with the tests.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))


@pytest.fixture
def x64():
    """Run a test in float64 (for tests that measure precision: orders, references, gradients)."""
    with jax.enable_x64(True):
        yield


# --- Where the suite's time goes (opt-in): JAXPARTICLES_TEST_TIMES=DIR writes, per xdist worker,
# one JSON line per test with its wall time split into tracing, lowering and XLA compilation, and
# the worker's peak memory so far (MiB).
_TIMES_DIR = os.environ.get("JAXPARTICLES_TEST_TIMES")
if _TIMES_DIR:
    import json
    import resource
    import time

    _events = {"trace": 0.0, "lower": 0.0, "compile": 0.0, "compiles": 0}
    _names = {
        "/jax/core/compile/jaxpr_trace_duration": "trace",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "compile",
    }

    _programs = []  # (name, compile seconds) of every compilation

    def _on_duration(event, duration, **kwargs):
        key = _names.get(event)
        if key is not None:
            _events[key] += duration
            if key == "compile":
                _events["compiles"] += 1
                _programs.append((kwargs.get("fun_name", "?"), round(duration, 4)))

    jax.monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        before = dict(_events)
        _programs.clear()
        start = time.perf_counter()
        yield
        row = {k: _events[k] - before[k] for k in _events}
        row.update(test=item.nodeid, wall=time.perf_counter() - start, programs=list(_programs),
                   peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        pathlib.Path(_TIMES_DIR).mkdir(parents=True, exist_ok=True)
        with open(pathlib.Path(_TIMES_DIR) / f"{worker}.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")


# --- The tests of one file rarely compile a program that another file compiles (sending each file
# to one worker compiles as many programs as spreading its tests: `docs/benchmarks.md`), so
# JAX's caches of traces and compiled programs are emptied where a worker moves on to another
# file. Kept, they hold several GiB per worker by the end of a run (millions of Python objects,
# which every full garbage collection walks). JAXPARTICLES_TEST_KEEP_CACHES=1 keeps them.
_KEEP_CACHES = os.environ.get("JAXPARTICLES_TEST_KEEP_CACHES") == "1"


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    if not _KEEP_CACHES and (nextitem is None or nextitem.module is not item.module):
        jax.clear_caches()
