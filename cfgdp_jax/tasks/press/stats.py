"""The press demos' statistics for dataset.json: the S_t at which each press is counted, and how
far apart the presses' S_t are over the demos (tasks/stats.py's overlap measures)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cfgdp_jax.tasks.screw.stats import cycle_end_steps, cycle_end_summary


def dataset_stats(episodes: Sequence[dict], sim_cfg) -> dict:
    """{"cycle_end_steps": the screwing task's cycle-end summary of the `cycles` counter, here
    the S_t at which press k = 1..K is counted (the key the screwing task's has, which
    `cfgdp demos` prints)}."""
    return {"cycle_end_steps": cycle_end_summary([ep["cycles"] for ep in episodes], sim_cfg.cycles)}


def decision_steps(trace, num_cycles: int) -> tuple[int, np.ndarray]:
    """(first, cycle_ends) of one episode (Task.decision_steps): the first frame the finger tips
    are on the cap (the first touch, the down stroke that follows the first hover's decision
    "press or retract"; -1 if never) and the S_t at which press k = 1..K is counted
    (the screwing task's cycle_end_steps of `cycles`; -1 if never)."""
    touch = np.flatnonzero(np.asarray(trace["pressing"], bool))
    return (int(touch[0]) if touch.size else -1), cycle_end_steps(np.asarray(trace["cycles"]), num_cycles)
