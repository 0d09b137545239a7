"""E1: what re-deciding at every replan costs an ideal S_t-only imitator, from the demos' plans.

    python experiments/e1_replan.py --out docs/results/e1_replan_imitator_cpu.json

The step imitator of experiments/e1_overlap.py (tasks/stats.step_imitation_success) decides
once per look-alike state. A chunked policy decides again at every replan while it waits there
(the settle after each return stroke, the pause before each cycle): tasks/stats.
replan_imitation_success. For each timing level and K this takes the waits at the look-alike
state straight from the demonstrator's plans of the demos' seeds (0 .. N-1, no physics): the
rest with the wrench at 0 and the hand closed, from the end of the close (k = 0) or of cycle
k's return stroke to the start of the next move (a stroke, or the release after cycle K),
merged where segments touch. It gives that imitator's success at action horizons 1, 4, 8 (the
`cpu` preset's T_a) and 16, with the one-decision step imitator and the step-rule ceiling
beside it (from the same demos' decision steps, --overlap).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e1_overlap import level_arguments, level_config  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.config import get_config  # noqa: E402
from cfgdp_jax.sim.scripted import cached_env, episode_keys, init_episode  # noqa: E402
from cfgdp_jax.tasks.screw.demonstrator import MODE_ARC, make_demo  # noqa: E402
from cfgdp_jax.tasks.stats import replan_imitation_success  # noqa: E402

HORIZONS = (1, 4, 8, 16)


def plan_waits(sim_cfg, seeds) -> np.ndarray:
    """int64 [N, K + 1, 2]: each demo's waits at the look-alike state ([first frame, first frame
    of the next move)), from its plan: the runs of touching segments that hold the wrench at 0
    with the hand closed."""
    K = int(sim_cfg.cycles)
    env, demo = cached_env(sim_cfg), make_demo(sim_cfg)
    _, plan = jax.vmap(lambda k: init_episode(env, demo, k))(episode_keys(seeds))
    end, dur = np.asarray(plan.seg_end, np.float64), np.asarray(plan.seg_dur, np.float64)
    closed = float(np.asarray(plan.hb)[0].max())
    hold = ((np.asarray(plan.mode) == MODE_ARC) & (np.abs(np.asarray(plan.wa)) < 1e-6)
            & (np.abs(np.asarray(plan.wb)) < 1e-6) & (np.asarray(plan.ha) == closed) & (np.asarray(plan.hb) == closed))
    out = np.zeros((len(seeds), K + 1, 2), np.int64)
    for n in range(len(seeds)):
        runs, i = [], 0
        while i < hold.shape[1]:
            if hold[n, i]:
                j = i
                while j + 1 < hold.shape[1] and hold[n, j + 1]:
                    j += 1
                runs.append((math.ceil(end[n, i] - dur[n, i]), math.ceil(end[n, j])))
                i = j + 1
            else:
                i += 1
        if len(runs) != K + 1:
            raise RuntimeError(f"seed {seeds[n]}: {len(runs)} waits at the look-alike state, expected K + 1 = {K + 1}")
        out[n] = runs
    return out


def main(argv=None) -> int:
    p = level_arguments(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    p.add_argument("--overlap", default="docs/results/e1_overlap_cpu.json",
                   help="experiments/e1_overlap.py's output: the one-decision references of the same demos")
    p.add_argument("--out", default="runs/e1_replan_imitator.json")
    a = p.parse_args(argv)
    ref = json.loads(Path(a.overlap).read_text())["results"] if Path(a.overlap).exists() else {}
    base = get_config(a.config).sim
    out = {"about": __doc__.split("\n\n")[0], "config": a.config, "episodes": a.episodes,
           "action_horizon_of_the_preset": get_config(a.config).policy.action_horizon, "results": {}}
    for K in a.cycles:
        for name in a.levels:
            t0 = time.time()
            cfg = level_config(base, K, name)
            waits = plan_waits(cfg, list(range(a.episodes)))
            r = {"max_steps": cfg.max_steps,
                 "replan_imitation_success": {str(h): float(replan_imitation_success(waits, h, cfg.max_steps).mean())
                                              for h in HORIZONS},
                 "wait_length_mean": (waits[..., 1] - waits[..., 0]).mean(0).round(1).tolist(),
                 "waits": waits.tolist()}
            key = f"K={K} {name}"
            for f in ("step_imitation_success", "step_rule_ceiling"):
                if key in ref:
                    r[f] = ref[key][f]
            out["results"][key] = r
            print(f"{key:10s}: replanning imitator " + ", ".join(f"T_a={h} {100 * v:.1f} %" for h, v in
                                                              r["replan_imitation_success"].items())
                  + (f"; one decision per wait {100 * r['step_imitation_success']:.1f} %, step rule "
                     f"{100 * r['step_rule_ceiling']:.1f} %" if "step_rule_ceiling" in r else "")
                  + f"; mean waits {r['wait_length_mean']} steps ({time.time() - t0:.0f} s)", flush=True)
            fileio.write_json_atomic(Path(a.out), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
