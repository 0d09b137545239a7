"""`cfgdp` command line: one subcommand per make target.

    cfgdp demos  --config cpu --data data/screw [key=value ...]
    cfgdp train  --policy cfgdp --config cpu --data data/screw --run runs/NAME --seed 0 [key=value ...]

Every subcommand builds its config with `get_config(--config, key=value ...)`; a bad setting
prints one line naming the field and exits with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.runtime import setup_environment

# subcommand -> (module, help). The module has `add_arguments(parser)` and `run(args) -> int`.
COMMANDS = {
    "demos": ("cfgdp_jax.data.demos", "simulate the scripted demonstrator and write MCAP episodes"),
    "train": ("cfgdp_jax.training.train", "train a policy into a run directory (resumes)"),
    "eval": ("cfgdp_jax.evaluation.evaluate", "closed-loop evaluation of a run (metrics, table, MCAP, MP4)"),
    "ablate-lambda": ("cfgdp_jax.evaluation.ablate_lambda", "validation MSE against lambda_max (Fig. 6)"),
    "lambda-study": ("cfgdp_jax.evaluation.lambda_study", "the guidance schedule over a grid, selection set"),
    "entropy": ("cfgdp_jax.evaluation.entropy", "conditional entropy H(A_t|O_t) over time (Fig. 5)"),
    "probe": ("cfgdp_jax.evaluation.probe", "linear probes of a demos directory: stroke 1 vs 2, pre-grasp vs post-release"),
    "paper": ("cfgdp_jax.evaluation.paper", "train, evaluate and ablate everything; write reports/<config>/REPORT.md"),
    "import": ("cfgdp_jax.data.importers.command", "import a robot's ROS 2 bags or a LeRobot dataset as episode files"),
    "export": ("cfgdp_jax.data.export_rosbag2", "export episode files (demos, rollouts) as ROS 2 bags"),
    "video": ("cfgdp_jax.evaluation.film", "re-render recorded rollouts (MCAP) as presentation films (third-person, overlays)"),
    "bench": ("cfgdp_jax.benchmarks.bench", "benchmarks of this machine: physics, policy latency, training, rollouts"),
    "serve": ("cfgdp_jax.serving.server", "serve a run to robots: websocket + msgpack (docs/serving.md)"),
}


def build_parser() -> argparse.ArgumentParser:
    # the command modules import jax and mujoco: the environment first (runtime.py)
    setup_environment()
    p = argparse.ArgumentParser(prog="cfgdp", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, (module, help_) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_)
        sp.add_argument("--config", default="cpu", help="preset: tiny, cpu (default), long, paper")
        sp.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
        mod = importlib.import_module(module)  # COMMANDS names modules as strings: one table
        mod.add_arguments(sp)
        sp.set_defaults(_module=mod)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._module.run(args) or 0)
    except (ConfigError, EpisodeError) as e:
        print(f"cfgdp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cfgdp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
