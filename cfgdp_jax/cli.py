"""`cfgdp` command line: every subcommand, its arguments and what it runs, in this one module.

    cfgdp demos  --config cpu --data data/screw [key=value ...]
    cfgdp train  --policy cfgdp --config cpu --data data/screw --run runs/NAME --seed 0 [key=value ...]
    cfgdp eval   --run runs/NAME [--episodes 100] [key=value ...]
    cfgdp config show [--config tiny] [key=value ...]
    cfgdp --version | cfgdp --log-level debug COMMAND ...

Two kinds of key=value settings. A command that builds its config from a preset (`reads_config`:
demos, train, paper, import, video, bench, config show) has `--config PRESET` and applies the
settings to that preset (config.get_config). A command that loads a trained run (eval, serve,
lambda-study, ablate-lambda, entropy) has no `--config`: the run's saved config is used, and the
settings change what inference may change (policies/api.with_overrides). probe and export take
neither. A bad setting prints one line naming the field and exits with code 2.

The parser is built lazily: `cfgdp --help` imports nothing heavy, and a subcommand's arguments
(and the library modules they need) are built only when that subcommand is invoked, so the
library modules hold no command-line code. Logs go to stderr with time and level
(`--log-level`), progress bars stay tqdm's; stdout carries only a command's own output.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable, NamedTuple

from cfgdp_jax import __version__
from cfgdp_jax.config import ConfigError  # stdlib only: --help stays light
from cfgdp_jax.runtime import setup_environment

_log = logging.getLogger("cfgdp_jax.cli")

DEFAULT_DATA = "data/screw"
# the demos a preset reads when --data is not given (the Makefile's DATA default is the same):
# the tiny preset's smoke-test demos (20 episodes, a 20 s timeout) stay apart from the default
PRESET_DATA = {"tiny": "data/screw-tiny"}


def default_data(config: str) -> str:
    """The demos directory of preset `config` without --data."""
    return PRESET_DATA.get(config, DEFAULT_DATA)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
LOG_LEVELS = ("debug", "info", "warning", "error")


class Command(NamedTuple):
    """One subcommand: its one-line help, its arguments (added to its parser), what it runs
    (args -> exit code) and which key=value settings it takes: "config" (a preset's, with
    --config), "run" (inference settings of a trained run) or None (no key=value)."""

    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    settings: str | None


# ----------------------------------------------------------------------------------------------
# Data: demos, import, export
# ----------------------------------------------------------------------------------------------


def _args_demos(p):
    p.add_argument("--data", default=None, help=f"dataset directory (default {DEFAULT_DATA}; "
                   f"{PRESET_DATA['tiny']} with --config tiny)")
    p.add_argument("-n", "--num-episodes", type=int, default=None,
                   help="episodes to write (same as data.num_episodes=N; default 200)")
    p.add_argument("--force", action="store_true",
                   help="regenerate every episode, even over a dataset made with other settings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_demos(args) -> int:
    import time

    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.demos import make_demos

    overrides = list(args.overrides)
    if args.num_episodes is not None:
        overrides.append(f"data.num_episodes={args.num_episodes}")
    cfg = get_config(args.config, overrides)
    args.data = args.data or default_data(args.config)
    t0 = time.perf_counter()
    s = make_demos(cfg, args.data, force=args.force, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    ce = s.get("cycle_end_steps", {}).get("per_cycle", {})  # the screwing task's statistics
    ends = ", ".join(f"cycle {k}: {v['mean']:.1f} [{v['min']}, {v['max']}]"
                     for k, v in ce.items() if v["n"]) or "n/a"
    print(f"{args.data}: {s['num_episodes']} episodes ({s['num_train']} train, {s['num_val']} "
          f"val; {s['generated']} generated, {s['reused']} reused) in {wall:.1f} s; success "
          f"{100 * s['success_rate']:.1f}%; cycle ends at S_t {ends}")
    return 0


def _args_import(p):
    p.add_argument("--input", required=True,
                   help="a directory of rosbag2 bags (or one bag), or a LeRobot dataset directory")
    p.add_argument("--mapping", required=True, help="mapping file (.toml or .json; docs/data.md)")
    p.add_argument("--data", required=True, help="output directory of episode files")


def _run_import(args) -> int:
    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.importers.command import import_recordings
    from cfgdp_jax.data.importers.mapping import load_mapping

    mapping = load_mapping(args.mapping)
    cfg = get_config(args.config, args.overrides)
    s = import_recordings(args.input, mapping, args.data, cfg)
    n, f = len(s["written"]), len(s["failed"])
    eps = s["timing"]["episodes_per_s"]
    print(f"{args.data}: {n} episodes imported from {args.input} ({mapping.format}) in "
          f"{s['timing']['import_s']:.1f} s ({eps or 0:.1f} episodes/s), {len(s['kept'])} kept "
          f"from before, {f} failed; {s.get('num_train', 0)} train / {s.get('num_val', 0)} val")
    return 1 if f else 0


def _args_export(p):
    p.add_argument("--format", choices=("rosbag2", "lerobot"), default="rosbag2",
                   help="output format: rosbag2 (one ROS 2 bag per episode; default) or lerobot (one "
                        "LeRobot v3.0 dataset)")
    p.add_argument("--data", default=DEFAULT_DATA,
                   help="directory of episode_*.mcap (demos) or rollout_*.mcap (an eval directory)")
    p.add_argument("--out", required=True,
                   help="output directory (rosbag2: one bag per episode; lerobot: a new directory)")
    p.add_argument("--episodes", type=int, nargs="*", default=None,
                   help="indices of the files to export (default: all)")


def _run_export(args) -> int:
    from pathlib import Path

    from cfgdp_jax.data import export_lerobot, export_rosbag2
    from cfgdp_jax.data.export_rosbag2 import MAPPING_NAME

    module = export_lerobot if args.format == "lerobot" else export_rosbag2
    r = module.export_directory(args.data, args.out, args.episodes)
    n = len(r["written"])
    what = "episodes written as one LeRobot dataset" if args.format == "lerobot" else "bags written"
    print(f"{args.out}: {n} {what} ({n / max(r['seconds'], 1e-9):.1f} episodes/s), "
          f"{len(r['skipped'])} kept, {len(r['failed'])} failed; import them back with "
          f"`cfgdp import --input {args.out} --mapping {Path(args.out) / MAPPING_NAME}`")
    return 1 if r["failed"] else 0


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def _args_train(p):
    from cfgdp_jax.config import POLICY_NAMES

    p.add_argument("--policy", default=None, help=f"{', '.join(POLICY_NAMES)} (default: the config's policy.name)")
    p.add_argument("--data", default=None, help=f"directory of episode_*.mcap files (default {DEFAULT_DATA}; "
                   f"{PRESET_DATA['tiny']} with --config tiny)")
    p.add_argument("--run", default=None, help="run directory (default runs/<policy>-<config>-<data name>-seed<k>, "
                   "or runs/<policy>-<config>-seed<k> for a preset's default data)")
    p.add_argument("--seed", type=int, default=None, help="training seed (train.seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.epilog = sections_help()
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def train_config(args):
    """The config of `cfgdp train`: the preset, --policy and --seed, then the key=value settings."""
    from cfgdp_jax.config import get_config

    overrides = list(args.overrides)
    if args.policy is not None:
        overrides.append(f"policy.name={args.policy}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    return get_config(args.config, overrides)


def default_run_dir(policy: str, config: str, seed: int, data: str) -> str:
    """`cfgdp train`'s run directory without --run (the Makefile's RUN default is the same): the
    data directory's name is part of it, except for data named like a preset's default
    (data/screw, data/screw-tiny), whose runs keep the names `cfgdp paper` and the docs use."""
    import os

    name = os.path.basename(os.path.normpath(data))
    defaults = {os.path.basename(d) for d in (DEFAULT_DATA, *PRESET_DATA.values())}
    tag = "" if name in defaults else f"-{name}"
    return f"runs/{policy}-{config}{tag}-seed{seed}"


def _run_train(args) -> int:
    from cfgdp_jax import distributed

    cfg = train_config(args)
    if cfg.train.processes > 1 and not distributed.launched():  # train.processes=N: N of this command
        return distributed.launch_local(args.argv, cfg.train.processes)
    try:
        distributed.initialize(cfg.train.distributed)
    except ValueError as e:
        raise ConfigError(f"train.distributed=auto: {e}") from None
    from cfgdp_jax.training.train import load_training_data, train_run

    args.data = args.data or default_data(args.config)
    dataset = load_training_data(args.data, cfg.train)
    run_dir = args.run or default_run_dir(cfg.policy.name, cfg.name, cfg.train.seed, args.data)
    return train_run(cfg, dataset, run_dir, progress=not args.no_progress)


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------


def _args_eval(p):
    from cfgdp_jax.evaluation.closed_loop import SEED_SETS

    p.add_argument("--run", required=True, help="run directory (with checkpoints/)")
    p.add_argument("--out", default=None, help="output directory (default RUN/eval; RUN/eval_SET for --set "
                   "selection or dev)")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop rollouts (default 100)")
    p.add_argument("--record", type=int, default=3, help="rollouts written as MCAP + MP4 (default 3)")
    p.add_argument("--set", default="test", choices=tuple(SEED_SETS),
                   help="initial conditions: test (reported; default), selection (for choosing settings) or "
                        "dev (the former test range 10_000_000 + i, seen while the project was developed: "
                        "for debugging)")
    p.add_argument("--seed-offset", type=int, default=None,
                   help="rollout i starts from PRNGKey(offset + i) (default: the first seed of --set)")
    p.add_argument("--max-steps", type=int, default=None, help="default sim.max_steps")
    p.add_argument("--sample-seed", type=int, default=0, help="policy sampling seed")
    p.add_argument("--force", action="store_true", help="redo and overwrite a finished evaluation")
    p.add_argument("--processes", type=int, default=1,
                   help="spread the rollouts over N local processes (docs/distributed.md); under SLURM or "
                        "Open MPI over the job's processes by itself")
    p.add_argument("--no-progress", action="store_true")


def _start_processes(args) -> int | None:
    """--processes N: this command as N local processes (their exit code); else jax.distributed
    from the environment, when it names several processes (None: go on in this process)."""
    from cfgdp_jax import distributed

    if args.processes < 1:
        raise ConfigError(f"--processes={args.processes}: must be >= 1")
    if args.processes > 1 and not distributed.launched():
        return distributed.launch_local(args.argv, args.processes)
    try:
        distributed.initialize("auto")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return None


def _run_eval(args) -> int:
    from pathlib import Path

    if (code := _start_processes(args)) is not None:
        return code

    from cfgdp_jax.evaluation.closed_loop import SEED_SETS
    from cfgdp_jax.evaluation.evaluate import evaluate
    from cfgdp_jax.policies.api import load_run

    run_ = load_run(args.run, overrides=args.overrides)
    out = Path(args.out) if args.out else Path(args.run) / ("eval" if args.set == "test" else f"eval_{args.set}")
    offset = SEED_SETS[args.set] if args.seed_offset is None else args.seed_offset
    res = evaluate(run_, out, episodes=args.episodes, seed_offset=offset, record=args.record,
                   max_steps=args.max_steps, sample_seed=args.sample_seed, force=args.force,
                   overrides=args.overrides, progress=not args.no_progress)
    sr = res["summary"]["success_rate"]
    where = f"the {args.set} set" if args.seed_offset is None else f"seeds from {offset}"
    from cfgdp_jax import distributed

    if distributed.is_writer():
        print(f"{out}: success {100 * sr['value']:.1f} % [{100 * sr['lo']:.1f}, {100 * sr['hi']:.1f}] over "
              f"{res['settings']['episodes']} rollouts of {where}; table {out / 'table.md'}")
    return 0


def _args_ablate_lambda(p):
    p.add_argument("--run", required=True, help="run directory of a CFG policy (cfgdp, cfgdp-nostep)")
    p.add_argument("--data", default=DEFAULT_DATA, help="dataset directory (its validation split is used)")
    p.add_argument("--out", default=None, help="output directory (default RUN/ablate_lambda)")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--windows", type=int, default=256, help="validation windows (at most)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed of the trials")
    p.add_argument("--vmap-budget", type=int, default=512, help="windows per vmapped group")
    p.add_argument("--closed-loop", default="", help="comma-separated lambda_max values to also "
                   "evaluate in closed loop (e.g. 0,1.1,3)")
    p.add_argument("--closed-loop-episodes", type=int, default=20)
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-progress", action="store_true")


def _floats(s: str, name: str) -> list[float]:
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{name}={s!r}: expected comma-separated numbers") from None


def _run_ablate_lambda(args) -> int:
    from pathlib import Path

    from cfgdp_jax.data.dataset import load_dataset
    from cfgdp_jax.evaluation.ablate_lambda import run_ablation
    from cfgdp_jax.policies.api import load_run

    closed_loop = _floats(args.closed_loop, "--closed-loop")
    run_ = load_run(args.run, overrides=args.overrides)
    dataset = load_dataset(args.data)
    out = Path(args.out) if args.out else Path(args.run) / "ablate_lambda"
    run_ablation(run_, dataset, out, trials=args.trials, max_windows=args.windows, seed=args.seed,
                 closed_loop=closed_loop, closed_loop_episodes=args.closed_loop_episodes,
                 vmap_budget=args.vmap_budget, force=args.force, progress=not args.no_progress,
                 overrides=args.overrides)
    return 0


def _args_lambda_study(p):
    from cfgdp_jax.evaluation.lambda_study import LAMBDA_MAX, TAUS

    p.add_argument("--run", required=True, help="run directory of a CFG policy (cfgdp)")
    p.add_argument("--data", default=DEFAULT_DATA, help="the run's dataset (S_t0 candidates, validation MSE)")
    p.add_argument("--out", default=None, help="output directory (default RUN/lambda_study)")
    p.add_argument("--episodes", type=int, default=30, help="selection rollouts per setting (default 30)")
    p.add_argument("--batch-envs", type=int, default=600, help="environments per closed loop")
    p.add_argument("--max-steps", type=int, default=300, help="timeout of the study's rollouts (default 300)")
    p.add_argument("--trials", type=int, default=2, help="sampling keys of the validation MSE")
    p.add_argument("--taus", type=float, nargs="+", default=TAUS, metavar="TAU",
                   help=f"the grid's tau values, in steps (default {' '.join(f'{t:g}' for t in TAUS)})")
    p.add_argument("--lambda-max", type=float, nargs="+", default=LAMBDA_MAX, metavar="L",
                   help=f"the grid's lambda_max values (default {' '.join(f'{v:g}' for v in LAMBDA_MAX)})")
    p.add_argument("--force", action="store_true", help="redo settings already in study.json")
    p.add_argument("--only", nargs="+", default=(), metavar="PATTERN",
                   help="roll out only the settings whose label matches one of these shell patterns, e.g. "
                        "'constant*' 'sigmoid S_t0=zero* tau=10 *' (the rest later, into the same study.json)")
    p.add_argument("--processes", type=int, default=1,
                   help="split the closed loops over N local processes (docs/distributed.md); under SLURM or "
                        "Open MPI the study spreads over the job's processes by itself")
    p.add_argument("--no-progress", action="store_true")


def _run_lambda_study(args) -> int:
    from pathlib import Path

    from cfgdp_jax import distributed

    if (code := _start_processes(args)) is not None:
        return code
    from cfgdp_jax.data.dataset import load_dataset
    from cfgdp_jax.evaluation.lambda_study import best_rows, run_study
    from cfgdp_jax.policies.api import load_run

    run_ = load_run(args.run, overrides=args.overrides)
    out = Path(args.out) if args.out else Path(args.run) / "lambda_study"
    study = run_study(run_, load_dataset(args.data), out, episodes=args.episodes, batch_envs=args.batch_envs,
                      max_steps=args.max_steps, trials=args.trials, force=args.force, only=args.only,
                      taus=tuple(args.taus), lambda_max=tuple(args.lambda_max), progress=not args.no_progress)
    for r in best_rows(study) if distributed.is_writer() else ():
        sr = r["success_rate"]
        print(f"{100 * sr['value']:5.1f} % [{100 * sr['lo']:.0f}, {100 * sr['hi']:.0f}]  {r['label']}")
    return 0


def _args_entropy(p):
    p.add_argument("--runs", nargs="+", required=True, help="run directories (e.g. cfgdp-nocfg, "
                   "cfgdp-nostep, cfgdp runs)")
    p.add_argument("--data", default=DEFAULT_DATA, help="dataset directory (validation split)")
    p.add_argument("--out", default="runs/entropy", help="output directory (default runs/entropy)")
    p.add_argument("--episodes", type=int, default=20, help="validation episodes (the first N)")
    p.add_argument("--stride", type=int, default=4, help="every N-th frame, counted back from the end")
    p.add_argument("--samples", type=int, default=100, help="Monte-Carlo samples per observation")
    p.add_argument("--block", type=int, default=16, help="timesteps per batched call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="recompute even if --out holds this result")


def _run_entropy(args) -> int:
    from cfgdp_jax.data.dataset import load_dataset
    from cfgdp_jax.evaluation.entropy import run_entropy
    from cfgdp_jax.policies.api import load_run

    runs = [load_run(r, overrides=args.overrides) for r in args.runs]
    dataset = load_dataset(args.data)
    run_entropy(runs, dataset, args.out, episodes=args.episodes, samples=args.samples, block=args.block,
                seed=args.seed, stride=args.stride, force=args.force)
    return 0


def _args_clock_study(p):
    from cfgdp_jax.evaluation.closed_loop import SEED_SETS

    p.add_argument("--runs", nargs="+", required=True, help="run directories (a row each)")
    p.add_argument("--labels", nargs="+", default=None, help="the rows' names (default: the runs' names)")
    p.add_argument("--out", default="runs/clock_study", help="output directory (default runs/clock_study)")
    p.add_argument("--episodes", type=int, default=100, help="rollouts per row and condition (default 100)")
    p.add_argument("--set", default="test", choices=tuple(SEED_SETS), help="initial conditions (default test)")
    p.add_argument("--holds", nargs="+", type=int, default=None, metavar="D",
                   help="hold lengths d (control steps), each at the grasp and after cycle 1 (default 10 20 40)")
    p.add_argument("--arm-speeds", nargs="*", type=float, default=None, metavar="S",
                   help="slower arms (default 0.7 0.5)")
    p.add_argument("--max-steps", type=int, default=None, help="default sim.max_steps")
    p.add_argument("--no-progress", action="store_true")


def _run_clock_study(args) -> int:
    from pathlib import Path

    from cfgdp_jax.config import ConfigError
    from cfgdp_jax.evaluation import clock_study as CS
    from cfgdp_jax.evaluation.closed_loop import SEED_SETS
    from cfgdp_jax.policies.api import load_run

    labels = args.labels or [Path(r).name for r in args.runs]
    if len(labels) != len(args.runs) or len(set(labels)) != len(labels):
        raise ConfigError(f"--labels: one distinct label per run ({len(args.runs)} runs, got {labels})")
    if args.episodes < 1:
        raise ConfigError(f"--episodes={args.episodes}: must be >= 1")
    conditions = CS.CONDITIONS
    if args.holds is not None or args.arm_speeds is not None:
        holds = (10, 20, 40) if args.holds is None else tuple(args.holds)
        speeds = (0.7, 0.5) if args.arm_speeds is None else tuple(args.arm_speeds)
        if any(d < 1 for d in holds) or any(not 0 < v < 1 for v in speeds):
            raise ConfigError(f"--holds {holds} must be >= 1, --arm-speeds {speeds} in (0, 1)")
        conditions = (CS.Condition(), *(CS.Condition(d, k) for k in (0, 1) for d in holds),
                      *(CS.Condition(arm_speed=v) for v in speeds))
    rows = {lab: load_run(r, overrides=args.overrides) for lab, r in zip(labels, args.runs)}
    study = CS.run_clock_study(rows, args.out, episodes=args.episodes, conditions=conditions,
                               seed_offset=SEED_SETS[args.set], max_steps=args.max_steps,
                               progress=not args.no_progress)
    for lab, row in study["rows"].items():
        print(lab + ": " + ", ".join(f"{c} {100 * v['success_rate']['value']:.0f} %"
                                     for c, v in row["conditions"].items()))
    return 0


def _args_probe(p):
    from cfgdp_jax.evaluation.probe import FEATURES, QUESTIONS

    p.add_argument("--data", default=DEFAULT_DATA, help=f"demos directory (default {DEFAULT_DATA})")
    p.add_argument("--question", choices=QUESTIONS + ("both",), default="both",
                   help="stroke 1 vs 2, pre-grasp vs post-release, or both (default)")
    p.add_argument("--features", nargs="+", choices=FEATURES, default=list(FEATURES),
                   help="feature sets to probe with (default: all four)")
    p.add_argument("--window", type=int, default=10, help="frames each side of the grasp (grasp question)")
    p.add_argument("--head", type=int, default=None,
                   help="only the first HEAD frames of each stroke (stroke question)")
    p.add_argument("--pixels", type=int, default=8, help="images box-averaged to PIXELS x PIXELS")
    p.add_argument("--l2", type=float, default=1e-3, help="L2 penalty of the logistic regression")


def _run_probe(args) -> int:
    import json

    from cfgdp_jax.evaluation.probe import probe_directory

    out = probe_directory(args.data, question=args.question, features=args.features, l2=args.l2,
                          window=args.window, pixels=args.pixels, head=args.head)
    for key, r in out["results"].items():
        q, f = key.split("/", 1)
        _log.info(f"{q:6s} {f:12s} accuracy {100 * r['accuracy']:5.1f}% [{100 * r['lo']:.1f}, "
                  f"{100 * r['hi']:.1f}] of {r['n']} val frames; chance {100 * r['chance']:.1f}%; "
                  f"train {100 * r['train_accuracy']:.1f}% of {r['n_train']}")
    print(json.dumps(out, indent=1))
    return 0


def _args_video(p):
    from cfgdp_jax.evaluation.film import PRESENT_HEIGHT, PRESENT_WIDTH

    p.add_argument("dir", metavar="RUN_OR_EVAL_DIR", help="run directory (its eval*/ rollouts) or a directory of rollout MCAPs")
    p.add_argument("--seeds", type=int, nargs="*", default=None, help="rollouts of these initial-condition seeds (default all)")
    p.add_argument("--out", default=None, help="output directory (default DIR/video)")
    p.add_argument("--camera", choices=("present", "head", "both"), default="present",
                   help="third-person view, the head camera, or both side by side")
    p.add_argument("--height", type=int, default=PRESENT_HEIGHT)
    p.add_argument("--width", type=int, default=PRESENT_WIDTH)
    p.add_argument("--stride", type=int, default=1, help="film every stride-th recorded step")
    p.add_argument("--shadows", action="store_true", help="shadow maps (about 3x slower on a CPU)")
    p.add_argument("--no-progress", action="store_true")


def _run_video(args) -> int:
    from pathlib import Path

    import dataclasses

    from cfgdp_jax import tasks
    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.mcap_io import read_episode, read_metadata
    from cfgdp_jax.evaluation.film import find_rollouts, render_film

    if args.height < 16 or args.width < 16:
        raise ConfigError(f"--height {args.height} / --width {args.width}: must be >= 16")
    sim_cfg = get_config(args.config, args.overrides).sim
    files = find_rollouts(args.dir)
    if args.seeds:
        want = {int(s) for s in args.seeds}
        files = [f for f in files if int(read_metadata(f)["episode"]["seed"]) in want]
        if not files:
            raise ConfigError(f"{args.dir}: no rollout with seed {', '.join(map(str, sorted(want)))}")
    out = Path(args.out) if args.out else Path(args.dir) / "video"
    cams = {"present": ("present",), "head": ("head",), "both": ("present", "head")}[args.camera]
    root = Path(args.dir)
    for f in files:
        ep = read_episode(f)
        name = f.stem if f.parent == root else f"{f.parent.name}_{f.stem}"  # eval/, eval_*/ apart
        ep_sim = dataclasses.replace(sim_cfg, task=tasks.of_episode(ep).name)  # the recorded task's scene
        info = render_film(out / f"{name}.mp4", [ep], ep_sim, height=args.height, width=args.width,
                           cameras=cams, shadows=args.shadows, stride=args.stride, cols=1,
                           progress=not args.no_progress)
        print(f"{f} -> {info['path']} ({info['frames']} frames, {info['codec']}, {info['outcomes']}, "
              f"{info['render_fps']:.1f} views/s incl. encoding)")
    return 0


def _args_paper(p):
    p.add_argument("--seeds", type=int, default=1, help="training seeds per policy")
    p.add_argument("--data", default=None, help=f"the demos (default {DEFAULT_DATA}; {PRESET_DATA['tiny']} "
                   "with --config tiny); the control's go beside them, in DATA-control")
    p.add_argument("--quick", action="store_true",
                   help="the shortest job that shows Table I's effect: dp and cfgdp only, a small lambda "
                        "study, no control, Fig. 5 or Fig. 6, fewer test rollouts per row; report in "
                        "reports/<config>-quick/")
    p.add_argument("--policies", default=None, metavar="P,P,...",
                   help="the policies to train and report (default all; with --quick: dp,cfgdp); must "
                        "include cfgdp; the report goes to reports/<config>-[quick-]<policies>/")
    p.add_argument("--episodes", type=int, default=None,
                   help="closed-loop TEST rollouts per trained run (default: the scope's)")
    p.add_argument("--selection-episodes", type=int, default=None,
                   help="SELECTION rollouts per setting of the lambda study (default: the scope's)")
    p.add_argument("--control-episodes", type=int, default=None,
                   help="test rollouts per control run (default: the scope's)")
    p.add_argument("--no-control", action="store_true", help="skip the control")
    p.add_argument("--task", default=None, metavar="NAME",
                   help="the task of the demos (sim.task; their dataset.json records it and K, which the "
                        "trainings take): refused if the data is of another; default data with it: "
                        "data/NAME (data/NAME-tiny with --config tiny); runs and report named after "
                        "the data directory for a task other than screw, as `cfgdp train` names them")
    p.add_argument("--eval-processes", type=int, default=1, metavar="N",
                   help="run each test evaluation and the lambda study over N local processes, which split "
                        "the rollouts (docs/distributed.md); training stays in one process (default 1)")
    p.add_argument("--train-parallel", type=int, default=1, metavar="N",
                   help="train N runs at a time, each its own `cfgdp train` process with its output in "
                        "RUN/train.log (default 1: one after another in this process); a small policy leaves "
                        "cores or a GPU partly idle, so side by side they finish sooner, each with its memory")
    p.add_argument("--runs-root", default="runs")
    p.add_argument("--reports-root", default="reports")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-estimate", action="store_true",
                   help="skip the timed warm-up that prints how long the whole job will take")


def _run_paper(args) -> int:
    from cfgdp_jax.evaluation.paper import run_paper, scope_of

    if args.seeds < 1:
        raise ConfigError(f"--seeds={args.seeds}: must be >= 1")
    scope = scope_of(args.quick, args.policies, episodes=args.episodes, no_control=args.no_control,
                     config=args.config, selection_episodes=args.selection_episodes,
                     control_episodes=args.control_episodes)
    data = args.data or (default_data(args.config) if args.task in (None, "screw")
                         else f"data/{args.task}" + ("-tiny" if args.config == "tiny" else ""))
    run_paper(args.config, args.seeds, data, runs_root=args.runs_root,
              reports_root=args.reports_root, overrides=args.overrides, progress=not args.no_progress,
              estimate=not args.no_estimate, scope=scope, eval_processes=args.eval_processes, task=args.task,
              train_parallel=args.train_parallel)
    return 0


# ----------------------------------------------------------------------------------------------
# Benchmarks, serving, config
# ----------------------------------------------------------------------------------------------


def _args_bench(p):
    from cfgdp_jax.benchmarks.bench import MEASURES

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
    p.add_argument("--readme", default=None, help="with --record: rebuild this file's benchmark table")


def _run_bench(args) -> int:
    from cfgdp_jax.benchmarks.bench import run_bench

    command = ["cfgdp", "bench", *sys.argv[2:]] if sys.argv[1:2] == ["bench"] else list(sys.argv)
    return run_bench(args.config, args.overrides, only=args.only, envs=args.envs, dtypes=args.dtypes,
                     calls=args.calls, train_steps=args.train_steps, episodes=args.episodes, run=args.run,
                     out=args.out, record=args.record, readme=args.readme, command=command)


def _args_serve(p):
    from cfgdp_jax.serving import protocol

    p.add_argument("--run", required=True, help="run directory (with checkpoints/)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=protocol.DEFAULT_PORT, help=f"port (default {protocol.DEFAULT_PORT})")
    p.add_argument("--token", default=None,
                   help=f"shared token clients must send (default: ${protocol.TOKEN_ENV} if set; none otherwise)")
    p.add_argument("--max-message-bytes", type=int, default=protocol.DEFAULT_MAX_MESSAGE_BYTES,
                   help=f"largest message accepted; larger ones close the connection (default "
                        f"{protocol.DEFAULT_MAX_MESSAGE_BYTES})")


def _run_serve(args) -> int:
    from cfgdp_jax.serving.server import serve_run

    return serve_run(args.run, host=args.host, port=args.port, token=args.token,
                     max_message_bytes=args.max_message_bytes, overrides=args.overrides)


def _args_config(p):
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = sub.add_parser("show", help="print the resolved config (JSON) of --config and key=value settings",
                          description="print the resolved config (JSON) of --config and key=value settings",
                          epilog=sections_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    show.add_argument("--policy", default=None, help="policy.name, as `cfgdp train --policy` (its preset "
                      "adjustments, e.g. act's optimiser settings, included)")
    _settings_arguments(show, "config")
    _log_level_option(show, argparse.SUPPRESS)


def _run_config(args) -> int:
    from cfgdp_jax.config import get_config, to_json

    overrides = list(args.overrides) + ([f"policy.name={args.policy}"] if args.policy else [])
    print(to_json(get_config(args.config, overrides)))
    return 0


def sections_help() -> str:
    """The config's sections and their settings, for the --help of the commands that read one."""
    import dataclasses
    import textwrap

    from cfgdp_jax.config import Config, PRESETS

    lines = [f"config sections (key=value, e.g. train.num_steps=2000; presets: {', '.join(PRESETS)}; "
             "`cfgdp config show --config P [key=value ...]` prints every resolved value):"]
    for f in dataclasses.fields(Config):
        if not dataclasses.is_dataclass(f.default_factory if f.default_factory is not dataclasses.MISSING else None):
            continue
        cls = f.default_factory
        doc = (cls.__doc__ or "").strip().split("\n")[0]
        names = " ".join(g.name for g in dataclasses.fields(cls))
        lines.append(textwrap.fill(f"{f.name}: {doc} {names}" if doc else f"{f.name}: {names}", width=100,
                                   initial_indent="  ", subsequent_indent="      "))
    return "\n".join(lines)


# subcommand -> Command. The one table of the command line.
COMMANDS = {
    "demos": Command("simulate the scripted demonstrator and write MCAP episodes", _args_demos, _run_demos, "config"),
    "train": Command("train a policy into a run directory (resumes)", _args_train, _run_train, "config"),
    "eval": Command("closed-loop evaluation of a run (metrics, table, MCAP, MP4)", _args_eval, _run_eval, "run"),
    "ablate-lambda": Command("validation MSE against lambda_max (Fig. 6)", _args_ablate_lambda,
                             _run_ablate_lambda, "run"),
    "lambda-study": Command("the guidance schedule over a grid, selection set", _args_lambda_study,
                            _run_lambda_study, "run"),
    "entropy": Command("conditional entropy H(A_t|O_t) over time (Fig. 5)", _args_entropy, _run_entropy, "run"),
    "clock-study": Command("trained runs with the clock perturbed at test time (arm held while S_t counts on)",
                           _args_clock_study, _run_clock_study, "run"),
    "probe": Command("linear probes of a demos directory: stroke 1 vs 2, pre-grasp vs post-release",
                     _args_probe, _run_probe, None),
    "paper": Command("train, evaluate and ablate everything; write reports/<config>/REPORT.md", _args_paper,
                     _run_paper, "config"),
    "import": Command("import a robot's ROS 2 bags or a LeRobot dataset as episode files", _args_import,
                      _run_import, "config"),
    "export": Command("export episode files (demos, rollouts) as ROS 2 bags or a LeRobot dataset", _args_export,
                      _run_export, None),
    "video": Command("re-render recorded rollouts (MCAP) as presentation films (third-person, overlays)",
                     _args_video, _run_video, "config"),
    "bench": Command("benchmarks of this machine: physics, policy latency, training, rollouts", _args_bench,
                     _run_bench, "config"),
    "serve": Command("serve a run to robots: websocket + msgpack (docs/serving.md)", _args_serve, _run_serve, "run"),
    "config": Command("print the resolved config of a preset and key=value settings (`cfgdp config show`)",
                      _args_config, _run_config, None),
}


# ----------------------------------------------------------------------------------------------
# The parser and main
# ----------------------------------------------------------------------------------------------


def _log_level_option(p: argparse.ArgumentParser, default) -> None:
    p.add_argument("--log-level", choices=LOG_LEVELS, default=default, type=str.lower,
                   help="log messages of this level and above on stderr (default info)")


def _settings_arguments(p: argparse.ArgumentParser, settings: str | None) -> None:
    """--config and key=value of a command that reads a preset, key=value of one that loads a run."""
    if settings == "config":
        from cfgdp_jax.config import PRESETS

        p.add_argument("--config", default="cpu", choices=tuple(PRESETS), help="preset (default cpu)")
        p.add_argument("overrides", nargs="*", metavar="key=value", help="config settings")
    elif settings == "run":
        p.add_argument("overrides", nargs="*", metavar="key=value",
                       help="inference settings applied to the run's saved config (e.g. policy.lambda_max=1.5)")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `cfgdp` parser. Every subcommand is listed; only `command`'s arguments are built (its
    defaults may import the library module they come from); command="*" builds them all."""
    p = argparse.ArgumentParser(prog="cfgdp", description=__doc__.split("\n")[0])
    p.add_argument("--version", action="version", version=f"cfgdp_jax {__version__}")
    _log_level_option(p, "info")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, cmd in COMMANDS.items():
        sp = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if command not in (name, "*"):
            continue
        cmd.arguments(sp)
        _settings_arguments(sp, cmd.settings)
        _log_level_option(sp, argparse.SUPPRESS)  # also after the subcommand
        sp.set_defaults(_command=cmd, overrides=[])
    return p


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named in argv (the first word that is one), if any."""
    return next((a for a in argv if a in COMMANDS), None)


def setup_logging(level: str = "info") -> None:
    """cfgdp_jax's log records -> stderr, with time and level, written through tqdm so that they
    do not break a progress bar; not passed on to the root logger. Idempotent (one handler);
    reset_logging() undoes it."""
    from tqdm import tqdm

    class _TqdmHandler(logging.Handler):
        def emit(self, record):
            try:
                # the line and its newline in one write: processes sharing a stderr pipe
                # (multi-process training) do not splice their lines
                tqdm.write(self.format(record) + "\n", file=sys.stderr, end="")
                sys.stderr.flush()
            except Exception:  # noqa: BLE001 - logging must never raise
                self.handleError(record)

    root = logging.getLogger("cfgdp_jax")
    for h in list(root.handlers):
        if getattr(h, "_cfgdp", False):
            root.removeHandler(h)
    h = _TqdmHandler()
    h._cfgdp = True
    h.setFormatter(logging.Formatter(LOG_FORMAT, datefmt="%Y-%m-%d %H:%M:%S"))
    root.addHandler(h)
    root.setLevel(level.upper())
    root.propagate = False  # a library's logging.basicConfig() on the root logger would print them twice


def reset_logging() -> None:
    """Undo setup_logging: cfgdp_jax's records go to the root logger again (tests/conftest.py)."""
    lg = logging.getLogger("cfgdp_jax")
    for h in [h for h in lg.handlers if getattr(h, "_cfgdp", False)]:
        lg.removeHandler(h)
    lg.setLevel(logging.NOTSET)
    lg.propagate = True


def _check_overrides(args) -> None:
    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        raise ConfigError(f"{bad[0]!r}: not a key=value setting (e.g. train.num_steps=2000)")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    setup_environment()  # before a command's arguments or run import jax and mujoco (runtime.py)
    args = build_parser(_command_of(argv)).parse_args(argv)
    args.argv = argv  # `train train.processes=N` runs the same command line N times
    setup_logging(args.log_level)
    from cfgdp_jax.data.episode import EpisodeError

    from cfgdp_jax import distributed

    try:
        _check_overrides(args)
        code = int(args._command.run(args) or 0)
    except (ConfigError, EpisodeError) as e:
        print(f"cfgdp {args.command}: error: {e}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print(f"cfgdp {args.command}: interrupted", file=sys.stderr)
        code = 130
    except BaseException:
        if not distributed.started():
            raise
        import traceback

        traceback.print_exc()
        code = 1
    if code and distributed.started():  # one of several processes: the others must see it end
        distributed.exit_now(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
