"""`cfgdp bench`: the benchmark suite of one preset on this machine.

    cfgdp bench --config cpu                               # make bench: this CPU
    cfgdp bench --config paper --only peaks,policy,train --dtypes float32,bfloat16   # a GPU
    cfgdp bench --config cpu --only sim --envs 1024 4096 16384
    cfgdp bench --config cpu --record docs/bench --readme docs/benchmarks.md   # keep it, redo the table

Measures (suite.py): peaks (matmul per dtype, copy), sim (physics steps/s per N), policy
(DDIM + CFG call, batch 1, host -> host, per dtype), act (ACT step), train (samples/s, FLOPs,
MFU, per dtype), rollouts (closed loop with rendering: scripted and policy). Every number is
warm (compilation timed apart) and the median of many calls, with p99. Writes
OUT/bench_<machine>_<config>.json and .md; --record also merges the rows into the kept result
of this machine and preset in a folder (a row replaces the kept row that measured the same
thing; the others stay) and --readme rebuilds the table of a markdown file (docs/benchmarks.md) from all kept results.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax

from cfgdp_jax.benchmarks import report, suite
from cfgdp_jax.benchmarks.timing import machine_info
from cfgdp_jax.config import ConfigError, get_config

MEASURES = ("peaks", "sim", "policy", "act", "train", "rollouts")
DTYPES = ("float32", "bfloat16")


def _parse(only: str, dtypes: str | None, counts: dict, envs, record, readme) -> tuple[list[str], list[str]]:
    measures = [m.strip() for m in only.split(",") if m.strip()]
    bad = [m for m in measures if m not in MEASURES]
    if bad or not measures:
        raise ConfigError(f"--only={only!r}: measures are {', '.join(MEASURES)}")
    types = None if dtypes is None else [d.strip() for d in dtypes.split(",") if d.strip()]
    if types is not None and (not types or any(d not in DTYPES for d in types)):
        raise ConfigError(f"--dtypes={dtypes!r}: each must be one of {', '.join(DTYPES)}")
    for name, n in counts.items():
        if n < 1:
            raise ConfigError(f"--{name.replace('_', '-')}={n}: must be >= 1")
    if envs is not None and any(n < 1 for n in envs):
        raise ConfigError(f"--envs={envs}: environment counts must be >= 1")
    if readme and not record:
        raise ConfigError("--readme: needs --record (the table is built from the recorded results)")
    if readme and not Path(readme).is_file():
        raise ConfigError(f"--readme={readme}: no such file")
    return measures, types


def run_bench(config: str, overrides=(), *, only: str = ",".join(MEASURES), envs=None, dtypes: str | None = None,
              calls: int = 200, train_steps: int = 30, episodes: int = 100, run: str | None = None,
              out: str = "runs/bench", record: str | None = None, readme: str | None = None,
              command: list | None = None) -> int:
    """`cfgdp bench`: the measures `only` (comma-separated MEASURES) of preset `config` with the
    key=value `overrides`; the result JSON and table in `out`, kept in `record`, the benchmark
    table of the markdown file `readme` rebuilt. command: the command line recorded with it."""
    only, dtypes = _parse(only, dtypes, {"calls": calls, "train_steps": train_steps, "episodes": episodes},
                          envs, record, readme)
    base = list(overrides)
    get_config(config, base)  # a bad preset or override stops here, before any timing
    gpu = jax.default_backend() != "cpu"
    envs = envs or ([1024, 4096, 16384] if gpu else [256])
    dtypes = dtypes or (list(DTYPES) if gpu else ["float32"])
    user_policy = any(o.split("=", 1)[0] in ("policy.name", "name") for o in base)

    def cfg_of(*extra: str):
        return get_config(config, [*([] if user_policy else ["policy.name=cfgdp"]), *base, *extra])

    rows: list[dict] = []
    machine = machine_info()
    result = {"format": report.FORMAT, "machine": machine, "config": config,
              "command": list(command or ["cfgdp", "bench", "--config", config, *base]),
              "rows": rows}

    def emit(new: list[dict]) -> None:
        for r in new:
            if base:  # the settings belong to what was measured (and to its row's identity)
                r["what"] += f" [{' '.join(base)}]"
                r["overrides"] = base
            print(json.dumps({k: r[k] for k in ("bench", "what", "value", "unit")}), flush=True)
        rows.extend(new)
        report.write_result(out, result)  # after every measure: a crash keeps what was done

    print(json.dumps({"machine": machine}), flush=True)
    if "peaks" in only:
        emit(suite.peak_rates())
    if "sim" in only:
        emit(suite.sim_throughput(cfg_of(), envs))
    if "policy" in only:
        for dtype in dtypes:
            emit(suite.policy_latency(cfg_of(f"policy.compute_dtype={dtype}"), calls=calls))
    if "act" in only:
        emit(suite.act_latency(get_config(config, [*base, "policy.name=act"])))
    if "train" in only:
        for dtype in dtypes:
            emit(suite.train_throughput(cfg_of(f"policy.compute_dtype={dtype}"), steps=train_steps, peaks=rows))
    if "rollouts" in only:
        emit(suite.rollout_rate(cfg_of(), controller="scripted", episodes=episodes))
        emit(suite.rollout_rate(cfg_of(), controller="policy", episodes=episodes, run_dir=run))
    path = report.write_result(out, result)
    print(report.rows_markdown([result]), end="")
    print(f"wrote {path}")
    if record:
        kept = Path(record)
        try:
            print(f"kept in {report.record_result(kept, result)}")
        except ValueError as e:
            raise ConfigError(str(e)) from e
        if readme:
            try:
                report.update_readme(readme, report.load_results(sorted(kept.glob("bench_*.json"))))
            except ValueError as e:
                raise ConfigError(str(e)) from e
            print(f"rebuilt the benchmark table of {readme} from {kept}/bench_*.json")
    return 0
