"""`cfgdp eval`: closed-loop evaluation of a trained run from held-out initial conditions.

    cfgdp eval --run runs/cfgdp-cpu-seed0 [--episodes 100] [--record 3] [--force] [key=value ...]

Writes RUN/eval/ (or --out): metrics.json, traces.npz, table.md, termination_hist.png and the
first --record rollouts as MCAP + MP4 (evaluation/run_eval.py describes them). A rerun with the
same settings skips; other settings need --force. key=value overrides apply to the run's saved
config (policies/api.with_overrides: inference settings such as policy.lambda_max,
policy.s_t0, policy.s_t0_fraction, and the task's sim.* settings such as sim.max_steps; a
training setting is refused); --config is ignored (the run's own config is used).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cfgdp_jax.evaluation.rollout import SEED_SETS
from cfgdp_jax.evaluation.run_eval import evaluate
from cfgdp_jax.policies.api import load_run


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory (with checkpoints/)")
    p.add_argument("--out", default=None, help="output directory (default RUN/eval)")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop rollouts (default 100)")
    p.add_argument("--record", type=int, default=3, help="rollouts written as MCAP + MP4 (default 3)")
    p.add_argument("--set", default="test", choices=tuple(SEED_SETS),
                   help="initial conditions: test (reported; default) or selection (for choosing settings)")
    p.add_argument("--seed-offset", type=int, default=None,
                   help="rollout i starts from PRNGKey(offset + i) (default: the first seed of --set)")
    p.add_argument("--max-steps", type=int, default=None, help="default sim.max_steps")
    p.add_argument("--sample-seed", type=int, default=0, help="policy sampling seed")
    p.add_argument("--force", action="store_true", help="redo and overwrite a finished evaluation")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    run_ = load_run(args.run, overrides=args.overrides)
    out = Path(args.out) if args.out else Path(args.run) / "eval"
    offset = SEED_SETS[args.set] if args.seed_offset is None else args.seed_offset
    evaluate(run_, out, episodes=args.episodes, seed_offset=offset, record=args.record,
             max_steps=args.max_steps, sample_seed=args.sample_seed, force=args.force,
             overrides=args.overrides, progress=not args.no_progress)
    return 0
