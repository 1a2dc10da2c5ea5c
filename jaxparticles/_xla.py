"""XLA:CPU settings jaxparticles needs to be fast, applied only where the user has not decided.

On jaxlib 0.10, XLA:CPU's YNNPACK fusions make particle workloads (gathers, scalar scatters and
elementwise spring math over 10^3-10^6 elements) slower (compare
`JAXPARTICLES_XLA_DEFAULTS=0 python benchmarks/benchmark.py` with the default run). The flag
changes how XLA:CPU fuses, not what it computes, and applies to the whole process: other JAX
code in it runs without those fusions too (dense linear algebra on CPU may then be slower).
`import jaxparticles` therefore appends `--xla_cpu_experimental_ynn_fusion_type=` (turning
them off) to `XLA_FLAGS`, unless

- `XLA_FLAGS` already sets `xla_cpu_experimental_ynn_fusion_type` (the user's value is kept),
- `JAXPARTICLES_XLA_DEFAULTS=0` is set in the environment,
- jaxlib is older than 0.10 (where the flag may not exist: XLA aborts on an unknown flag), or
- JAX has already started its backends (XLA reads the flags once; a warning says how to
  get the fast setting: import jaxparticles first, or set the flag yourself).
"""

import os
import warnings

FLAG = "--xla_cpu_experimental_ynn_fusion_type="
NAME = "xla_cpu_experimental_ynn_fusion_type"


def _jaxlib_version():
    try:
        import jaxlib

        return tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except Exception:  # pragma: no cover - an unusual jaxlib
        return (0, 0)


def configure() -> str:
    """Apply the defaults; returns what happened (`"set"`, `"user"`, `"opted out"`, `"old jaxlib"`,
    `"too late"`), which [`jaxparticles.show_config`][] prints."""
    flags = os.environ.get("XLA_FLAGS", "")
    if NAME in flags:
        return "user"
    if os.environ.get("JAXPARTICLES_XLA_DEFAULTS", "1") == "0":
        return "opted out"
    if _jaxlib_version() < (0, 10):
        return "old jaxlib"
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        import jax

        if jax.default_backend() == "cpu":
            warnings.warn(
                "jaxparticles was imported after JAX started its CPU backend, so XLA:CPU's YNNPACK "
                "fusions stay on (slower for particle systems; the speed guide measures it). Import "
                f"jaxparticles before running any JAX code, or set XLA_FLAGS={FLAG} yourself.",
                stacklevel=3,
            )
        return "too late"
    os.environ["XLA_FLAGS"] = (flags + " " + FLAG).strip()
    return "set"


STATUS = "not configured"


def apply() -> None:
    """`configure()`, remembering what happened in `STATUS`."""
    global STATUS
    STATUS = configure()
