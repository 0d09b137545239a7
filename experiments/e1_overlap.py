"""E1's timing levels: how much S_t alone still tells the decision states apart in the demos.

    python experiments/e1_overlap.py --episodes 200 --cycles 2 4 --out docs/results/e1_overlap.json

At a decision state the policy chooses "stroke again or release": the settled grasp before cycle
1 and the settle after each cycle (docs/sim.md, "Timing spread"). For each level (the
demonstrator's timing settings, LEVELS) and K, scripted demos without images give the S_t of
each decision: t_0 the first grasped frame, t_k the frame cycle k is counted (k = 1..K). The
table gives, for each pair of successive decisions, the overlap coefficient of their S_t
distributions (tasks/stats.overlap_coefficient: 0 apart, 1 the same) and the best balanced
accuracy of a threshold on S_t (step_threshold_accuracy), and their worst pair. The demo seeds
are the demos' own (0 .. N-1): the same initial conditions under every level.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from cfgdp_jax import runtime

runtime.setup_environment()

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.config import get_config  # noqa: E402
from cfgdp_jax.tasks.screw.stats import cycle_end_steps  # noqa: E402
from cfgdp_jax.tasks.stats import (overlap_coefficient, step_imitation_success, step_rule_ceiling,  # noqa: E402
                                   step_threshold_accuracy)
from cfgdp_jax.sim.scripted import generate_episodes  # noqa: E402

# E1's levels: the default demonstrator (the episode's speed factor, pauses before cycle 1 only)
# and three levels of timing spread between cycles (a factor per cycle, a pause between cycles)
LEVELS = {
    "none": {},
    "low": {"cycle_speed_spread": 0.1, "cycle_pause_steps": 16},
    "mid": {"cycle_speed_spread": 0.2, "cycle_pause_steps": 48},
    "high": {"cycle_speed_spread": 0.3, "cycle_pause_steps": 96},
}


def level_config(base, K: int, level: str):
    """The sim config of `level` with K cycles; its timeout leaves 100 steps beyond the slowest
    demo (at least the base's)."""
    from cfgdp_jax.tasks.screw.demonstrator import max_demo_steps

    cfg = dataclasses.replace(base, cycles=K, **LEVELS[level])
    cfg = dataclasses.replace(cfg, max_steps=max(base.max_steps, max_demo_steps(cfg) + 100))
    cfg.validate()
    return cfg


def decision_steps(ep: dict, K: int) -> np.ndarray:
    """int64 [K + 1]: S_t of the grasp (t_0) and of the count of cycles 1..K (-1: not reached)."""
    grasped = np.asarray(ep["grasped"], bool)
    t0 = int(np.argmax(grasped)) if grasped.any() else -1
    return np.r_[t0, cycle_end_steps(ep["cycles"], K)]


def level_overlap(sim_cfg, seeds) -> dict:
    K = int(sim_cfg.cycles)
    eps = generate_episodes(sim_cfg, seeds, render=False)
    t = np.stack([decision_steps(ep, K) for ep in eps])  # [N, K + 1]
    return {"success": float(np.mean([ep["meta"]["success"] for ep in eps])),
            "length_mean": float(np.mean([ep["meta"]["length"] for ep in eps])), **decision_summary(t)}


def decision_summary(t: np.ndarray) -> dict:
    """What the decision steps [N, K + 1] of a level's demos give: each pair's overlap and
    threshold accuracy, the step-rule ceiling and the step imitator's success."""
    K = t.shape[1] - 1
    pairs = {}
    for k in range(K):
        a, b = t[:, k][t[:, k] >= 0], t[:, k + 1][t[:, k + 1] >= 0]
        pairs[f"{k}-{k + 1}"] = {"overlap": overlap_coefficient(a, b), "threshold_accuracy": step_threshold_accuracy(a, b),
                                 "range_a": [int(a.min()), int(a.max())], "range_b": [int(b.min()), int(b.max())]}
    return {"step_rule_ceiling": step_rule_ceiling(t), "step_imitation_success": step_imitation_success(t),
            "decision_mean": t.mean(0).round(1).tolist(), "decision_std": t.std(0).round(1).tolist(),
            "pairs": pairs, "max_overlap": max(p["overlap"] for p in pairs.values()),
            "min_threshold_accuracy": min(p["threshold_accuracy"] for p in pairs.values()),
            "decision_steps": t.tolist()}


def level_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options that pick the levels' demos: --config, --episodes, --cycles, --levels."""
    p.add_argument("--config", default="cpu")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--cycles", type=int, nargs="+", default=[2, 4])
    p.add_argument("--levels", nargs="+", default=list(LEVELS))
    return p


def main(argv=None) -> int:
    p = level_arguments(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    p.add_argument("--out", default="runs/e1_overlap.json")
    p.add_argument("--from-json", default=None,
                   help="recompute the summaries from the decision steps stored in this output of an earlier run "
                        "(no demos), into --out")
    a = p.parse_args(argv)
    if a.from_json:
        out = json.loads(Path(a.from_json).read_text())
        for key, r in out["results"].items():
            r.update(decision_summary(np.asarray(r["decision_steps"], np.int64)))
            print(f"{key}: step-rule ceiling {100 * r['step_rule_ceiling']:.1f} %, step imitator "
                  f"{100 * r['step_imitation_success']:.1f} %", flush=True)
        fileio.write_json_atomic(Path(a.out), out)
        return 0
    base = get_config(a.config).sim
    out = {"config": a.config, "episodes": a.episodes, "levels": {k: LEVELS[k] for k in a.levels}, "results": {}}
    for K in a.cycles:
        for name in a.levels:
            t0 = time.time()
            cfg = level_config(base, K, name)
            r = level_overlap(cfg, range(a.episodes))
            r["max_steps"] = cfg.max_steps
            out["results"][f"K={K} {name}"] = r
            print(f"K={K} {name:5s}: max overlap {r['max_overlap']:.2f}, min threshold accuracy "
                  f"{r['min_threshold_accuracy']:.2f}, step-rule ceiling {100 * r['step_rule_ceiling']:.1f} %, step imitator {100 * r['step_imitation_success']:.1f} %, demos {100 * r['success']:.0f} % success, "
                  f"decisions at {r['decision_mean']} +- {r['decision_std']} ({time.time() - t0:.0f} s)", flush=True)
            fileio.write_json_atomic(Path(a.out), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
