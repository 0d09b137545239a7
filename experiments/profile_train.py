"""Where the time of one training step goes: XLA's per-op trace of `make_train`'s jitted step.

    .venv/bin/python experiments/profile_train.py [--config cpu] [--steps 10] [--top 25]
        [--out runs/bench/profile_train] [key=value ...]

Builds the step as `cfgdp bench --only train` does (`benchmarks.suite.synthetic_train`:
synthetic device-resident episodes of the preset's image size), times it, then traces `--steps`
steps with `jax.profiler.trace` and sums the trace's op events: per op kind (the fusion name
without its number: `ynn_fusion`, `dot`, `multiply_add_fusion`, ...) and the most expensive
single ops, each with its output shape and the JAX operation it came from (from the compiled
HLO's metadata). Times are CPU-thread time summed over the threads that ran the ops, per step;
on a 2-core CPU they add up to more than the wall time of a step. The raw trace and a JSON of
the sums stay in `--out`.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from cfgdp_jax.benchmarks.suite import synthetic_train
from cfgdp_jax.config import get_config
from cfgdp_jax.fileio import write_json_atomic

# trace events that are the runtime's bookkeeping around the ops, not ops
_NOT_OPS = ("ThunkExecutor", "$", "PjitFunction", "CommonPjRt", "ParseArguments", "SlinkyThreadPool",
            "end: ", "Handle ", "Wait for", "AllocateOutput")


def op_sources(hlo: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (output shape, JAX op_name) from the compiled HLO text."""
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) [^\n]*?op_name=\"([^\"]*)\"", hlo, re.M):
        out[m.group(1)] = (m.group(2), m.group(3))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", default="runs/bench/profile_train")
    p.add_argument("overrides", nargs="*")
    a = p.parse_args(argv)
    cfg, fns = synthetic_train(get_config(a.config, a.overrides))
    state = fns.init_state()
    for _ in range(5):
        state, m = fns.train_step(state, fns.data)
    jax.block_until_ready(m)
    walls, c0 = [], time.process_time()
    for _ in range(20):
        t = time.perf_counter()
        state, m = fns.train_step(state, fns.data)
        jax.block_until_ready(m)
        walls.append(time.perf_counter() - t)
    cpu_ms = (time.process_time() - c0) / 20 * 1e3
    print(f"{cfg.name}: step p50 {1e3 * np.median(walls):.1f} ms wall, {cpu_ms:.1f} ms CPU "
          f"(batch {cfg.train.batch_size}, 20 steps)")

    out = Path(a.out)
    shutil.rmtree(out / "trace", ignore_errors=True)
    with jax.profiler.trace(str(out / "trace"), create_perfetto_trace=True):
        for _ in range(a.steps):
            state, m = fns.train_step(state, fns.data)
        jax.block_until_ready(m)
    trace = next((out / "trace").rglob("*.trace.json.gz"))
    events = json.load(gzip.open(trace))["traceEvents"]
    total, count = collections.defaultdict(float), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and "dur" in e and not e["name"].startswith(_NOT_OPS):
            total[e["name"]] += e["dur"] / a.steps / 1e3  # ms per step
            count[e["name"]] += 1
    src = op_sources(fns.train_step.lower(state, fns.data).compile().as_text())
    kinds = collections.defaultdict(lambda: [0.0, 0])
    for name, ms in total.items():
        kind = re.sub(r"\.\d+$", "", name)
        kinds[kind][0] += ms
        kinds[kind][1] += count[name] // a.steps
    all_ms = sum(total.values())
    print(f"ops: {all_ms:.1f} ms CPU a step in {sum(count.values()) // a.steps} op runs")
    print("\nby kind (ms CPU a step, runs a step):")
    for kind, (ms, n) in sorted(kinds.items(), key=lambda kv: -kv[1][0])[:a.top]:
        print(f"  {ms:7.2f}  {n:5d}  {kind}")
    print("\nmost expensive ops:")
    for name, ms in sorted(total.items(), key=lambda kv: -kv[1])[:a.top]:
        shape, op = src.get(name, ("?", "?"))
        print(f"  {ms:6.2f}  {name:30s} {shape[:30]:30s} {op[-70:]}")
    write_json_atomic(out / "profile.json",
                      {"config": cfg.name, "step_p50_ms": 1e3 * float(np.median(walls)), "step_cpu_ms": cpu_ms,
                       "ops_ms": dict(sorted(total.items(), key=lambda kv: -kv[1]))})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
