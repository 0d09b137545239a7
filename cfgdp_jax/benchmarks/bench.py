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

import argparse
import json
import sys
from pathlib import Path

import jax

from cfgdp_jax.benchmarks import report, suite
from cfgdp_jax.benchmarks.timing import machine_info
from cfgdp_jax.config import ConfigError, get_config

MEASURES = ("peaks", "sim", "policy", "act", "train", "rollouts")
DTYPES = ("float32", "bfloat16")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", default=",".join(MEASURES),
                   help=f"comma-separated measures among {', '.join(MEASURES)} (default: all)")
    p.add_argument("--envs", type=int, nargs="+", default=None,
                   help="environment counts of the sim measure (default 256 on a CPU, 1024 4096 16384 on a GPU)")
    p.add_argument("--dtypes", default=None,
                   help="policy.compute_dtype values of the policy and train measures "
                        "(default float32 on a CPU, float32,bfloat16 on a GPU)")
    p.add_argument("--calls", type=int, default=200, help="timed policy calls (after 20 warm-up calls)")
    p.add_argument("--train-steps", type=int, default=30, help="timed training steps")
    p.add_argument("--episodes", type=int, default=100, help="rollouts of the rollouts measure (vmapped together, as `cfgdp eval`)")
    p.add_argument("--run", default=None, help="a trained run for the policy rollouts (default: freshly "
                   "initialised parameters of --config, which run every rollout to sim.max_steps)")
    p.add_argument("--out", default="runs/bench", help="folder of the result JSON and table")
    p.add_argument("--record", default=None, help="also keep the JSON in this folder (e.g. docs/bench)")
    p.add_argument("--readme", default=None, help="with --record: rebuild this README's benchmark table")


def _parse(args) -> tuple[list[str], list[str]]:
    only = [m.strip() for m in args.only.split(",") if m.strip()]
    bad = [m for m in only if m not in MEASURES]
    if bad or not only:
        raise ConfigError(f"--only={args.only!r}: measures are {', '.join(MEASURES)}")
    dtypes = None if args.dtypes is None else [d.strip() for d in args.dtypes.split(",") if d.strip()]
    if dtypes is not None and (not dtypes or any(d not in DTYPES for d in dtypes)):
        raise ConfigError(f"--dtypes={args.dtypes!r}: each must be one of {', '.join(DTYPES)}")
    for name in ("calls", "train_steps", "episodes"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    if args.envs is not None and any(n < 1 for n in args.envs):
        raise ConfigError(f"--envs={args.envs}: environment counts must be >= 1")
    if args.readme and not args.record:
        raise ConfigError("--readme: needs --record (the table is built from the recorded results)")
    if args.readme and not Path(args.readme).is_file():
        raise ConfigError(f"--readme={args.readme}: no such file")
    return only, dtypes


def run(args: argparse.Namespace) -> int:
    only, dtypes = _parse(args)
    base = list(args.overrides)
    get_config(args.config, base)  # a bad preset or override stops here, before any timing
    gpu = jax.default_backend() != "cpu"
    envs = args.envs or ([1024, 4096, 16384] if gpu else [256])
    dtypes = dtypes or (list(DTYPES) if gpu else ["float32"])
    user_policy = any(o.split("=", 1)[0] in ("policy.name", "name") for o in base)

    def cfg_of(*extra: str):
        return get_config(args.config, [*([] if user_policy else ["policy.name=cfgdp"]), *base, *extra])

    rows: list[dict] = []
    machine = machine_info()
    result = {"format": report.FORMAT, "machine": machine, "config": args.config,
              "command": ["cfgdp", "bench", *sys.argv[2:]] if sys.argv[1:2] == ["bench"] else sys.argv,
              "rows": rows}

    def emit(new: list[dict]) -> None:
        for r in new:
            if base:  # the settings belong to what was measured (and to its row's identity)
                r["what"] += f" [{' '.join(base)}]"
                r["overrides"] = base
            print(json.dumps({k: r[k] for k in ("bench", "what", "value", "unit")}), flush=True)
        rows.extend(new)
        report.write_result(args.out, result)  # after every measure: a crash keeps what was done

    print(json.dumps({"machine": machine}), flush=True)
    if "peaks" in only:
        emit(suite.peak_rates())
    if "sim" in only:
        emit(suite.sim_throughput(cfg_of(), envs))
    if "policy" in only:
        for dtype in dtypes:
            emit(suite.policy_latency(cfg_of(f"policy.compute_dtype={dtype}"), calls=args.calls))
    if "act" in only:
        emit(suite.act_latency(get_config(args.config, [*base, "policy.name=act"])))
    if "train" in only:
        for dtype in dtypes:
            emit(suite.train_throughput(cfg_of(f"policy.compute_dtype={dtype}"), steps=args.train_steps, peaks=rows))
    if "rollouts" in only:
        emit(suite.rollout_rate(cfg_of(), controller="scripted", episodes=args.episodes))
        emit(suite.rollout_rate(cfg_of(), controller="policy", episodes=args.episodes, run_dir=args.run))
    path = report.write_result(args.out, result)
    print(report.rows_markdown([result]), end="")
    print(f"wrote {path}")
    if args.record:
        kept = Path(args.record)
        try:
            print(f"kept in {report.record_result(kept, result)}")
        except ValueError as e:
            raise ConfigError(str(e)) from e
        if args.readme:
            try:
                report.update_readme(args.readme, report.load_results(sorted(kept.glob("bench_*.json"))))
            except ValueError as e:
                raise ConfigError(str(e)) from e
            print(f"rebuilt the benchmark table of {args.readme} from {kept}/bench_*.json")
    return 0
