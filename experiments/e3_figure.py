"""E3's summary: success against the number of demos, and p_uncond 0.3 against 0.1, a line a row.

One line a row (a hollow marker where a cell's machine is not the first), with DP's memoryless
ceiling and the S_t-only replanning imitator of the level drawn; and p_uncond 0.3 against the
default 0.1 on the same demos.

    python experiments/e3_figure.py --level "K=2 high" --replan docs/results/e1_replan_imitator_cpu.json \
        --cell "25@H100:docs/results/e3_sink5_d25_h100_seed0.json,docs/results/e3_sink5_d25_h100_seed1.json,docs/results/e3_sink5_d25_h100_seed2.json" \
        --cell "50@H100:docs/results/e3_sink5_d50_h100_seed0.json,docs/results/e3_sink5_d50_h100_seed1.json,docs/results/e3_sink5_d50_h100_seed2.json" \
        --cell "200@H100+CPU:docs/results/e3_sink5_d200_h100_seed0.json+docs/results/e3_high_k2_sink50_n200_cpu_seed0.json,\
docs/results/e3_sink5_d200_h100_seed1.json+docs/results/e3_high_k2_sink50_n200_cpu_seed1.json,docs/results/e3_sink5_d200_h100_seed2.json" \
        --p-uncond "0.3@H100:docs/results/e3_sink5_pu3_h100_seed0.json,docs/results/e3_sink5_pu3_h100_seed1.json,docs/results/e3_sink5_pu3_h100_seed2.json" \
        --p-uncond-base "200@H100+CPU" --out-json docs/results/e3_sink5.json --out-fig docs/img/e3_success_vs_demos.png

    the control (0.4 mm a cycle: no count in the images), the JSON alone:
    python experiments/e3_figure.py --level "K=2 high" --replan docs/results/e1_replan_imitator_cpu.json \
        --cell "200@CPU:docs/results/e1_high_k2_cpu_seed0.json,docs/results/e1_high_k2_cpu_seed1.json" \
        --p-uncond "0.3@CPU:docs/results/e1_high_k2_pu3_cpu_seed0.json,docs/results/e1_high_k2_pu3_cpu_seed1.json" \
        --p-uncond-base "200@CPU" --out-json docs/results/e1_high_k2_pu3_control_cpu.json

A cell: the number of demos, the machine its demos, trainings and rollouts ran on, and the
clock studies of its trainings, one per training seed (experiments/e2_grid.py with --sim
sim.bolt_sink_mm=..., experiments/e3_cells.txt; a seed's rows may come from two studies of the
same test rollouts, "A.json+B.json", e1_figure.cell_rows). Per row and cell: success with its Wilson
interval (one seed) or the mean over seeds with its t interval, and the rows paired by pose
against dp and cfgdp-nocfg (e1_figure's rows and pairs). In the figure a cell of one seed has
its Wilson interval, of three or more the t interval over seeds, of two both seeds' values (a
dash each; a t interval with one degree of freedom spans most of the axis). --p-uncond: the cfgdp run trained
with that p_uncond (the other settings those of the --p-uncond-base cell), its rows paired by
pose with the base cell's cfgdp rows, dp and cfgdp-nocfg: does a condition dropped more often
in training make the guided rows read the count from the cameras, as dp does?
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e1_figure import PAIRS, ROWS, cell_rows, paired_rows, public, row_interval  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.plotting import error_bars, pyplot  # noqa: E402
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling  # noqa: E402

GUIDED = ("cfgdp, the paper's schedule", "cfgdp, dynamic (chosen on selection)", "cfgdp, constant at lambda_max")


def _spec(spec: str, flag: str) -> tuple[str, str, list[str]]:
    key, sep, paths = spec.partition(":")
    value, _, machine = key.partition("@")
    if not sep or not machine or not paths:
        raise SystemExit(f"e3_figure: {flag} {spec!r}: expected VALUE@MACHINE:STUDY.json[,STUDY.json ...]")
    return value, machine, paths.split(",")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cell", action="append", required=True, help='"DEMOS@MACHINE:STUDY.json[,STUDY.json ...]"')
    p.add_argument("--p-uncond", action="append", default=[], help='"P@MACHINE:STUDY.json[,...]" (cfgdp rows only)')
    p.add_argument("--p-uncond-base", default=None, help='the cell ("DEMOS@MACHINE") the --p-uncond runs differ from')
    p.add_argument("--level", default="K=2 high", help="the timing level of the cells (its S_t-only references)")
    p.add_argument("--replan", default=None, help="experiments/e1_replan.py's output (the replanning imitator)")
    p.add_argument("--out-json", required=True)
    p.add_argument("--out-fig", default=None, help="the figure (none: the JSON alone)")
    a = p.parse_args(argv)
    K = int(a.level.split()[0].split("=")[1])
    replan = None
    if a.replan:
        r = json.loads(Path(a.replan).read_text())
        replan = r["results"][a.level]["replan_imitation_success"][str(r["action_horizon_of_the_preset"])]
    cells, raw = {}, {}
    for spec in a.cell:
        demos, machine, paths = _spec(spec, "--cell")
        rows = cell_rows(paths)
        pairs = {f"{x} - {y}": d for x, y in PAIRS if (d := paired_rows(rows, x, rows, y)) is not None}
        key = f"{demos}@{machine}"
        raw[key] = rows
        cells[key] = {"demos": int(demos), "machine": machine, "rows": public(rows), "paired": pairs}
        print(f"{key}: " + "; ".join(f"{n} {100 * r['mean']:.1f} % ({len(r['seeds'])} seeds)" for n, r in rows.items()))
        for name, d in pairs.items():
            print(f"    {name}: {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    p_uncond = {}
    if a.p_uncond:
        if a.p_uncond_base not in raw:
            raise SystemExit(f"e3_figure: --p-uncond-base {a.p_uncond_base!r} is none of the cells ({', '.join(raw)})")
        base = raw[a.p_uncond_base]
        for spec in a.p_uncond:
            value, machine, paths = _spec(spec, "--p-uncond")
            rows = cell_rows(paths)
            pairs = {}
            for name in GUIDED:
                for other, label in ((name, "p_uncond 0.1"), ("dp", "dp"), ("cfgdp-nocfg", "cfgdp-nocfg")):
                    if (d := paired_rows(rows, name, base, other)) is not None:
                        pairs[f"{name} - {label}"] = d
            p_uncond[f"{value}@{machine}"] = {"p_uncond": float(value), "machine": machine, "base": a.p_uncond_base,
                                              "rows": public(rows), "paired": pairs}
            print(f"p_uncond {value}@{machine}: " + "; ".join(f"{n} {100 * r['mean']:.1f} %" for n, r in rows.items()))
            for name, d in pairs.items():
                print(f"    {name}: {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    fileio.write_json_atomic(Path(a.out_json), {"about": __doc__.split("\n")[0], "level": a.level,
                                                "memoryless_ceiling": memoryless_ceiling(K),
                                                "replan_imitation_success": replan, "cells": cells,
                                                "p_uncond": p_uncond})

    if a.out_fig is None:
        return 0
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.2, 4.4))
    ax.axhline(100 * memoryless_ceiling(K), color="gray", lw=1, label="DP's ceiling (memoryless)")
    if replan is not None:
        ax.axhline(100 * replan, color="k", ls="-.", lw=1.2, label="imitator re-deciding every T_a steps (S_t only)")
    machines = sorted({c["machine"] for c in cells.values()}, key=lambda m: (len(m), m))
    for j, (_, name) in enumerate(ROWS):  # one line a row across the cells; a hollow marker where a
        color = f"C{j}"  # cell's machine is not the first (e.g. rows of two machines, "H100+CPU")
        pts = sorted((c["demos"], c["machine"], c["rows"][name]) for c in cells.values() if name in c["rows"])
        if not pts:
            continue
        shift = 1 + 0.025 * (j - 2)  # a little apart, so that the intervals show
        ax.plot([d * shift for d, _, _ in pts], [100 * r["mean"] for _, _, r in pts], color=color, label=name)
        for d, machine, r in pts:  # one seed: its Wilson interval; three or more: the t interval over
            filled = machine == machines[0]  # seeds; two: both seeds drawn
            ax.plot([d * shift], [100 * r["mean"]], color=color, marker="o" if filled else "s",
                    mfc=color if filled else "none", ls="none")
            seeds = [100 * s["success"] for s in r["seeds"]]
            if len(seeds) == 2:
                ax.plot([d * shift] * 2, seeds, color=color, ls="none", marker="_", ms=9)
                continue
            lo, hi = row_interval(r)
            ax.errorbar([d * shift], [100 * r["mean"]], yerr=error_bars([r["mean"]], [lo], [hi], 100),
                        color=color, capsize=3, ls="none")
    for v in p_uncond.values():  # the guided rows trained with another p_uncond, beside their base cell
        base = cells[v["base"]]
        for j, (_, name) in enumerate(ROWS):
            if name not in v["rows"]:
                continue
            x = base["demos"] * (1 + 0.025 * (j - 2)) * 1.12
            seeds = [100 * s["success"] for s in v["rows"][name]["seeds"]]
            ax.plot([x], [100 * v["rows"][name]["mean"]], color=f"C{j}", marker="*", ms=11, ls="none",
                    label=f"{name}, p_uncond {v['p_uncond']:g} ({v['machine']})")
            ax.plot([x] * len(seeds), seeds, color=f"C{j}", ls="none", marker="_", ms=9)
    ax.set_xscale("log")
    ax.minorticks_off()
    demos = sorted({c["demos"] for c in cells.values()})
    ax.set_xticks(demos, [str(d) for d in demos])
    where = ", ".join(f"{d}: {m}" for d, m in sorted({(c["demos"], c["machine"]) for c in cells.values()}))
    ax.set(title=f"E3: the bolt sinks a visible step a cycle ({a.level})", xlabel=f"demos ({where})",
           ylabel="success, exactly K (%)", ylim=(0, 102))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fileio.save_figure_atomic(fig, Path(a.out_fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
