"""Dataset statistics: when does each screwing cycle end (in S_t), and how far apart are they?

docs/sim.md: S_t must carry what the cameras lack, so across the demos the S_t at which
cycle k ends and the S_t at which cycle k+1 ends should barely overlap. `cycle_end_steps`
gives, per episode, the first S_t at which the `cycles` counter reaches k (the control step at
which the tighten stroke of cycle k passed 45 deg); `cycle_end_summary` summarises them.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np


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


def _describe(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    return {"n": int(x.size), "mean": float(x.mean()), "std": float(x.std()),
            "min": int(x.min()), "max": int(x.max())}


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
        per[str(k + 1)] = _describe(col[col >= 0])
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


def overlap_coefficient(a: Sequence[int], b: Sequence[int]) -> float:
    """How much two samples of S_t (integer control steps; e.g. where cycle k and cycle k + 1
    end over the demos) share: sum over t of min(p_a(t), p_b(t)) of their empirical
    distributions. 0: disjoint ranges (S_t alone tells the two decisions apart); 1: the same
    distribution (S_t says nothing)."""
    a, b = np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel()
    if a.size == 0 or b.size == 0:
        raise ValueError("overlap_coefficient: needs two non-empty samples")
    lo = min(a.min(), b.min())
    n = int(max(a.max(), b.max()) - lo + 1)
    pa = np.bincount(a - lo, minlength=n) / a.size
    pb = np.bincount(b - lo, minlength=n) / b.size
    return float(np.minimum(pa, pb).sum())


def step_threshold_accuracy(a: Sequence[int], b: Sequence[int]) -> float:
    """The best balanced accuracy with which a rule on S_t alone ("before a threshold: a,
    from it on: b") tells a sample of the earlier decision (a) from the later one (b): 1 when
    every a < every b, 0.5 when S_t carries nothing. The cue a policy that reads only S_t has."""
    a, b = np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel()
    if a.size == 0 or b.size == 0:
        raise ValueError("step_threshold_accuracy: needs two non-empty samples")
    thr = np.unique(np.concatenate([a, b, [max(a.max(), b.max()) + 1]]))
    tpr = (a[None, :] < thr[:, None]).mean(1)  # a called a
    tnr = (b[None, :] >= thr[:, None]).mean(1)  # b called b
    return float(max(0.5, np.max((tpr + tnr) / 2)))


def step_rule_ceiling(t) -> float:
    """The best success of a policy whose only cue at the look-alike decision states is S_t and
    which keeps the demos' timing: "release once S_t >= theta", best theta. It succeeds where
    t_{K-1} < theta <= t_K (every earlier decision says stroke, the K-th says release); t is
    [N, K + 1] decision steps. With disjoint ranges it is 1; it is what the overlap costs a
    perfect step-conditioned policy (the cycle counts of decision k stand for the settle that
    follows them, a constant offset up to the cycle's own speed)."""
    t = np.asarray(t, np.int64)
    if t.ndim != 2 or t.shape[1] < 2 or t.shape[0] == 0:
        raise ValueError(f"step_rule_ceiling: decision steps [N, K + 1] with K >= 1, got shape {t.shape}")
    a, b = t[:, -2], t[:, -1]
    thetas = np.unique(np.r_[a + 1, b])
    return float(max(((a < th) & (th <= b)).mean() for th in thetas))


def episode_cycles(dataset) -> list[np.ndarray]:
    """The `cycles` array of each episode of a Dataset (data/dataset.py)."""
    return [dataset.cycles[dataset.episode_slice(e)] for e in range(dataset.num_episodes)]


def describe_lengths(lengths: Sequence[int]) -> dict:
    """{n, mean, std, min, max} of episode lengths (control steps)."""
    return _describe(np.asarray(lengths))


__all__ = ["cycle_end_steps", "cycle_end_summary", "episode_cycles", "describe_lengths"]
