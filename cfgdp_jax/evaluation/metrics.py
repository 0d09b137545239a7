"""Interval estimates and summaries of closed-loop metrics (docs/evaluation.md), and the
entropy estimator of Fig. 5.

A task declares its metrics (tasks/base.Metric: key, label, rate or mean, how to read the
per-rollout values from its outcomes; the screwing task's are tasks/screw/metrics.py);
`summarize` gives each its mean and 95 % interval over the rollouts of one run (Wilson for
rates, the percentile bootstrap for means), `summarize_seeds` over several training seeds.
Beside them: paired differences between two rows on the same initial conditions
(`paired_difference`) and over-seed t intervals (`t_interval`).

`outcomes` below is a task's per-rollout results: a dict {name: array [N]} (Task.outcomes; a
NamedTuple with _asdict is accepted too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import tasks


# ----------------------------------------------------------------------------------------------
# Intervals
# ----------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % for the default z)."""
    if n <= 0:
        raise ValueError("wilson_interval: n must be > 0")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes={successes} not in [0, {n}]")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval holds p (exactly 0 at no success, 1 at all): centre -/+ half alone can miss it
    # by a rounding error (e.g. 3.5e-18 above 0 at 0 of 100), which a plot's error bar refuses
    return float(min(p, max(0.0, centre - half))), float(max(p, min(1.0, centre + half)))


def bootstrap_interval(
    values: np.ndarray, *, num_resamples: int = 10_000, alpha: float = 0.05, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (1 - alpha)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_interval: no values")
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(num_resamples, x.size))
    means = x[idx].mean(axis=1)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def hierarchical_bootstrap(groups, *, num_resamples: int = 10_000, alpha: float = 0.05,
                           seed: int = 0) -> tuple[float, float]:
    """Percentile interval (1 - alpha) of the mean over training seeds of per-seed means, by a
    two-stage bootstrap: draw the seeds with replacement, then each drawn seed's rollouts with
    replacement. `groups`: one array of per-rollout values per training seed. It accounts for
    the spread between seeds (which pooling all rollouts ignores) and for the rollouts' noise."""
    gs = [np.asarray(g, np.float64).ravel() for g in groups]
    if not gs or any(g.size == 0 for g in gs):
        raise ValueError("hierarchical_bootstrap: every seed needs at least one value")
    rng = np.random.default_rng(seed)
    S = len(gs)
    # stage 2 first, per seed: num_resamples bootstrap means of each seed's rollouts
    within = np.stack([g[rng.integers(0, g.size, size=(num_resamples, g.size))].mean(axis=1) for g in gs])
    pick = rng.integers(0, S, size=(num_resamples, S))  # stage 1: which seeds each resample holds
    means = within[pick, np.arange(num_resamples)[:, None]].mean(axis=1)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


# t_{0.975, df} for df = 1..30 (two-sided 95 %); beyond 30 the Cornish-Fisher expansion
# in 1 / df, within 2e-4 of the exact quantile there
_T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010,
         2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739,
         2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423)
_Z975 = 1.959963984540054


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with `df` >= 1 degrees of freedom."""
    if df < 1:
        raise ValueError(f"t_quantile_975: df={df} must be >= 1")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)


def t_interval(values) -> tuple[float, float]:
    """The 95 % Student-t interval of the mean of `values` (e.g. one value per training seed):
    mean -+ t_{0.975, n-1} s / sqrt(n). Needs n >= 2 (NaN, NaN for fewer)."""
    x = np.asarray(values, np.float64).ravel()
    if x.size < 2:
        return float("nan"), float("nan")
    half = t_quantile_975(x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return float(x.mean() - half), float(x.mean() + half)


def paired_difference(a_seeds, a_values, b_seeds, b_values, *, num_resamples: int = 10_000,
                      alpha: float = 0.05, seed: int = 0) -> dict:
    """Row A minus row B on the same initial conditions, paired by rollout seed.

    a_seeds, a_values (and b_*): one array per training seed (the same number of training
    seeds in both rows: training seed k of A is paired with training seed k of B) of the
    rollout seeds and the per-rollout values. Rollouts are paired by their seed (the seeds in
    both rows of a training seed); D[k, i] = a - b on pose i. Returns {"diff": the mean of D,
    "lo", "hi": the percentile bootstrap interval (1 - alpha) that resamples the poses (the
    same draw for every training seed: they share the poses) and, with several training
    seeds, the training seeds too; "t_lo", "t_hi": the t interval over the per-seed mean
    differences (None with one seed); "per_seed": those means; "n": poses, "seeds"}."""
    if len(a_seeds) != len(b_seeds) or len(a_seeds) != len(a_values) or len(b_seeds) != len(b_values):
        raise ValueError("paired_difference: both rows need seeds and values for the same training seeds")
    if not a_seeds:
        raise ValueError("paired_difference: no training seeds")
    common = None
    for sa, sb in zip(a_seeds, b_seeds):
        c = set(np.asarray(sa, np.int64).tolist()) & set(np.asarray(sb, np.int64).tolist())
        common = c if common is None else common & c
    poses = np.asarray(sorted(common), np.int64)
    if poses.size == 0:
        raise ValueError("paired_difference: the two rows share no initial condition (rollout seed)")

    def on_poses(seeds, values):
        seeds, values = np.asarray(seeds, np.int64), np.asarray(values, np.float64)
        if seeds.shape != values.shape:
            raise ValueError(f"paired_difference: {seeds.shape[0]} seeds for {values.shape[0]} values")
        order = {int(s): i for i, s in enumerate(seeds)}
        return values[[order[int(p)] for p in poses]]

    d = np.stack([on_poses(sa, va) - on_poses(sb, vb)
                  for sa, va, sb, vb in zip(a_seeds, a_values, b_seeds, b_values)])  # [S, N]
    s_n, n = d.shape
    rng = np.random.default_rng(seed)
    ci = np.stack([np.bincount(r, minlength=n) for r in rng.integers(0, n, (num_resamples, n))])  # [R, N]
    cs = (np.stack([np.bincount(r, minlength=s_n) for r in rng.integers(0, s_n, (num_resamples, s_n))])
          if s_n > 1 else np.ones((num_resamples, 1), np.int64))  # [R, S]
    means = np.einsum("rs,sn,rn->r", cs.astype(np.float64), d, ci.astype(np.float64)) / (s_n * n)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    per_seed = d.mean(axis=1)
    t_lo, t_hi = t_interval(per_seed) if s_n > 1 else (None, None)
    return {"diff": float(d.mean()), "lo": float(lo), "hi": float(hi), "t_lo": t_lo, "t_hi": t_hi,
            "per_seed": [float(x) for x in per_seed], "n": int(n), "seeds": int(s_n)}


def as_outcomes(m) -> dict:
    """A task's per-rollout results as a dict of arrays (a NamedTuple's fields, or a mapping)."""
    return {k: np.asarray(v) for k, v in (m._asdict() if hasattr(m, "_asdict") else dict(m)).items()}


def select(m, rows) -> dict:
    """The per-rollout results of the rollouts `rows` (a slice, indices or a mask)."""
    return {k: v[rows] for k, v in as_outcomes(m).items()}


def declared(metrics=None) -> tuple:
    """The metric declarations: a Task's, a sequence of Metric, or (None) the default task's."""
    if metrics is None:
        return tasks.get(tasks.DEFAULT).metrics
    return tuple(metrics.metrics if isinstance(metrics, tasks.Task) else metrics)


def per_rollout_values(m, metrics=None) -> dict:
    """summary key -> (float64 values it averages, is_rate) of every declared metric (`metrics`:
    a Task, its metrics, or None for the default task's): what summarize and summarize_seeds
    average."""
    out = as_outcomes(m)
    return {d.key: (np.asarray(d.values(out), np.float64), d.is_rate) for d in declared(metrics)}


def summarize_seeds(per_seed: list, metrics=None, *, seed: int = 0) -> dict:
    """Table I's cells over several training seeds: per metric the mean over seeds of the
    per-seed values (metrics.summarize of each seed's rollouts), a 95 % interval that accounts
    for seeds and rollouts (hierarchical_bootstrap; with one seed: Wilson for rates, the
    rollout bootstrap for means, as summarize), the range over seeds and the rollout count;
    with several seeds also the Student-t interval over the per-seed values (t_lo, t_hi: the
    seeds as the only unit). per_seed: one task outcome dict per training seed; metrics: as
    per_rollout_values."""
    if not per_seed:
        raise ValueError("summarize_seeds: no seeds")
    if len(per_seed) == 1:
        one = summarize(per_seed[0], metrics, seed=seed)
        return {k: {**v, "seed_min": v["value"], "seed_max": v["value"], "seeds": 1} for k, v in one.items()}
    tables = [per_rollout_values(m, metrics) for m in per_seed]
    out = {}
    for k, (_, is_rate) in tables[0].items():
        groups = [t[k][0] for t in tables if t[k][0].size]  # e.g. a seed without a single success
        if not groups:
            out[k] = {"value": None, "lo": None, "hi": None, "n": 0, "seed_min": None, "seed_max": None,
                      "seeds": 0}
            continue
        per = [float(g.mean()) for g in groups]
        lo, hi = hierarchical_bootstrap(groups, seed=seed)
        t_lo, t_hi = t_interval(per) if len(per) > 1 else (None, None)
        out[k] = {"value": float(np.mean(per)), "lo": lo, "hi": hi, "n": int(sum(g.size for g in groups)),
                  "seed_min": min(per), "seed_max": max(per), "seeds": len(groups), "t_lo": t_lo, "t_hi": t_hi}
        if is_rate:
            out[k]["count"] = int(sum(g.sum() for g in groups))
    return out


def summarize(m, metrics=None, *, seed: int = 0) -> dict:
    """Table-ready means with 95 % intervals (Wilson for rates, bootstrap for means) of every
    declared metric (`metrics`: as per_rollout_values) over the rollouts of `m`."""
    out = {}
    for k, (x, is_rate) in per_rollout_values(m, metrics).items():
        if is_rate:
            c, n = int(np.sum(x)), int(x.size)
            lo, hi = wilson_interval(c, n)
            out[k] = {"value": c / n, "lo": lo, "hi": hi, "count": c, "n": n}
        elif x.size == 0:
            out[k] = {"value": None, "lo": None, "hi": None, "n": 0}
        else:
            lo, hi = bootstrap_interval(x, seed=seed)
            out[k] = {"value": float(x.mean()), "lo": lo, "hi": hi, "n": int(x.size)}
    return out


# ----------------------------------------------------------------------------------------------
# Entropy (Fig. 5)
# ----------------------------------------------------------------------------------------------


def histogram_entropy(samples: jax.Array, *, bins: int = 100, low: float = -1.0, high: float = 1.0) -> jax.Array:
    """Plug-in entropy (nats) of each dimension of `samples` [..., S, D] binned into `bins`
    equal bins over [low, high] (values outside are clipped into the edge bins).

    Returns [..., D]. Summing over D gives an upper bound on the entropy of the joint discretised
    distribution (subadditivity: H(X_1..X_D) <= sum_d H(X_d)). Pure and vmappable.
    """
    x = jnp.asarray(samples)
    idx = jnp.clip(jnp.floor((x - low) / (high - low) * bins), 0, bins - 1).astype(jnp.int32)
    onehot = jax.nn.one_hot(idx, bins, dtype=jnp.float32)  # [..., S, D, bins]
    p = onehot.mean(axis=-3)  # [..., D, bins]
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)

