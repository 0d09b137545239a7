"""E1's control for guidance: the cfgdp run's own conditional branch (a constant lambda = 1,
no extrapolation) against the same run at the chosen lambda_max and against cfgdp-nocfg.

    python experiments/e1_guidance_control.py --out docs/results/e1_guidance_control_cpu.json \
        --cell "K=2 high:runs/e1-high-k2/cfgdp-seed0/eval_test_const10:docs/results/e1_high_k2_cpu_seed0.json" ...

The constant lambda beats cfgdp-nocfg across E1's cells, but the two are separate trainings
(cfgdp drops the condition in a share of its windows). The cfgdp run rolled out at lambda = 1
(`cfgdp eval --run RUN --set test --episodes 100 policy.lambda_mode=constant
policy.lambda_max=1.0 --out RUN/eval_test_const10`) splits the difference: lambda_max against
lambda = 1 is guidance alone (one training), lambda = 1 against cfgdp-nocfg is the training
alone (no guidance in either). A cell: its level, then per training seed the evaluation
directory at lambda = 1 and the clock study of that seed (experiments/e2_grid.py), whose
constant and cfgdp-nocfg rows are the other two; pairs by pose (evaluation/metrics.
paired_difference), and across cells the mean with its t interval.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.evaluation.closed_loop import eval_seeds
from cfgdp_jax.evaluation.metrics import paired_difference, t_interval


def study_row(study: dict, prefix: str):
    label = next(k for k in study["rows"] if k.startswith(prefix))
    r = study["rows"][label]
    ok = np.asarray(r["success"][study["conditions"].index("none")], np.float64)
    return label, np.asarray(eval_seeds(ok.size, r["settings"]["seed_offset"])), ok


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cell", action="append", required=True,
                   help='"K=2 high:EVAL_DIR:STUDY.json[,EVAL_DIR:STUDY.json ...]" (one pair per training seed)')
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    cells, across = {}, {}
    for spec in a.cell:
        key, _, rest = spec.partition(":")
        rows = {"lambda = 1": ([], []), "constant": ([], []), "cfgdp-nocfg": ([], [])}
        labels = set()
        for pair in rest.split(","):
            ev, _, st = pair.partition(":")
            m = json.loads((Path(ev) / "metrics.json").read_text())
            if m["settings"]["overrides"] != ["policy.lambda_mode=constant", "policy.lambda_max=1.0"]:
                raise SystemExit(f"{ev}: not the lambda = 1 evaluation ({m['settings']['overrides']})")
            rows["lambda = 1"][0].append(np.asarray(m["per_rollout"]["seed"], np.int64))
            rows["lambda = 1"][1].append(np.asarray(m["per_rollout"]["success"], np.float64))
            study = json.loads(Path(st).read_text())
            for name, prefix in (("constant", "cfgdp, constant lambda"), ("cfgdp-nocfg", "cfgdp-nocfg")):
                label, seeds, ok = study_row(study, prefix)
                labels.add(label)
                rows[name][0].append(seeds)
                rows[name][1].append(ok)
        rate = {n: float(np.mean([v.mean() for v in vals])) for n, (_, vals) in rows.items()}
        pairs = {f"{x} - {y}": paired_difference(*rows[x], *rows[y])
                 for x, y in (("constant", "lambda = 1"), ("lambda = 1", "cfgdp-nocfg"), ("constant", "cfgdp-nocfg"))}
        cells[key] = {"seeds": len(rows["lambda = 1"][0]), "success": rate, "paired": pairs,
                      "constant_rows": sorted(labels - {"cfgdp-nocfg"})}
        print(f"{key}: " + ", ".join(f"{n} {100 * v:.1f} %" for n, v in rate.items()))
        for n, d in pairs.items():
            print(f"    {n}: {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    for name in next(iter(cells.values()))["paired"]:
        d = [c["paired"][name]["diff"] for c in cells.values()]
        if len(d) > 1:
            lo, hi = t_interval(d)
            across[name] = {"cells": len(d), "mean": float(np.mean(d)), "t_lo": lo, "t_hi": hi, "per_cell": d}
            print(f"across {len(d)} cells, {name}: {100 * np.mean(d):+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]")
    fileio.write_json_atomic(Path(a.out), {"about": __doc__.split("\n\n")[0], "cells": cells, "across_cells": across})
    return 0


if __name__ == "__main__":
    sys.exit(main())
