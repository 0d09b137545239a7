"""Pool finished evaluations of several training seeds into Table I rows, as `cfgdp paper` does.

    python experiments/pool_seeds.py --seeds 0 1 2 \
        --row "dp=runs/dp-cpu-seed{seed}/eval" \
        --row "cfgdp, the paper's schedule=runs/cfgdp-cpu-seed{seed}/eval" \
        --json docs/results/table1_cpu_default_3seeds.json

Each --row is LABEL=PATTERN, PATTERN an evaluation directory (its metrics.json, written by
`cfgdp eval`) with {seed} for the training seed. Per metric: the mean over seeds, a 95 %
interval over seeds and rollouts (two-stage bootstrap, metrics.summarize_seeds) and the range
over seeds, printed as the report's markdown table; --json also writes the table and the
per-seed summaries. A row with a missing evaluation is an error naming the file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cfgdp_jax import fileio
from cfgdp_jax.evaluation.paper import per_seed_summaries, pooled_table, table_md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--row", action="append", required=True, metavar="LABEL=PATTERN")
    p.add_argument("--json", default=None, help="also write the table and per-seed rows here")
    a = p.parse_args(argv)
    evals, sources = {}, {}
    for spec in a.row:
        label, sep, pattern = spec.rpartition("=")
        if not sep or not label or "{seed}" not in pattern:
            p.error(f"--row {spec!r}: expected LABEL=PATTERN with {{seed}} in PATTERN")
        files = [Path(pattern.format(seed=k)) / "metrics.json" for k in a.seeds]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            print(f"pool_seeds: row {label!r}: no evaluation at {', '.join(missing)}", file=sys.stderr)
            return 2
        evals[label] = [json.loads(f.read_text()) for f in files]
        sources[label] = [str(f) for f in files]
    table = pooled_table(evals)
    print(table_md(table, len(a.seeds)))
    if a.json:
        fileio.write_json_atomic(a.json, {"seeds": a.seeds, "table": table, "per_seed": per_seed_summaries(evals),
                                          "sources": sources})
    return 0


if __name__ == "__main__":
    sys.exit(main())
