"""Joining several processes (hosts) into one JAX program, with failures that end in bounded
time: `initialize_hosts`."""

import socket
import sys
import time

import jax


def initialize_hosts(coordinator_address: str, num_processes: int, process_id: int, *, timeout: float = 60.0):
    """Join this process to `num_processes` others as one JAX program
    (`jax.distributed.initialize`), so that `jax.devices()` lists every process's devices and
    [`jaxparticles.sharded_map`][] splits a batch across all of them. Call it first, before any
    other JAX call, in each process, with the same `coordinator_address` and `num_processes`
    and its own `process_id`.

    **Arguments:**

    - `coordinator_address`: `"host:port"` of process 0, which runs the coordinator there (for
        processes on one machine, `"127.0.0.1:port"`).
    - `num_processes`: how many processes join, `>= 1`.
    - `process_id`: this process's index, `0 <= process_id < num_processes`.
    - `timeout` (s): how long to wait for every process to join, and how long a process may go
        silent (a process that died) before the others fail. Default 60.

    **Failures end in bounded time, never hang:**

    - bad arguments are a `ValueError` naming the field;
    - a coordinator that is not reachable within `timeout` is a `RuntimeError` naming the
        address (in every process but 0, which runs it);
    - processes that do not all join within `timeout`: JAX ends the waiting processes
        (`DEADLINE_EXCEEDED`; a line on stderr says what they waited for);
    - a process that dies after joining: JAX ends the others about `timeout` seconds later.
    """
    host, _, port = coordinator_address.rpartition(":") if isinstance(coordinator_address, str) else ("", "", "")
    if not host or not port.isdigit():
        raise ValueError(f"initialize_hosts.coordinator_address: expected 'host:port', got {coordinator_address!r}")
    if not isinstance(num_processes, int) or isinstance(num_processes, bool) or num_processes < 1:
        raise ValueError(f"initialize_hosts.num_processes: expected a positive integer, got {num_processes!r}")
    if not isinstance(process_id, int) or isinstance(process_id, bool) or not 0 <= process_id < num_processes:
        raise ValueError(f"initialize_hosts.process_id: expected an integer in 0..{num_processes - 1}, got {process_id!r}")
    if not timeout > 0:
        raise ValueError(f"initialize_hosts.timeout: expected a time > 0 (s), got {timeout!r}")
    seconds = max(1, int(round(timeout)))
    if process_id != 0:  # the coordinator must be reachable first: a clear error, not JAX's abort
        _wait_for(host, int(port), seconds, coordinator_address, process_id, num_processes)
    # Past this point JAX itself waits for every process (at most `seconds`) and ends this process
    # with DEADLINE_EXCEEDED if they do not all come: say so first, so the log explains it.
    print(f"initialize_hosts: process {process_id} waits up to {seconds} s for {num_processes} processes "
          f"at {coordinator_address}", file=sys.stderr, flush=True)
    try:
        jax.distributed.initialize(coordinator_address, num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=seconds, heartbeat_timeout_seconds=seconds,
                                   shutdown_timeout_seconds=seconds)
    except Exception as error:  # (jaxlib raises its own runtime errors: report them in our words)
        raise RuntimeError(f"initialize_hosts: process {process_id} could not join {num_processes} processes at "
                           f"{coordinator_address}: {type(error).__name__}: {str(error).strip()[:300]}") from error


def _wait_for(host, port, seconds, address, process_id, num_processes):
    """Return once the coordinator's port accepts a connection; `RuntimeError` after `seconds`."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return
        except OSError as error:
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"initialize_hosts: process {process_id} of {num_processes} could not reach the coordinator at "
                    f"{address} within {seconds} s ({error}): is process 0 running there, and is the port "
                    f"reachable from this host?") from None
            time.sleep(0.2)
