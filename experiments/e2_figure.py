"""E2 over training seeds: success against the clock perturbation, one line a row, with DP's
ceiling drawn, from the clock studies of experiments/clock_e2.py --grid (one per training seed).

    python experiments/e2_figure.py --study docs/results/clock_e2_paper_h100_seed0.json \
        --study docs/results/clock_e2_paper_h100_seed1.json --study docs/results/clock_e2_paper_h100_seed2.json \
        --out-json docs/results/clock_e2_paper_h100.json --out-fig docs/img/clock_e2_paper_h100.png

Per condition and row (experiments/e1_figure.cell_rows): each seed's success with its Wilson
interval, the mean over seeds and its t interval; the rows paired by pose against cfgdp-nocfg
and dp (bootstrap over poses and seeds, evaluation/metrics.paired_difference). Three panels:
the arm held d steps at the grasp, held d steps after cycle 1 (S_t counting on), and a slower
arm. Prints the table of means (markdown) for docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from e1_figure import PAIRS, ROWS, cell_rows, load_study, paired_rows, public, row_interval  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.evaluation.clock_study import Condition  # noqa: E402
from cfgdp_jax.plotting import error_bars, pyplot  # noqa: E402
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling  # noqa: E402

E2_PAIRS = (*PAIRS, ("act + S_t (act-step)", "cfgdp-nocfg"))


def summarize(paths: list[str]) -> dict:
    """{condition label: {"condition", "rows": cell_rows without arrays, "paired": {...}}} over the
    studies (the same conditions in each, checked)."""
    studies = [load_study(p) for p in paths]
    conds = [Condition(**c) for c in next(iter(studies[0]["rows"].values()))["settings"]["conditions"]]
    for p, s in zip(paths, studies):
        if s["conditions"] != [c.label for c in conds]:
            raise SystemExit(f"e2_figure: {p} has conditions {s['conditions']}, {paths[0]} {[c.label for c in conds]}")
    out = {}
    for c in conds:
        rows = cell_rows(paths, c.label)
        pairs = {f"{x} - {y}": d for x, y in E2_PAIRS if (d := paired_rows(rows, x, rows, y)) is not None}
        out[c.label] = {"condition": c._asdict(), "rows": public(rows), "paired": pairs}
    return out


def table(summary: dict, order: list[str] | None = None) -> str:
    """The means over seeds (t interval; one seed: Wilson), one line a row, one column a
    condition (in `order`, e.g. the JSON's "order": its keys are stored sorted)."""
    labels = list(order or summary)
    head = "| row | " + " | ".join(labels) + " |\n| --- |" + " --- |" * len(labels)
    lines = [head]
    for _, name in ROWS:
        cells = []
        for lab in labels:
            r = summary[lab]["rows"].get(name)
            if r is None:
                cells.append("-")
                continue
            lo, hi = row_interval(r)
            cells.append(f"{100 * r['mean']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]")
        if any(x != "-" for x in cells):
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(path: Path, summary: dict, K: int) -> None:
    plt = pyplot()
    conds = [Condition(**v["condition"]) for v in summary.values()]
    base = next(c for c in conds if c.hold_steps == 0 and c.arm_speed == 1.0)
    panels = [("held at the grasp", "hold d (control steps; S_t counts on)",
               [base, *sorted((c for c in conds if c.hold_steps and c.hold_at == 0), key=lambda c: c.hold_steps)],
               lambda c: c.hold_steps),
              ("held after cycle 1", "hold d (control steps; S_t counts on)",
               [base, *sorted((c for c in conds if c.hold_steps and c.hold_at == 1), key=lambda c: c.hold_steps)],
               lambda c: c.hold_steps),
              ("a slower arm", "arm speed (x the demos')",
               [base, *sorted((c for c in conds if c.arm_speed != 1.0), key=lambda c: -c.arm_speed)],
               lambda c: c.arm_speed)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), sharey=True)
    for ax, (title, xlabel, cs, xof) in zip(axes, panels):
        for j, (_, name) in enumerate(ROWS):
            pts = [(xof(c), summary[c.label]["rows"][name]) for c in cs if name in summary[c.label]["rows"]]
            if not pts:
                continue
            step = 0.012 if title == "a slower arm" else 0.6  # a little apart, so that the intervals show
            x = [v + step * (j - 2.5) for v, _ in pts]
            y = [100 * r["mean"] for _, r in pts]
            lo, hi = zip(*(row_interval(r) for _, r in pts))
            ax.errorbar(x, y, yerr=error_bars([r["mean"] for _, r in pts], lo, hi, 100), marker="o", ms=4,
                        capsize=3, color=f"C{j}", label=name)
        ax.axhline(100 * memoryless_ceiling(K), color="gray", ls="--", lw=1, label="DP's ceiling (memoryless)")
        ax.set(title=title, xlabel=xlabel, ylim=(0, 102))
        if title == "a slower arm":
            ax.invert_xaxis()
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success, exactly K (%)")
    axes[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--study", action="append", required=True, help="a clock_study.json, one per training seed")
    p.add_argument("--out-json", required=True)
    p.add_argument("--out-fig", required=True)
    a = p.parse_args(argv)
    summary = summarize(a.study)
    ks = {r["required_cycles"] for s in a.study for r in load_study(s)["rows"].values()}
    if len(ks) != 1:
        raise SystemExit(f"e2_figure: the studies mix tasks of K = {sorted(ks)}")
    K = ks.pop()
    print(table(summary))
    for lab, v in summary.items():
        for name, d in v["paired"].items():
            print(f"{lab}: {name} {100 * d['diff']:+.1f} points [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]")
    fileio.write_json_atomic(Path(a.out_json), {"about": __doc__.split("\n")[0], "studies": a.study,
                                                "memoryless_ceiling": memoryless_ceiling(K), "order": list(summary),
                                                "conditions": summary})
    figure(Path(a.out_fig), summary, K)
    return 0


if __name__ == "__main__":
    sys.exit(main())
