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


def step_imitation_success(t, bandwidth: float = 3.0) -> float:
    """The success of a policy whose only cue at the K + 1 look-alike decision states is S_t
    and which imitates the demos there: at S_t = s it releases with the demos' probability that
    a decision at s is the K-th, r(s) = P(k = K | S_t = s), and strokes again otherwise; it
    keeps the demos' timing. Episode n then succeeds with prod_{k<K} (1 - r(t_nk)) * r(t_nK).
    r is a Gaussian-kernel estimate (bandwidth in control steps) over the other episodes'
    decisions (leave one episode out, so an episode does not vote for itself). t is [N, K + 1]
    decision steps (the grasp, then the count of each cycle). Disjoint ranges give 1; decisions
    whose S_t tells nothing (every k alike) give r = 1 / (K + 1), the memoryless optimum
    K^K / (K+1)^(K+1). Below `step_rule_ceiling` wherever the ranges overlap: an imitator
    copies the demos' spread, a threshold does not."""
    t = np.asarray(t, np.float64)
    if t.ndim != 2 or t.shape[1] < 2 or t.shape[0] < 2:
        raise ValueError(f"step_imitation_success: decision steps [N, K + 1] with N >= 2, K >= 1, got shape {t.shape}")
    if (t < 0).any():
        raise ValueError("step_imitation_success: every decision must be reached (no -1 steps)")
    if not bandwidth > 0:
        raise ValueError(f"step_imitation_success: bandwidth must be > 0, got {bandwidth}")
    n, k1 = t.shape
    w = np.exp(-0.5 * ((t[:, :, None, None] - t[None, None, :, :]) / bandwidth) ** 2)  # [N, K+1, N, K+1]
    w[np.arange(n), :, np.arange(n), :] = 0.0  # leave the episode itself out
    den = w.sum(axis=(2, 3))
    r = np.divide(w[..., -1].sum(axis=2), den, out=np.zeros((n, k1)), where=den > 0)
    return float(np.mean(np.prod(1.0 - r[:, :-1], axis=1) * r[:, -1]))


def describe_lengths(lengths: Sequence[int]) -> dict:
    """{n, mean, std, min, max} of episode lengths (control steps)."""
    return describe(np.asarray(lengths))
