"""Statistics helpers any task's dataset statistics may use (tasks/base.Task.dataset_stats)."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def describe(x: np.ndarray) -> dict:
    """{n, mean, std, min, max} of integer values (None where there are none)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    return {"n": int(x.size), "mean": float(x.mean()), "std": float(x.std()),
            "min": int(x.min()), "max": int(x.max())}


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


def describe_lengths(lengths: Sequence[int]) -> dict:
    """{n, mean, std, min, max} of episode lengths (control steps)."""
    return describe(np.asarray(lengths))
