"""Several processes (one or more hosts) with JAX's multi-controller runtime (docs/distributed.md).

    from cfgdp_jax import distributed
    distributed.initialize("auto")   # before the first jax computation; a no-op for one process
    distributed.process_index(), distributed.process_count()
    distributed.allgather(x)         # [process_count, *x.shape], every process's x, on every process
    distributed.launch_local(argv, n)   # `cfgdp <argv>` as n processes on 127.0.0.1

`train.distributed=auto` (the default) reads the environment, in this order:
- CFGDP_COORDINATOR (host:port of process 0), CFGDP_NUM_PROCESSES, CFGDP_PROCESS_ID: explicit
  (what `train.processes=N` sets in the processes it launches; any launcher can set them);
- SLURM (SLURM_JOB_ID with SLURM_NTASKS > 1) or Open MPI (OMPI_COMM_WORLD_SIZE > 1):
  `jax.distributed.initialize()`'s own cluster detection (coordinator, count and id from the
  scheduler's variables; on SLURM, process 0's node at a port derived from the job id);
- nothing of these: one process, jax.distributed is not started.
`train.distributed=off` never starts it. CPU processes exchange data through gloo
(`jax_cpu_collectives_implementation`); GPUs through NCCL (jax's default).

A process that dies stops the others: a collective with a dead peer fails at once (gloo: the
connection resets), and the coordination service marks a process without heartbeats for
HEARTBEAT_TIMEOUT_S as failed and terminates the others (exit code 134 from its abort);
`launch_local` also ends the other processes once one exits with an error.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from typing import Mapping, NamedTuple, Sequence

_log = logging.getLogger(__name__)

MODES = ("auto", "off")  # train.distributed
ENV_COORDINATOR = "CFGDP_COORDINATOR"
ENV_NUM_PROCESSES = "CFGDP_NUM_PROCESSES"
ENV_PROCESS_ID = "CFGDP_PROCESS_ID"
HEARTBEAT_TIMEOUT_S = 30  # a process silent this long counts as dead (jax's default: 100 s)
INIT_TIMEOUT_S = 300  # how long process 0 waits for the others to join
STOP_GRACE_S = 5.0  # launch_local: SIGTERM (jax.distributed takes it as a preemption notice), then SIGKILL


class Cluster(NamedTuple):
    """How to start jax.distributed: explicit values, or None each for jax's own detection."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    source: str  # "CFGDP_*", "SLURM", "Open MPI"


def cluster_from_env(env: Mapping[str, str] | None = None) -> Cluster | None:
    """The cluster the environment describes (module doc), or None for a single process.
    ValueError naming the variable for an incomplete or malformed explicit setting."""
    env = os.environ if env is None else env
    explicit = {k: env.get(k, "").strip() for k in (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)}
    if any(explicit.values()):
        missing = [k for k, v in explicit.items() if not v]
        if missing:
            raise ValueError(f"{', '.join(missing)}: not set, but {', '.join(k for k, v in explicit.items() if v)} "
                             f"is (a multi-process run needs all three)")
        try:
            n, i = int(explicit[ENV_NUM_PROCESSES]), int(explicit[ENV_PROCESS_ID])
        except ValueError:
            raise ValueError(f"{ENV_NUM_PROCESSES}={explicit[ENV_NUM_PROCESSES]!r}, {ENV_PROCESS_ID}="
                             f"{explicit[ENV_PROCESS_ID]!r}: must be integers") from None
        if n < 1 or not 0 <= i < n:
            raise ValueError(f"{ENV_PROCESS_ID}={i} of {ENV_NUM_PROCESSES}={n}: need 0 <= id < count")
        if ":" not in explicit[ENV_COORDINATOR]:
            raise ValueError(f"{ENV_COORDINATOR}={explicit[ENV_COORDINATOR]!r}: must be host:port")
        return None if n == 1 else Cluster(explicit[ENV_COORDINATOR], n, i, "CFGDP_*")
    if env.get("SLURM_JOB_ID") and _int(env.get("SLURM_NTASKS") or env.get("SLURM_NPROCS")) > 1:
        return Cluster(None, None, None, "SLURM")
    if _int(env.get("OMPI_COMM_WORLD_SIZE")) > 1:
        return Cluster(None, None, None, "Open MPI")
    return None


def _int(s) -> int:
    try:
        return int(str(s).strip())
    except ValueError:
        return 0


_STARTED: Cluster | None = None


def initialize(mode: str = "auto", env: Mapping[str, str] | None = None) -> bool:
    """Start jax.distributed as the environment describes (mode "auto"), or not ("off"). Must
    run before the first jax computation of the process; a second call does nothing. True when
    this process is one of several."""
    global _STARTED
    if mode not in MODES:
        raise ValueError(f"distributed mode {mode!r}: must be one of {', '.join(MODES)}")
    if _STARTED is not None:
        return True
    cluster = cluster_from_env(env) if mode == "auto" else None
    if cluster is None:
        return False
    import jax

    # CPU processes all-reduce through gloo (without it, a CPU computation across processes fails)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(cluster.coordinator, cluster.num_processes, cluster.process_id,
                               initialization_timeout=INIT_TIMEOUT_S,
                               heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S)
    _STARTED = cluster
    _log.info(f"jax.distributed ({cluster.source}): process {jax.process_index()} of "
              f"{jax.process_count()}, {jax.local_device_count()} local / {jax.device_count()} devices")
    return True


def started() -> bool:
    """Whether initialize() started jax.distributed in this process."""
    return _STARTED is not None


def exit_now(code: int) -> None:
    """End this process of a multi-process run with `code` at once. A normal exit waits in
    jax.distributed's shutdown barrier for the other processes (up to 5 min), while they wait
    for this one in their next collective: after an error, the others should see it die."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def process_index() -> int:
    import jax

    return int(jax.process_index())


def process_count() -> int:
    import jax

    return int(jax.process_count())


def is_writer() -> bool:
    """Whether this process writes the files of a run (process 0 alone)."""
    return process_index() == 0


def allgather(x):
    """Every process's numpy array `x` (same shape and dtype on all), stacked on a new leading
    axis [process_count, ...] in process order; every process must call it."""
    import numpy as np

    x = np.asarray(x)
    if process_count() == 1:
        return x[None]
    from jax.experimental import multihost_utils

    # as bytes: jax (without x64) would turn float64 / int64 into 32 bits on the way
    raw = np.ascontiguousarray(x).reshape(-1).view(np.uint8)
    g = np.asarray(multihost_utils.process_allgather(raw, tiled=False))
    return np.ascontiguousarray(g).view(x.dtype).reshape(len(g), *x.shape)


def allgather_json(obj) -> list:
    """Every process's JSON-able `obj`, in process order (floats round-trip exactly)."""
    import json

    import numpy as np

    if process_count() == 1:
        return [obj]
    raw = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    n = allgather(np.array([len(raw)], np.int64))[:, 0]
    g = allgather(np.concatenate([raw, np.zeros(int(n.max()) - len(raw), np.uint8)]))
    return [json.loads(g[i, :n[i]].tobytes().decode()) for i in range(len(g))]


def barrier(name: str) -> None:
    """Wait until every process got here (a no-op on one)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def fetch(tree):
    """Host numpy copies of a tree of jax arrays that each process holds whole (replicated
    over all processes' devices: training state, metrics): `jax.device_get` on one process;
    the local copy on several (a global array is not fully addressable there)."""
    import jax
    import numpy as np

    if process_count() == 1:
        return jax.device_get(tree)

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.sharding.is_fully_replicated:
                raise ValueError(f"fetch: a {x.shape} array split over processes")
            return np.asarray(x.addressable_data(0))
        return jax.device_get(x)

    return jax.tree_util.tree_map(one, tree)


# ----------------------------------------------------------------------------------------------
# Local processes (train.processes=N)
# ----------------------------------------------------------------------------------------------


def launched() -> bool:
    """Whether this process is one of those that launch_local (or another launcher) started."""
    return bool(os.environ.get(ENV_PROCESS_ID, "").strip())


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def launch_local(argv: Sequence[str], num_processes: int, *, env: Mapping[str, str] | None = None,
                 poll_s: float = 0.2) -> int:
    """Run `python -m cfgdp_jax.cli <argv>` as `num_processes` processes on this machine, with
    the CFGDP_* variables of a cluster on 127.0.0.1 (each process starts jax.distributed from
    them, the same code path as SLURM). Waits for all; the first to exit with an error ends the
    others (SIGTERM, SIGKILL after STOP_GRACE_S) and its code is returned; 0 when all succeed."""
    base = dict(os.environ if env is None else env)
    base[ENV_COORDINATOR] = f"127.0.0.1:{free_port()}"
    base[ENV_NUM_PROCESSES] = str(num_processes)
    procs: list[subprocess.Popen] = []
    code = 0
    try:
        for i in range(num_processes):
            procs.append(subprocess.Popen([sys.executable, "-m", "cfgdp_jax.cli", *argv],
                                          env={**base, ENV_PROCESS_ID: str(i)}))
        running = set(range(num_processes))
        while running:
            for i in sorted(running):
                rc = procs[i].poll()
                if rc is None:
                    continue
                running.discard(i)
                if rc != 0 and code == 0:
                    code = rc if rc > 0 else 128 - rc  # killed by a signal: 128 + its number
                    _log.error(f"process {i} of {num_processes} exited with {rc}; stopping the others")
                    _stop([procs[j] for j in running])
            time.sleep(poll_s)
    except KeyboardInterrupt:
        code = 130
    finally:
        _stop([p for p in procs if p.poll() is None])
    return code


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.time() + STOP_GRACE_S
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.time()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
