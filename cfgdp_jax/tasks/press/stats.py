"""The press demos' statistics for dataset.json: the S_t at which each press is counted, and how
far apart the presses' S_t are over the demos (tasks/stats.py's overlap measures)."""

from __future__ import annotations

from typing import Sequence

from cfgdp_jax.tasks.screw.stats import cycle_end_summary


def dataset_stats(episodes: Sequence[dict], sim_cfg) -> dict:
    """{"cycle_end_steps": the screwing task's cycle-end summary of the `cycles` counter, here
    the S_t at which press k = 1..K is counted (the key the screwing task's has, which
    `cfgdp demos` prints)}."""
    return {"cycle_end_steps": cycle_end_summary([ep["cycles"] for ep in episodes], sim_cfg.cycles)}
