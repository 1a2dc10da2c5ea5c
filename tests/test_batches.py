"""Batches: vmap over parameters and initial states; the same batch sharded over 4 devices."""

import json
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxparticles as jp


def _oscillators():
    # One free particle on a zero-rest-length damped spring to a pinned anchor, in 1-D:
    # x'' = -(k x + c x')/m, whose closed form is a decaying cosine.
    p = jp.Particles(jnp.array([[0.0], [1.0]]), m=jnp.array([1.0, 2.0]), pinned=[0])
    system = jp.System([jp.Springs(jnp.array([[0, 1]]), 50.0, 0.4)])
    return p, system


def _closed_form(k, c, x0, v0, m, t):
    gamma, w = c / (2 * m), np.sqrt(k / m - (c / (2 * m)) ** 2)
    return np.exp(-gamma * t) * (x0 * np.cos(w * t) + (v0 + gamma * x0) / w * np.sin(w * t))


def test_vmap_over_parameters_and_initial_states_matches_the_closed_form(x64):
    p, system = _oscillators()
    ks = jnp.array([20.0, 50.0, 80.0])
    v0s = jnp.array([-1.0, 0.0, 2.0])

    def final(k, v0):
        s = eqx.tree_at(lambda s: s.forces[0].stiffness, system, k)
        q = jp.Particles(p.x, p.v.at[1, 0].set(v0), p.m, p.pinned)
        return jp.simulate(s, q, t1=1.0, dt=1e-4, solver=jp.VelocityVerlet()).x[-1, 1, 0]

    got = jax.vmap(final)(ks, v0s)
    expected = [_closed_form(float(k), 0.4, 1.0, float(v), 2.0, 1.0) for k, v in zip(ks, v0s)]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # the batch equals the one-by-one solves
    np.testing.assert_allclose(got, [final(k, v) for k, v in zip(ks, v0s)], rtol=1e-12)


def test_sharded_map_on_one_device_equals_vmap():
    p, system = _oscillators()
    ks = jnp.array([20.0, 50.0, 80.0])
    final = lambda k: jp.simulate(eqx.tree_at(lambda s: s.forces[0].stiffness, system, k), p, t1=1.0, dt=1e-3).x[-1]
    np.testing.assert_allclose(jp.sharded_map(final, ks), jax.vmap(final)(ks), rtol=1e-6)
    with pytest.raises(ValueError, match="leading batch axis"):
        jp.sharded_map(lambda a, b: a, jnp.zeros(3), jnp.zeros(4))


_SCRIPT = textwrap.dedent("""
    import json
    import equinox as eqx, jax, jax.numpy as jnp, numpy as np
    import jaxparticles as jp
    p, system = jp.scenes.rope(n=8, stiffness=300.0, damping=0.4)
    ks = jnp.linspace(100.0, 600.0, 6)          # 6 parameter sets on 4 devices: padded
    v0 = jnp.linspace(-1.0, 1.0, 6)
    def final(k, v):
        s = eqx.tree_at(lambda s: s.forces[1].stiffness, system, k)
        q = jp.Particles(p.x, p.v.at[-1, 1].set(v), p.m, p.pinned)
        return jp.simulate(s, q, t1=0.5, dt=1e-3).x[-1]
    sharded = jp.sharded_map(final, ks, v0)
    plain = jax.vmap(final)(ks, v0)
    print(json.dumps({"devices": len(jax.devices()), "shape": list(sharded.shape),
                      "max_diff": float(jnp.max(jnp.abs(sharded - plain))),
                      "scale": float(jnp.max(jnp.abs(plain)))}))
""")


def test_sharded_batch_over_four_devices_gives_the_unsharded_numbers(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4 and result["shape"] == [6, 8, 2]
    assert result["max_diff"] <= 1e-6 * result["scale"]
