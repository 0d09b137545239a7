"""Closed-loop metrics of the paper (docs/evaluation.md), interval estimates and the entropy
estimator of Fig. 5.

All per-rollout metrics are pure functions of a rollout's task trace, so they are tested on
hand-built traces and applied unchanged to simulator rollouts:

- success: the episode ended by resting in the end-zone (not by timeout), released, with
  exactly K counted cycles; also "at least K" (success_at_least: K or more cycles, then
  released and retracted), which does not count an extra cycle as a failure;
- repetitive actions: max(0, cycles - K), the redundant screwing cycles (paper, Table I);
  also as extra bolt rotation: max(0, bolt_angle / 60 deg - K), so that strokes that stop
  short of the 45 deg count threshold still show (a demonstrator stroke of the default
  task turns the bolt 60.0 deg, so a perfect demo scores ~0; `legacy` strokes turn it ~61.8
  deg: ~0.06);
- premature stop: the episode ended by resting in the end-zone (the policy retracted and
  stopped) with fewer than K cycles; a rollout that only wanders through the end-zone and
  times out is a timeout, not a premature stop;
- termination step: the control step at which the episode ended (done), or max_steps on
  timeout (the paper's Fig. 4 distribution);
- completion time: termination step / control rate, in seconds, over ALL rollouts (as the
  paper: a timeout counts at the limit, max_steps / control rate, and the timeouts are also
  listed apart); the mean over successful rollouts only is kept beside it.

Beside them: the memoryless ceiling (`memoryless_ceiling`: the best success of a policy that
cannot tell the K + 1 look-alike decision states apart), paired differences between two rows
on the same initial conditions (`paired_difference`) and over-seed t intervals (`t_interval`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax.sim.spec import PHASE_INDEX

# The tightening stroke of one screwing cycle (the task contract: the handle swings +60 deg);
# extra bolt rotation is counted in these units.
CYCLE_ROTATION_RAD = float(np.radians(60.0))


class RolloutMetrics(NamedTuple):
    cycles: np.ndarray  # int [N] cycles counted at the end
    success: np.ndarray  # bool [N]
    repetitive: np.ndarray  # int [N] max(0, cycles - K)
    premature_stop: np.ndarray  # bool [N]
    timeout: np.ndarray  # bool [N]
    termination_step: np.ndarray  # int [N]
    completion_time_s: np.ndarray  # float [N]
    grasped_ever: np.ndarray  # bool [N] the handle was grasped at some step before the end
    extra_rotation: np.ndarray  # float [N] max(0, bolt_angle / 60 deg - K) at the end (NaN: no trace)
    success_at_least: np.ndarray  # bool [N] ended resting, released in the end-zone, >= K cycles


def rollout_metrics(
    cycles: np.ndarray,
    done: np.ndarray,
    grasped: np.ndarray,
    in_end_zone: np.ndarray,
    phase: np.ndarray,
    *,
    required_cycles: int,
    max_steps: int,
    control_hz: float = 10.0,
    bolt_angle: np.ndarray | None = None,
) -> RolloutMetrics:
    """Metrics of N rollouts from their task traces, each an array [N, T] (or [T] for one).

    `done[n, t]` is True from the step the episode ended (by resting in the end-zone); a rollout
    whose `done` never turns True timed out. Traces may be longer than the episode: values after
    the end are ignored. `bolt_angle` [N, T] (rad, accumulated tightening) gives the extra
    rotation; without it that field is NaN.
    """
    cycles, done, grasped, in_end_zone, phase = (
        np.atleast_2d(np.asarray(a)) for a in (cycles, done, grasped, in_end_zone, phase)
    )
    n, t = cycles.shape
    ended = done.any(axis=1)
    end = np.where(ended, done.argmax(axis=1), t - 1)
    rows = np.arange(n)
    final_cycles = cycles[rows, end].astype(np.int64)
    released_in_zone = (~grasped[rows, end]) & in_end_zone[rows, end]
    rested = ended & (phase[rows, end] == PHASE_INDEX["done"])
    success = rested & released_in_zone & (final_cycles == required_cycles)
    # Premature stop: ended by resting in the end-zone (released) with fewer than K cycles.
    premature = rested & released_in_zone & (final_cycles < required_cycles)
    termination = np.where(ended, end, max_steps).astype(np.int64)
    grasped_ever = (grasped & (np.arange(t)[None, :] <= end[:, None])).any(axis=1)
    if bolt_angle is None:
        extra = np.full(n, np.nan)
    else:
        bolt_end = np.atleast_2d(np.asarray(bolt_angle, np.float64))[rows, end]
        extra = np.maximum(0.0, bolt_end / CYCLE_ROTATION_RAD - required_cycles)
    return RolloutMetrics(
        cycles=final_cycles,
        success=success,
        repetitive=np.maximum(0, final_cycles - required_cycles),
        premature_stop=premature,
        timeout=~ended,
        termination_step=termination,
        completion_time_s=termination / float(control_hz),
        grasped_ever=grasped_ever,
        extra_rotation=extra,
        success_at_least=rested & released_in_zone & (final_cycles >= required_cycles),
    )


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
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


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


def memoryless_ceiling(k: int) -> float:
    """The best success of a policy without memory or S_t that must choose "again or stop" at
    K + 1 states it cannot tell apart (the settled grasp before cycle 1 and after each
    cycle's return): stopping with probability p at each, it succeeds with p (1 - p)^K,
    largest at p = 1 / (K + 1): K^K / (K + 1)^(K + 1) (25 % for K = 1, 14.8 % for K = 2)."""
    k = int(k)
    if k < 0:
        raise ValueError(f"memoryless_ceiling: K={k} must be >= 0")
    return float(k ** k / (k + 1) ** (k + 1))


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


def per_rollout_values(m: RolloutMetrics) -> dict:
    """summary key -> (float64 values it averages, is_rate): the one list of Table I's metrics
    (summarize over the rollouts of one run, summarize_seeds over seeds)."""
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    rot = np.asarray(m.extra_rotation, np.float64)
    return {
        "success_rate": (f(m.success), True),
        "success_at_least_rate": (f(m.success_at_least), True),
        "repetitive_actions": (f(m.repetitive), False),
        "premature_stop_rate": (f(m.premature_stop), True),
        "timeout_rate": (f(m.timeout), True),
        "completion_time_s": (f(m.completion_time_s), False),  # all rollouts, timeouts at the limit
        "completion_time_success_s": (f(m.completion_time_s)[np.asarray(m.success, bool)], False),
        "repetitive_rotation": (rot[~np.isnan(rot)], False),
        "termination_step": (f(m.termination_step), False),
        "grasp_rate": (f(m.grasped_ever), True),
        "cycles": (f(m.cycles), False),
    }


def summarize_seeds(per_seed: list, *, seed: int = 0) -> dict:
    """Table I's cells over several training seeds: per metric the mean over seeds of the
    per-seed values (metrics.summarize of each seed's rollouts), a 95 % interval that accounts
    for seeds and rollouts (hierarchical_bootstrap; with one seed: Wilson for rates, the
    rollout bootstrap for means, as summarize), the range over seeds and the rollout count;
    with several seeds also the Student-t interval over the per-seed values (t_lo, t_hi: the
    seeds as the only unit). per_seed: one RolloutMetrics per training seed."""
    if not per_seed:
        raise ValueError("summarize_seeds: no seeds")
    if len(per_seed) == 1:
        one = summarize(per_seed[0], seed=seed)
        return {k: {**v, "seed_min": v["value"], "seed_max": v["value"], "seeds": 1} for k, v in one.items()}
    tables = [per_rollout_values(m) for m in per_seed]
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


def summarize(m: RolloutMetrics, *, seed: int = 0) -> dict:
    """Table-ready means with 95 % intervals (Wilson for rates, bootstrap for means)."""
    out = {}
    for k, (x, is_rate) in per_rollout_values(m).items():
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

