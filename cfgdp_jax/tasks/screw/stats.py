"""Dataset statistics: when does each screwing cycle end (in S_t), and how far apart are they?

docs/sim.md: S_t must carry what the cameras lack, so across the demos the S_t at which
cycle k ends and the S_t at which cycle k+1 ends should barely overlap. `cycle_end_steps`
gives, per episode, the first S_t at which the `cycles` counter reaches k (the control step at
which the tighten stroke of cycle k passed 45 deg); `cycle_end_summary` summarises them.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from cfgdp_jax.tasks.stats import describe, overlap_coefficient, step_threshold_accuracy


def cycle_end_steps(cycles: np.ndarray, num_cycles: int) -> np.ndarray:
    """int64 [num_cycles]: S_t at which cycle k = 1..num_cycles ends; -1 if never reached.

    cycles: int [T], the per-frame cycle counter (non-decreasing in a valid episode). Cycle k
    "ends" at the first frame t with cycles[t] >= k.
    """
    c = np.asarray(cycles)
    if c.ndim != 1:
        raise ValueError(f"cycles: expected shape [T], got {c.shape}")
    k = np.arange(1, num_cycles + 1)
    reached = c[None, :] >= k[:, None]  # [K, T]
    first = np.argmax(reached, axis=1).astype(np.int64)
    return np.where(reached.any(axis=1), first, -1)


def decision_steps(trace, num_cycles: int) -> tuple[int, np.ndarray]:
    """(first, cycle_ends) of one episode (Task.decision_steps): the first frame with the handle
    held (the settled grasp, where a policy first chooses between a stroke and the release; -1
    if never) and cycle_end_steps of its `cycles`."""
    held = np.flatnonzero(np.asarray(trace["grasped"], bool))
    return (int(held[0]) if held.size else -1), cycle_end_steps(np.asarray(trace["cycles"]), num_cycles)


def cycle_end_summary(cycles_per_episode: Iterable[np.ndarray], num_cycles: int) -> dict:
    """Summary of the cycle-end S_t over episodes (JSON-ready).

    Returns {"per_cycle": {"1": {n, mean, std, min, max}, ...} (episodes that reached cycle k),
    "missing": {"k": episodes that never reached k}, "gaps": {"1-2": min S_t of ends of cycle 2
    minus max S_t of ends of cycle 1 (> 0: the two ranges do not overlap), ...},
    "overlap_fraction": {"1-2": fraction of episodes whose cycle-1 end is later than the
    earliest cycle-2 end over all episodes, ...}}.
    """
    ends = np.array([cycle_end_steps(c, num_cycles) for c in cycles_per_episode], dtype=np.int64)
    if ends.size == 0:
        ends = ends.reshape(0, num_cycles)
    per, missing, gaps, overlap = {}, {}, {}, {}
    for k in range(num_cycles):
        col = ends[:, k]
        per[str(k + 1)] = describe(col[col >= 0])
        missing[str(k + 1)] = int((col < 0).sum())
    ovl, acc = {}, {}
    for k in range(num_cycles - 1):
        a, b = ends[:, k], ends[:, k + 1]
        a, b = a[a >= 0], b[b >= 0]
        key = f"{k + 1}-{k + 2}"
        if a.size and b.size:
            gaps[key] = int(b.min() - a.max())
            overlap[key] = float((a >= b.min()).mean())
            ovl[key], acc[key] = overlap_coefficient(a, b), step_threshold_accuracy(a, b)
        else:
            gaps[key], overlap[key], ovl[key], acc[key] = None, None, None, None
    return {"per_cycle": per, "missing": missing, "gaps": gaps, "overlap_fraction": overlap,
            "overlap_coefficient": ovl, "step_threshold_accuracy": acc}


def episode_cycles(dataset) -> list[np.ndarray]:
    """The `cycles` array of each episode of a Dataset (data/dataset.py)."""
    return [dataset.cycles[dataset.episode_slice(e)] for e in range(dataset.num_episodes)]


def dataset_stats(episodes: Sequence[dict], sim_cfg) -> dict:
    """The demos' statistics for dataset.json: the S_t at which each cycle ends."""
    return {"cycle_end_steps": cycle_end_summary([ep["cycles"] for ep in episodes], sim_cfg.cycles)}


__all__ = ["cycle_end_steps", "decision_steps", "cycle_end_summary", "episode_cycles", "dataset_stats"]
