"""Batches across processes: two processes on this machine joined by `jp.initialize_hosts`
(a loopback coordinator, two CPU devices each), `jp.sharded_map` over all four devices against
`jax.vmap` on one process; and the failures (a coordinator that is not there, processes that
never join, a process that dies) ending with an error in bounded time."""

import json
import os
import socket
import subprocess
import sys
import textwrap
import time

_WORKER = textwrap.dedent("""
    import json, os, sys
    import jaxparticles as jp
    process_id, address, mode = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    # (failures are waited for: a short timeout keeps those tests short; the processes of "die"
    # start together and must both join before one of them dies)
    jp.initialize_hosts(address, num_processes=2, process_id=process_id, timeout={"map": 60, "die": 8}.get(mode, 3))
    import equinox as eqx, jax, jax.numpy as jnp
    if mode == "die" and process_id == 1:
        os._exit(3)  # gone without a word, after joining
    p, system = jp.scenes.rope(n=8, stiffness=300.0, damping=0.4)
    ks = jnp.linspace(100.0, 600.0, 6)  # 6 parameter sets on 4 devices: padded
    def final(k):
        return jp.simulate(eqx.tree_at(lambda s: s.forces[1].stiffness, system, k), p, t1=0.5, dt=1e-3).x[-1]
    sharded = jp.sharded_map(final, ks)
    plain = jax.vmap(final)(ks)
    print(json.dumps({"devices": len(jax.devices()), "local": jax.local_device_count(),
                      "shape": list(sharded.shape), "max_diff": float(jnp.max(jnp.abs(sharded - plain))),
                      "scale": float(jnp.max(jnp.abs(plain)))}))
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(process_ids, mode):
    """Start worker processes (two CPU devices each, XLA's default flags) on one loopback
    coordinator address; returns the `Popen`s."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    address = f"127.0.0.1:{_free_port()}"
    return [subprocess.Popen([sys.executable, "-c", _WORKER, str(i), address, mode], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for i in process_ids]


def _finish(procs, limit):
    """Wait for every process, at most `limit` seconds in all (then kill the rest and fail)."""
    start, outs = time.monotonic(), []
    for proc in procs:
        try:
            outs.append(proc.communicate(timeout=max(1.0, limit - (time.monotonic() - start))))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise AssertionError(f"a process still ran after {limit} s: a hang") from None
    return outs, time.monotonic() - start


def test_sharded_map_across_two_processes_equals_vmap_on_one():
    procs = _start([0, 1], "map")
    outs, _ = _finish(procs, 240)
    for proc, (out, err) in zip(procs, outs):
        assert proc.returncode == 0, err[-3000:]
        result = json.loads(out.strip().splitlines()[-1])
        assert result["devices"] == 4 and result["local"] == 2  # both processes' devices
        assert result["shape"] == [6, 8, 2]
        assert result["max_diff"] <= 1e-6 * result["scale"]


def test_a_coordinator_that_is_not_there_is_a_clear_error_in_bounded_time():
    # Process 1 of 2 starts; process 0, which would run the coordinator, never does.
    procs = _start([1], "alone")
    ((_, err),), elapsed = _finish(procs, 120)
    assert procs[0].returncode != 0
    assert "RuntimeError: initialize_hosts: process 1 of 2 could not reach the coordinator at 127.0.0.1:" in err, err[-3000:]


def test_processes_that_never_join_end_the_coordinator_in_bounded_time():
    # Process 0 of 2 starts (and runs the coordinator); process 1 never comes: JAX ends it
    # after the timeout, and the log says what it waited for.
    procs = _start([0], "alone")
    ((_, err),), elapsed = _finish(procs, 120)
    assert procs[0].returncode != 0
    assert "initialize_hosts: process 0 waits up to 3 s for 2 processes" in err and "DEADLINE_EXCEEDED" in err, err[-3000:]


def test_a_process_that_dies_ends_the_other_with_an_error_in_bounded_time():
    procs = _start([0, 1], "die")
    outs, elapsed = _finish(procs, 180)
    assert procs[1].returncode == 3
    assert procs[0].returncode != 0, outs[0][1][-3000:]


def test_the_calibration_draws_split_across_two_processes_give_the_one_process_table(tmp_path):
    # The documented example: experiments/calibration.py with --hosts fits half of the draws in
    # each process and prints the table of all of them, the numbers of one process fitting all.
    root = os.path.join(os.path.dirname(__file__), "..", "experiments")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    command = [sys.executable, "calibration.py", "--draws", "4", "--out", str(tmp_path)]
    address = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(command + ["--hosts", address, "--num-processes", "2", "--process-id", str(i)], cwd=root,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    procs.append(subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs, _ = _finish(procs, 300)
    table = lambda out: [line for line in out.splitlines() if line.split()[:1] in (["stiffness"], ["damping"], ["drag"])]
    tables = [table(out) for out, _ in outs]
    assert len(tables[2]) == 3, outs[2][1][-3000:]
    assert tables[0] == tables[2] and tables[1] == tables[2], (tables, outs[0][1][-2000:])
