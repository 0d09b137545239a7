"""The loss curve of a run (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from cfgdp_jax import fileio
from cfgdp_jax.plotting import pyplot


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """Rows of a metrics.jsonl (lines that do not parse, e.g. cut by a kill, are skipped)."""
    rows = []
    p = Path(path)
    if p.exists():
        for line in p.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return rows


def plot_loss_curve(metrics_path: str | os.PathLike, out_png: str | os.PathLike) -> None:
    """Training loss (log_every means) and validation loss against step, log-scale y."""
    plt = pyplot()
    rows = read_metrics(metrics_path)
    tr = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    va = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
    ve = [(r["step"], r["val_loss_eval"]) for r in rows if "val_loss_eval" in r]
    am = [(r["step"], r["val_action_mse"]) for r in rows if "val_action_mse" in r]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if tr:
        ax.plot(*zip(*tr), label="train loss (eps MSE)" if not ve else "train loss", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="val loss (eps MSE, EMA)" if not ve else "val loss (training mode, EMA)", ms=3)
    if ve:
        ax.plot(*zip(*ve), "^-", label="val loss (no dropout, EMA)", ms=3)
    if am:
        ax.plot(*zip(*am), "s--", label="val action MSE (DDIM, EMA)", ms=3)
    ax.set_xlabel("step")
    ax.set_ylabel("MSE (normalised units)")
    if tr or va:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if tr or va or am:
        ax.legend()
    ax.set_title(Path(out_png).parent.name)
    fig.tight_layout()
    try:
        fileio.save_figure_atomic(fig, out_png, dpi=100)
    finally:
        plt.close(fig)
