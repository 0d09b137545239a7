"""Timing primitives of the benchmarks: warm-up, repeats, medians and tails; machine facts.

Device work is asynchronous, so every timed call ends in `jax.block_until_ready` (or a copy to
host memory, which waits too) before the host clock is read. Compilation and the first call
are timed apart and never mixed into the repeats.
"""

from __future__ import annotations

import datetime
import os
import platform
import time
from typing import Any, Callable

import numpy as np


def summarize_ms(seconds) -> dict:
    """p50 / p99 / mean / min / max in milliseconds of a list of durations in seconds."""
    ms = np.asarray(seconds, np.float64) * 1e3
    if ms.size == 0:
        raise ValueError("summarize_ms: no timings")
    return {"p50_ms": round(float(np.percentile(ms, 50)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "mean_ms": round(float(ms.mean()), 4), "min_ms": round(float(ms.min()), 4),
            "max_ms": round(float(ms.max()), 4), "n": int(ms.size)}


def time_calls(fn: Callable[[int], Any], *, warmup: int, repeats: int,
               sync: Callable[[Any], Any] | None = None) -> tuple[float, dict]:
    """Time `fn(i)` (i = the call index, e.g. to rotate inputs or fold a key).

    The first call (compilation included) is timed on its own; then `warmup` untimed calls,
    then `repeats` timed ones, each followed by `sync(result)` (default jax.block_until_ready)
    inside the timed region. Returns (first_call_s, summarize_ms of the repeats)."""
    import jax

    sync = jax.block_until_ready if sync is None else sync
    if repeats < 1 or warmup < 0:
        raise ValueError(f"time_calls: repeats={repeats} must be >= 1 and warmup={warmup} >= 0")
    t0 = time.perf_counter()
    sync(fn(0))
    first = time.perf_counter() - t0
    for i in range(warmup):
        sync(fn(1 + i))
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        sync(fn(1 + warmup + i))
        ts.append(time.perf_counter() - t0)
    return first, summarize_ms(ts)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_gb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def machine_info() -> dict:
    """What the numbers ran on: host CPU, cores, memory, JAX backend and device, versions."""
    import jax
    import jaxlib

    try:
        import mujoco
        mj = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a dependency
        mj = None
    devs = jax.devices()
    backend = jax.default_backend()
    kind = devs[0].device_kind if backend != "cpu" else _cpu_model()
    return {"backend": backend, "device": kind, "device_count": len(devs),
            "host_cpu": _cpu_model(), "host_cores": os.cpu_count(), "host_mem_gb": _mem_gb(),
            "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "mujoco": mj, "loadavg_1min": round(os.getloadavg()[0], 2),
            "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")}


def machine_label(m: dict) -> str:
    """A short name for a machine_info dict: the accelerator, or the CPU and its core count."""
    if m.get("backend") == "cpu":
        return f"CPU {m.get('host_cores')} cores ({m.get('host_cpu')})"
    n = m.get("device_count", 1)
    return f"{m.get('device')}" + (f" x{n}" if n > 1 else "")
