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


def replan_imitation_success(rests, action_horizon: int, max_steps: int, starts=None,
                             leave_one_out: bool = True) -> np.ndarray:
    """Per episode, the success of a policy that re-decides at every replan while it waits at
    a look-alike state, where its only cue is S_t, imitating the demos there (exact, by dynamic
    programming over (S_t, count)). step_imitation_success lets it decide once per wait; a
    chunked policy that waits at a look-alike state (a settle, a pause between cycles) samples
    a new action chunk every `action_horizon` steps, and each sample is a new chance to take
    another count's move.

    rests: int [N, K + 1, 2], demo n's wait at the look-alike state with count k = 0..K, from
    a (its first frame) to b (the first frame of the move that ends it): a stroke for k < K,
    which brings demo n to its wait k + 1 at a_{n,k+1}, the release for k = K. The policy waits
    at S_t = t with its own count c; at a replan it copies a demo wait (m, k) drawn uniformly
    from those under way at t (a_{m,k} <= t < b_{m,k}: every waiting frame of the demos at t
    weighs the same; none under way: the nearest in time), so with r = b_{m,k} - t: r >
    action_horizon, it waits the chunk out (next replan at t + action_horizon); else it makes
    that wait's move: for k < K the stroke of demo m (it waits again at a_{m,k+1} with count
    c + 1), for k = K the release, which succeeds if c = K. A count past K, or S_t reaching
    max_steps, fails. starts: the S_t at which each episode's policy first waits (default the
    demos' own a_{n,0}); leave_one_out: episode n does not copy demo n. Disjoint ranges give 1.
    Returns float64 [len(starts)]."""
    rests = np.asarray(rests, np.int64)
    if rests.ndim != 3 or rests.shape[2] != 2 or rests.shape[1] < 2 or rests.shape[0] < 2:
        raise ValueError(f"replan_imitation_success: rests [N, K + 1, 2] with N >= 2, K >= 1, got {rests.shape}")
    if (rests[..., 1] <= rests[..., 0]).any() or (rests[:, 1:, 0] <= rests[:, :-1, 1]).any():
        raise ValueError("replan_imitation_success: every wait must be non-empty and after the one before")
    if action_horizon < 1 or max_steps < 1:
        raise ValueError(f"replan_imitation_success: action_horizon={action_horizon}, max_steps={max_steps}: must be >= 1")
    n, k1 = rests.shape[:2]
    K = k1 - 1
    starts = rests[:, 0, 0] if starts is None else np.asarray(starts, np.int64)
    a, b = rests[..., 0].ravel(), rests[..., 1].ravel()  # the waits, flat: index m * (K + 1) + k
    k_of = np.tile(np.arange(k1), n)
    m_of = np.repeat(np.arange(n), k1)
    nxt = np.where(k_of < K, np.roll(a, -1), -1)  # the next wait's start of the same demo (stroke)
    out = np.zeros(len(starts))
    cs = np.arange(k1)
    for e, t0 in enumerate(starts):
        pool = (m_of != e) if leave_one_out and e < n else np.ones_like(m_of, bool)
        # V[t, c]: the success from waiting at S_t = t with count c; every move goes to a later
        # S_t (t + action_horizon, or the next wait's start), so it fills from max_steps down
        V = np.zeros((max_steps + 1, k1 + 1))  # row max_steps and column K + 1: failures
        for t in range(max_steps - 1, int(t0) - 1, -1):
            under = pool & (a <= t) & (t < b)
            if not under.any():  # beyond every demo's waits: the nearest in time
                dist = np.where(pool, np.maximum(a - t, t - b + 1), np.iinfo(np.int64).max)
                under = dist == dist.min()
            idx = np.flatnonzero(under)
            r = b[idx] - t
            wait, stroke = r > action_horizon, (r <= action_horizon) & (k_of[idx] < K)
            release = (r <= action_horizon) & (k_of[idx] == K)
            v = wait.sum() * V[min(t + action_horizon, max_steps), :k1]
            v = v + V[np.minimum(nxt[idx[stroke]], max_steps)][:, cs + 1].sum(0)
            v = v + release.sum() * (cs == K)
            V[t, :k1] = v / idx.size
        out[e] = V[int(t0), 0]
    return out


def describe_lengths(lengths: Sequence[int]) -> dict:
    """{n, mean, std, min, max} of episode lengths (control steps)."""
    return describe(np.asarray(lengths))
