"""jaxparticles turns off XLA:CPU's YNNPACK fusions only where the user has not decided."""

import os
import subprocess
import sys

import pytest

# (Read without starting a backend: a user's flag value is theirs, and this jaxlib may reject it.)
_PROBE = "import os, jaxparticles as jp; print(jp._xla.STATUS, '|', os.environ.get('XLA_FLAGS', ''))"


def _run(code, **env):
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXPARTICLES_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-W", "always", "-c", code], env=dict(base, **env), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip(), out.stderr


@pytest.mark.parametrize(
    "env, status, flags",
    [
        ({}, "set", "--xla_cpu_experimental_ynn_fusion_type="),
        ({"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=ynn"}, "user", "--xla_cpu_experimental_ynn_fusion_type=ynn"),
        ({"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}, "set",
         "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type="),
        ({"JAXPARTICLES_XLA_DEFAULTS": "0"}, "opted out", ""),
    ],
)
def test_flag_is_added_only_where_the_user_has_not_decided(env, status, flags):
    out, _ = _run(_PROBE, **env)
    assert out == f"{status} | {flags}".rstrip()


def test_importing_after_the_cpu_backend_started_warns_and_changes_nothing():
    out, err = _run("import jax.numpy as jnp; jnp.ones(2).block_until_ready(); " + _PROBE.replace("import os, ", "import os; import "))
    assert out.startswith("too late |") and "YNNPACK" in err


def test_show_config_names_the_versions_and_the_flags():
    out, _ = _run("import jaxparticles as jp; jp.show_config()")
    for word in ("jaxparticles", "jax ", "diffrax", "backend", "float64", "XLA_FLAGS", "XLA defaults  set"):
        assert word in out
