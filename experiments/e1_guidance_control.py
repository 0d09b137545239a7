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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e1_figure import across_cells, cell_rows  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.evaluation.metrics import paired_difference  # noqa: E402

LAMBDA_1 = ["policy.lambda_mode=constant", "policy.lambda_max=1.0"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cell", action="append", required=True,
                   help='"K=2 high:EVAL_DIR:STUDY.json[,EVAL_DIR:STUDY.json ...]" (one pair per training seed)')
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    cells = {}
    for spec in a.cell:
        key, _, rest = spec.partition(":")
        pairs_ = [pair.partition(":")[::2] for pair in rest.split(",")]
        study = cell_rows([st for _, st in pairs_])  # the clock studies' rows, by canonical name
        rows = {"lambda = 1": ([], []), "constant": (study["cfgdp, constant at lambda_max"]["_seeds"],
                                                     study["cfgdp, constant at lambda_max"]["_values"]),
                "cfgdp-nocfg": (study["cfgdp-nocfg"]["_seeds"], study["cfgdp-nocfg"]["_values"])}
        for ev, _ in pairs_:
            m = json.loads((Path(ev) / "metrics.json").read_text())
            if m["settings"]["overrides"] != LAMBDA_1:
                raise SystemExit(f"{ev}: not the lambda = 1 evaluation ({m['settings']['overrides']})")
            rows["lambda = 1"][0].append(np.asarray(m["per_rollout"]["seed"], np.int64))
            rows["lambda = 1"][1].append(np.asarray(m["per_rollout"]["success"], np.float64))
        rate = {n: float(np.mean([v.mean() for v in vals])) for n, (_, vals) in rows.items()}
        pairs = {f"{x} - {y}": paired_difference(*rows[x], *rows[y])
                 for x, y in (("constant", "lambda = 1"), ("lambda = 1", "cfgdp-nocfg"), ("constant", "cfgdp-nocfg"))}
        cells[key] = {"seeds": len(pairs_), "success": rate, "paired": pairs,
                      "constant_rows": [x["label"] for x in study["cfgdp, constant at lambda_max"]["seeds"]]}
        print(f"{key}: " + ", ".join(f"{n} {100 * v:.1f} %" for n, v in rate.items()))
        for n, d in pairs.items():
            print(f"    {n}: {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    across = across_cells(cells, next(iter(cells.values()))["paired"])
    fileio.write_json_atomic(Path(a.out), {"about": __doc__.split("\n\n")[0], "cells": cells, "across_cells": across})
    return 0


if __name__ == "__main__":
    sys.exit(main())
