"""E1's summary: success against the S_t overlap of the release decision, one line a row,
with the floor (DP's memoryless ceiling) and the S_t-only references of each timing level.

    python experiments/e1_figure.py --overlap docs/results/e1_overlap_cpu.json \
        --replan docs/results/e1_replan_imitator_cpu.json \
        --cell "K=2 none@H100:docs/results/clock_e2_paper_h100_seed0.json,docs/results/clock_e2_paper_h100_seed1.json,docs/results/clock_e2_paper_h100_seed2.json" \
        --cell "K=2 low@H200+CPU:docs/results/e1_low_k2_h200_seed0.json+docs/results/e1_low_k2_actstep_h100_seed0.json,docs/results/e1_low_k2_h200_seed1.json,docs/results/e1_low_k2_cpu_seed2.json" \
        --cell "K=2 mid@H200+CPU:docs/results/e1_mid_k2_h200_seed0.json+docs/results/e1_mid_k2_actstep_h100_seed0.json,docs/results/e1_mid_k2_h200_seed1.json,docs/results/e1_mid_k2_cpu_seed2.json" \
        --cell "K=2 high:docs/results/e1_high_k2_cpu_seed0.json,docs/results/e1_high_k2_cpu_seed1.json,docs/results/e1_high_k2_cpu_seed2.json" \
        --cell "K=4 low@H200+CPU:docs/results/e1_low_k4_h200_seed0.json+docs/results/e1_low_k4_actstep_h100_seed0.json,docs/results/e1_low_k4_h200_seed1.json,docs/results/e1_low_k4_cpu_seed2.json" \
        --cell "K=4 mid:docs/results/e1_mid_k4_cpu_seed0.json,docs/results/e1_mid_k4_cpu_seed1.json,docs/results/e1_mid_k4_cpu_seed2.json" \
        --cell "K=4 high@CPU+H200:docs/results/e1_high_k4_cpu_seed0.json,docs/results/e1_high_k4_h200_seed0.json,docs/results/e1_high_k4_cpu_seed1.json" \
        --out-json docs/results/e1_cpu.json --out-fig docs/img/e1_success_vs_overlap_cpu.png

A cell is a level of experiments/e1_overlap.py (its key in --overlap), optionally the machine
its demos and trainings ran on ("K=2 mid@H200:..."; default this CPU), and the clock studies of
its trainings, one per training seed (experiments/e2_grid.py --level; for the level `none`, the
default task's, the unperturbed condition of E2); a seed's rows may come from two studies of the
same test rollouts, "A.json+B.json" (a row from the first that has it). Per row and cell: each seed's success with its
Wilson interval; over seeds the mean and its t interval; the rows paired by pose (the same test
rollouts in every row) against cfgdp-nocfg and dp (evaluation/metrics.paired_difference); and
across the cells, each pair's mean difference with its t interval over the cells (a cell's
value: its mean over seeds). --replan (experiments/e1_replan.py's output) adds the imitator
that re-decides at every replan (T_a of the preset) as a reference. The x axis is the level, its
tick the release decision's overlap.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.evaluation.closed_loop import eval_seeds
from cfgdp_jax.evaluation.metrics import paired_difference, t_interval
from cfgdp_jax.plotting import error_bars, pyplot
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling

ROWS = (("dp", "dp"), ("cfgdp, paper", "cfgdp, the paper's schedule"),
        ("cfgdp, chosen dynamic", "cfgdp, dynamic (chosen on selection)"),
        ("cfgdp, constant", "cfgdp, constant at lambda_max"), ("cfgdp-nocfg", "cfgdp-nocfg"),
        ("act + S_t", "act + S_t (act-step)"))
PAIRS = (("cfgdp, constant at lambda_max", "cfgdp-nocfg"), ("cfgdp, dynamic (chosen on selection)", "cfgdp-nocfg"),
         ("cfgdp-nocfg", "dp"), ("cfgdp, constant at lambda_max", "dp"))


def canonical(label: str) -> str:
    for prefix, name in ROWS:
        if label.startswith(prefix):
            return name
    raise ValueError(f"e1_figure: unknown row {label!r}")


@functools.lru_cache(maxsize=None)
def load_study(path: str) -> dict:
    """A clock study's JSON, read once per path (the summaries read each study per condition;
    callers do not modify it)."""
    return json.loads(Path(path).read_text())


def _seed_rows(entry: str, condition: str) -> list[tuple[str, str, dict, int]]:
    """(path, label, row, the condition's index) of one training seed's studies: `entry` is a
    study, or "A.json+B.json": studies of the same seed's runs under the same conditions and test
    rollouts (e.g. its cfgdp run on one machine, its dp on another), a row taken from the first
    study that has it."""
    out, seen, settings = [], set(), None
    for path in entry.split("+"):
        study = load_study(path)
        if condition not in study["conditions"]:
            raise SystemExit(f"e1_figure: {path} has no condition {condition!r} ({', '.join(study['conditions'])})")
        ci = study["conditions"].index(condition)
        for label, r in study["rows"].items():
            s = {k: r["settings"][k] for k in ("conditions", "episodes", "seed_offset")}
            if settings is not None and s != settings:
                raise SystemExit(f"e1_figure: {entry}: the studies differ in conditions or test rollouts")
            settings = s
            if canonical(label) not in seen:
                seen.add(canonical(label))
                out.append((path, label, r, ci))
    return out


def cell_rows(paths: list[str], condition: str = "none") -> dict:
    """{row: {"seeds": [per seed {success, lo, hi, n}], "mean", "t_lo", "t_hi", "_rollouts": ...}},
    one entry of `paths` a training seed (a study, or "A+B", _seed_rows)."""
    rows: dict = {}
    for slot, entry in enumerate(paths):
        for path, label, r, ci in _seed_rows(entry, condition):
            ok = np.asarray(r["success"][ci], bool)
            rate = r["conditions"][condition]["success_rate"]  # the study's summary, with its Wilson interval
            row = rows.setdefault(canonical(label), {"seeds": [], "_seeds": [], "_values": [], "_slots": []})
            row["_slots"].append(slot)
            row["seeds"].append({"success": rate["value"], "lo": rate["lo"], "hi": rate["hi"], "n": rate["n"],
                                 "study": path, "label": label})
            row["_seeds"].append(np.asarray(eval_seeds(ok.size, r["settings"]["seed_offset"])))
            row["_values"].append(ok.astype(np.float64))
    for row in rows.values():
        s = [x["success"] for x in row["seeds"]]
        row["mean"] = float(np.mean(s))
        row["t_lo"], row["t_hi"] = (t_interval(s) if len(s) > 1 else (None, None))
    return rows


def paired_rows(rows_x: dict, x: str, rows_y: dict, y: str):
    """Row x of cell_rows' rows_x minus row y of rows_y, paired by pose over the training seeds
    both have (the entries of cell_rows' `paths` in which both rows are; metrics.paired_difference);
    None when either is missing or they share no seed. The result's "seeds" says how many."""
    a, b = rows_x.get(x), rows_y.get(y)
    if a is None or b is None:
        return None
    both = [k for k in a["_slots"] if k in b["_slots"]]
    if not both:
        return None
    ia, ib = [a["_slots"].index(k) for k in both], [b["_slots"].index(k) for k in both]
    return paired_difference([a["_seeds"][i] for i in ia], [a["_values"][i] for i in ia],
                             [b["_seeds"][i] for i in ib], [b["_values"][i] for i in ib])


def row_interval(r: dict) -> tuple[float, float]:
    """A cell_rows row's interval: the t interval over its seeds, or its one seed's Wilson."""
    return (r["t_lo"], r["t_hi"]) if r["t_lo"] is not None else (r["seeds"][0]["lo"], r["seeds"][0]["hi"])


def public(rows: dict) -> dict:
    """cell_rows' rows without their per-rollout arrays (for JSON)."""
    return {n: {k: v for k, v in r.items() if not k.startswith("_")} for n, r in rows.items()}


def markdown_table(cells: dict) -> str:
    """docs/evaluation.md's E1 table: a line a cell (K, then the timing level), the S_t-only
    references, then each row's success: one seed's value and Wilson interval, or the mean over
    seeds and its t interval."""
    order = ("none", "low", "mid", "high")

    def fmt(r):
        if r is None:
            return "-"
        lo, hi = row_interval(r)
        if len(r["seeds"]) == 1:
            return f"{100 * r['mean']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"
        return f"{100 * r['mean']:.1f} (t [{100 * lo:.0f}, {100 * hi:.0f}])"

    ref = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    lines = ["| cell | machine, seeds | overlap | floor | replanning imitator | step imitator | step rule | "
             + " | ".join(n for _, n in ROWS) + " |", "| --- " * (7 + len(ROWS)) + "|"]
    for key, c in sorted(cells.items(), key=lambda kc: (kc[1]["K"], order.index(kc[0].split()[1]))):
        base = c["rows"].get("cfgdp-nocfg") or next(iter(c["rows"].values()))
        n = {s["n"] for s in base["seeds"]}
        where = f"{c['machine'].upper() if c['machine'] == 'cpu' else c['machine']}, {len(base['seeds'])}"
        if n != {100}:
            where += f" ({', '.join(map(str, sorted(n)))} rollouts a seed)"
        lines.append(f"| {key} | {where} | {c['overlap_release']:.2f} | {100 * c['memoryless_ceiling']:.1f} | "
                     f"{ref(c['replan_imitation_success'])} | {ref(c['step_imitation_success'])} | "
                     f"{ref(c['step_rule_ceiling'])} | " + " | ".join(fmt(c["rows"].get(nm)) for _, nm in ROWS) + " |")
    return "\n".join(lines)


def across_cells(cells: dict, names) -> dict:
    """Per paired difference in `names`: its mean over the cells that have it (a cell's value:
    its mean over seeds), the t interval over cells, how many cells are above 0 (printed too)."""
    out = {}
    for name in names:
        d = [c["paired"][name]["diff"] for c in cells.values() if name in c["paired"]]
        if len(d) > 1:
            lo, hi = t_interval(d)
            out[name] = {"cells": len(d), "mean": float(np.mean(d)), "t_lo": lo, "t_hi": hi,
                         "per_cell": d, "positive": int(np.sum(np.asarray(d) > 0))}
            print(f"across {len(d)} cells, {name}: {100 * np.mean(d):+.1f} points, t interval "
                  f"[{100 * lo:+.1f}, {100 * hi:+.1f}]; {out[name]['positive']} of {len(d)} above 0")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--overlap", default="docs/results/e1_overlap_cpu.json")
    p.add_argument("--cell", action="append", required=True, help='"K=2 high:STUDY.json[,STUDY.json...]"')
    p.add_argument("--replan", default=None, help="experiments/e1_replan.py's output (the replanning imitator)")
    p.add_argument("--out-json", required=True)
    p.add_argument("--out-fig", required=True)
    a = p.parse_args(argv)
    levels = json.loads(Path(a.overlap).read_text())["results"]
    replan = json.loads(Path(a.replan).read_text()) if a.replan else None
    cells = {}
    for spec in a.cell:
        key, _, paths = spec.partition(":")
        key, _, machine = key.partition("@")
        if key not in levels:
            raise SystemExit(f"e1_figure: --cell {key!r} is no level of {a.overlap} ({', '.join(levels)})")
        K = int(key.split()[0].split("=")[1])
        rows = cell_rows(paths.split(","))
        pairs = {f"{x} - {y}": d for x, y in PAIRS if (d := paired_rows(rows, x, rows, y)) is not None}
        lv = levels[key]
        cells[key] = {"K": K, "overlap_release": lv["pairs"][f"{K - 1}-{K}"]["overlap"],
                      "memoryless_ceiling": memoryless_ceiling(K), "step_rule_ceiling": lv["step_rule_ceiling"],
                      "step_imitation_success": lv.get("step_imitation_success"),
                      "machine": machine or "cpu",
                      "replan_imitation_success": (replan["results"][key]["replan_imitation_success"][
                          str(replan["action_horizon_of_the_preset"])] if replan and key in replan["results"] else None),
                      "rows": public(rows),
                      "paired": pairs}
        print(f"{key}: " + "; ".join(f"{n} {100 * r['mean']:.1f} % ({len(r['seeds'])} seeds)" for n, r in rows.items()))
        for name, d in pairs.items():
            print(f"    {name}: {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    across = across_cells(cells, [f"{x} - {y}" for x, y in PAIRS])
    print(markdown_table(cells))
    fileio.write_json_atomic(Path(a.out_json), {"about": __doc__.split("\n")[0], "cells": cells,
                                                "across_cells": across})

    plt = pyplot()
    ks = sorted({c["K"] for c in cells.values()})
    fig, axes = plt.subplots(1, len(ks), figsize=(5 * len(ks) + 2.6, 4.2), squeeze=False)
    order = ("none", "low", "mid", "high")
    for ax, K in zip(axes[0], ks):
        ref = [(i, levels[f"K={K} {lv}"]) for i, lv in enumerate(order) if f"K={K} {lv}" in levels]
        xs = [i for i, _ in ref]
        ax.plot(xs, [100 * v["step_rule_ceiling"] for _, v in ref], "k--", lw=1, label="step-rule ceiling (S_t only)")
        if all("step_imitation_success" in v for _, v in ref):
            ax.plot(xs, [100 * v["step_imitation_success"] for _, v in ref], "k:", lw=1,
                    label="step imitator, one decision a wait (S_t only)")
        if replan:
            h = str(replan["action_horizon_of_the_preset"])
            pts = [(i, replan["results"][f"K={K} {lv}"]) for i, lv in enumerate(order) if f"K={K} {lv}" in replan["results"]]
            ax.plot([i for i, _ in pts], [100 * r["replan_imitation_success"][h] for _, r in pts], "k-.", lw=1.4,
                    label=f"imitator re-deciding every T_a = {h} steps (S_t only)")
        ax.axhline(100 * memoryless_ceiling(K), color="gray", lw=1, label="DP's ceiling (memoryless)")
        ax.text(0.0, 100 * memoryless_ceiling(K) + 1.5, f"{100 * memoryless_ceiling(K):.1f} %", color="gray", fontsize=8)
        mine = sorted(((order.index(k.split()[1]), c) for k, c in cells.items() if c["K"] == K), key=lambda oc: oc[0])
        for j, (_, name) in enumerate(ROWS):
            pts = [(o, c["rows"][name]) for o, c in mine if name in c["rows"]]
            if not pts:
                continue
            x = [o + 0.04 * (j - 2) for o, _ in pts]  # a little apart, so that the intervals show
            y = [100 * r["mean"] for _, r in pts]
            lo, hi = zip(*(row_interval(r) for _, r in pts))
            ax.errorbar(x, y, yerr=error_bars([r["mean"] for _, r in pts], lo, hi, 100), marker="o", capsize=3,
                        label=name, color=f"C{j}")
        machine = {o: c["machine"] for o, c in mine}
        ax.set_xticks(xs, [f"{order[i]}\n{v['pairs'][f'{K - 1}-{K}']['overlap']:.2f}"
                           + (f"\n({machine[i]})" if machine.get(i, "cpu") != "cpu" else "") for i, v in ref])
        ax.set(title=f"K = {K}", xlabel="timing level (overlap of the release decision)",
               ylabel="success, exactly K (%)", ylim=(0, 102))
        ax.grid(alpha=0.3)
    legend = {}  # every panel's lines (a row may be in one panel only), each label once
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab, h)
    axes[0][-1].legend(legend.values(), legend.keys(), fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fileio.save_figure_atomic(fig, Path(a.out_fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
