"""Closed-loop metrics on hand-built task traces, interval formulas, the entropy estimator."""

import numpy as np
import pytest

from cfgdp_jax.evaluation.metrics import (
    bootstrap_interval,
    hierarchical_bootstrap,
    histogram_entropy,
    paired_difference,
    summarize,
    summarize_seeds,
    t_interval,
    t_quantile_975,
    wilson_interval,
)
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling, rollout_metrics
from cfgdp_jax.tasks.screw.spec import PHASE_INDEX

K = 2
T = 60


def _trace(n_cycles: int, retract: bool, end_step: int | None):
    """A rollout: grasp at 5, one cycle every 10 steps, release, end-zone, rest, done."""
    cycles = np.zeros(T, int)
    grasped = np.zeros(T, bool)
    zone = np.zeros(T, bool)
    phase = np.full(T, PHASE_INDEX["reach"])
    done = np.zeros(T, bool)
    grasped[5:] = True
    phase[5:] = PHASE_INDEX["screw"]
    for c in range(n_cycles):
        cycles[10 + 10 * c:] = c + 1
    if retract:
        rel = 10 + 10 * n_cycles
        grasped[rel:] = False
        phase[rel:] = PHASE_INDEX["retract"]
        zone[rel + 5:] = True
        phase[rel + 5:] = PHASE_INDEX["rest"]
    if end_step is not None:
        done[end_step:] = True
        phase[end_step:] = PHASE_INDEX["done"]
    return cycles, done, grasped, zone, phase


def _metrics(*traces):
    arrs = [np.stack(a) for a in zip(*traces)]
    return rollout_metrics(*arrs, required_cycles=K, max_steps=600)


def test_two_cycles_then_retract_is_success():
    m = _metrics(_trace(2, True, 45))
    assert m.success[0] and m.repetitive[0] == 0 and not m.premature_stop[0] and not m.timeout[0]
    assert m.termination_step[0] == 45 and m.completion_time_s[0] == pytest.approx(4.5)


def test_three_cycles_is_one_repetitive_action():
    m = _metrics(_trace(3, True, 55))
    assert not m.success[0] and m.repetitive[0] == 1 and m.cycles[0] == 3


def test_one_cycle_then_retract_is_premature_stop():
    m = _metrics(_trace(1, True, 35))
    assert not m.success[0] and m.premature_stop[0] and m.repetitive[0] == 0


def test_timeout():
    m = _metrics(_trace(5, False, None))
    assert m.timeout[0] and not m.success[0] and m.termination_step[0] == 600
    assert m.repetitive[0] == 3 and not m.premature_stop[0]


def test_wandering_through_the_end_zone_then_timeout_is_not_a_premature_stop():
    # One cycle, release, into the end-zone, but never rests there long enough: timeout.
    m = _metrics(_trace(1, True, None))
    assert m.timeout[0] and not m.premature_stop[0] and not m.success[0]


def test_batch_and_summary():
    m = _metrics(_trace(2, True, 45), _trace(3, True, 55), _trace(1, True, 35), _trace(2, True, 46))
    assert m.success.tolist() == [True, False, False, True]
    s = summarize(m)
    assert s["success_rate"]["value"] == 0.5
    assert s["repetitive_actions"]["value"] == 0.25
    # completion time over ALL rollouts (4.5, 5.5, 3.5, 4.6 s), and over the successes apart
    assert s["completion_time_s"]["value"] == pytest.approx(4.525)
    assert s["completion_time_success_s"]["value"] == pytest.approx(4.55)
    lo, hi = s["success_rate"]["lo"], s["success_rate"]["hi"]
    assert 0 < lo < 0.5 < hi < 1


def test_wilson_against_closed_form():
    # Reference values computed by hand from the Wilson formula (z = 1.96).
    lo, hi = wilson_interval(8, 10)
    z = 1.959963984540054
    p, n = 0.8, 10
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert (lo, hi) == pytest.approx((c - h, c + h))
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(0, 20)[1] > 0.1
    assert wilson_interval(20, 20)[1] == pytest.approx(1.0) and wilson_interval(20, 20)[0] < 0.9
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_wilson_interval_holds_the_rate_exactly_at_every_count():
    # the closed form's centre -/+ half misses 0 (or 1) by a rounding error for many n
    # (0 of 100: 3.5e-18), which made an error bar of a 0 % row negative
    for n in range(1, 401):
        for k in sorted({0, 1, n // 3, n - 1, n}):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def test_bootstrap_covers_mean_and_shrinks():
    rng = np.random.default_rng(0)
    small = rng.normal(3.0, 1.0, 30)
    big = rng.normal(3.0, 1.0, 3000)
    lo_s, hi_s = bootstrap_interval(small)
    lo_b, hi_b = bootstrap_interval(big)
    assert lo_s < small.mean() < hi_s and lo_b < 3.0 < hi_b
    assert (hi_b - lo_b) < 0.25 * (hi_s - lo_s)
    # Normal-theory width for the large sample: 2 * 1.96 * sigma / sqrt(n).
    assert (hi_b - lo_b) == pytest.approx(2 * 1.96 / np.sqrt(3000), rel=0.15)


def test_entropy_uniform_point_mass_and_two_points():
    rng = np.random.default_rng(0)
    uniform = rng.uniform(-1, 1, size=(200_000, 7)).astype(np.float32)
    h = np.asarray(histogram_entropy(uniform))
    assert h.shape == (7,)
    np.testing.assert_allclose(h, np.log(100), atol=2e-3)
    point = np.full((100, 7), 0.3, np.float32)
    np.testing.assert_allclose(np.asarray(histogram_entropy(point)), 0.0, atol=1e-7)
    # Two equally likely values in different bins: log 2 per dimension.
    two = np.repeat(np.array([[-0.5], [0.5]], np.float32), 50, axis=0) * np.ones((1, 3), np.float32)
    np.testing.assert_allclose(np.asarray(histogram_entropy(two)), np.log(2), atol=1e-6)
    # Vectorised over a leading axis (timesteps), values outside the range clipped into edge bins.
    batch = np.stack([point[:, :3], two, np.full((100, 3), 5.0, np.float32)])
    hb = np.asarray(histogram_entropy(batch))
    np.testing.assert_allclose(hb, [[0, 0, 0], [np.log(2)] * 3, [0, 0, 0]], atol=1e-6)


def test_grasp_rate_counts_grasps_before_the_end_only():
    never = _trace(0, False, None)
    never[2][:] = False  # the hand never closes on the handle
    late = _trace(2, True, 45)
    late_grasp = late[2].copy()
    late_grasp[:] = False
    late_grasp[50:] = True  # "grasped" only after the episode ended: ignored
    late = (late[0], late[1], late_grasp, late[3], late[4])
    m = _metrics(_trace(2, True, 45), never, late)
    assert m.grasped_ever.tolist() == [True, False, False]
    s = summarize(m)
    assert s["grasp_rate"]["count"] == 1 and s["cycles"]["value"] == pytest.approx(4 / 3)


def test_completion_time_counts_a_timeout_at_the_limit():
    m = _metrics(_trace(2, True, 45), _trace(5, False, None))
    s = summarize(m)
    assert m.completion_time_s.tolist() == pytest.approx([4.5, 60.0])  # 600 steps at 10 Hz
    assert s["completion_time_s"]["value"] == pytest.approx((4.5 + 60.0) / 2)
    assert s["completion_time_success_s"]["value"] == pytest.approx(4.5)
    assert s["timeout_rate"]["value"] == 0.5 and s["timeout_rate"]["count"] == 1


def _bolt(strokes_deg):
    """Accumulated bolt angle (rad) [T]: tightening strokes of the given sizes, one every 10
    steps from step 10 (each turns the bolt linearly over 5 steps)."""
    b = np.zeros(T)
    acc = 0.0
    for i, d in enumerate(strokes_deg):
        t0 = 10 + 10 * i
        b[t0:t0 + 5] = acc + np.radians(d) * np.arange(1, 6) / 5
        acc += np.radians(d)
        b[t0 + 5:] = acc
    return b


def test_extra_rotation_counts_partial_strokes():
    # Two full strokes and a 30 deg one that never reaches the 45 deg count: 2 cycles counted
    # (no repetitive action), but half a stroke of extra rotation.
    tr_partial = _trace(2, True, 45)
    tr_three = _trace(3, True, 55)
    arrs = [np.stack(a) for a in zip(tr_partial, tr_three)]
    bolt = np.stack([_bolt([60, 60, 30]), _bolt([60, 60, 60])])
    m = rollout_metrics(*arrs, required_cycles=K, max_steps=600, bolt_angle=bolt)
    assert m.repetitive.tolist() == [0, 1]
    assert m.extra_rotation == pytest.approx([0.5, 1.0])
    short = rollout_metrics(*[a[:1] for a in arrs], required_cycles=K, max_steps=600,
                            bolt_angle=_bolt([60, 40])[None])
    assert short.extra_rotation[0] == 0.0  # fewer than K strokes: no extra rotation
    assert np.isnan(_metrics(tr_partial).extra_rotation[0])  # no bolt trace: unknown
    assert summarize(m)["repetitive_rotation"]["value"] == pytest.approx(0.75)


def test_hierarchical_bootstrap_sees_the_spread_between_seeds():
    # Two seeds, one never succeeds, one always: the mean over seeds of a resample is 0, 0.5
    # or 1 with probabilities 1/4, 1/2, 1/4 (no noise within a seed), so the 95 % interval is
    # [0, 1]; pooling the 200 rollouts would give about 0.5 +- 0.07.
    lo, hi = hierarchical_bootstrap([np.zeros(100), np.ones(100)])
    assert (lo, hi) == (0.0, 1.0)
    p_lo, p_hi = bootstrap_interval(np.r_[np.zeros(100), np.ones(100)])
    assert p_hi - p_lo < 0.2
    # Seeds from one distribution: about the pooled rollout bootstrap's width.
    rng = np.random.default_rng(1)
    groups = [rng.random(300) < 0.8 for _ in range(3)]
    lo, hi = hierarchical_bootstrap(groups)
    p_lo, p_hi = bootstrap_interval(np.concatenate(groups))
    assert lo < np.mean(np.concatenate(groups)) < hi
    assert 0.7 < (hi - lo) / (p_hi - p_lo) < 2.0
    with pytest.raises(ValueError):
        hierarchical_bootstrap([np.zeros(3), np.zeros(0)])


def test_summarize_seeds_is_the_mean_over_seeds():
    seed_a = _metrics(_trace(2, True, 45), _trace(1, True, 35), _trace(2, True, 45), _trace(3, True, 55))
    seed_b = _metrics(_trace(2, True, 45), _trace(2, True, 47))
    s = summarize_seeds([seed_a, seed_b])
    sr = s["success_rate"]
    assert sr["value"] == pytest.approx((0.5 + 1.0) / 2)  # not the pooled 4 / 6
    assert (sr["seed_min"], sr["seed_max"]) == (0.5, 1.0) and sr["n"] == 6 and sr["count"] == 4
    assert sr["lo"] <= 0.5 and sr["hi"] == 1.0
    one = summarize_seeds([seed_a])
    assert one["success_rate"]["lo"] == pytest.approx(wilson_interval(2, 4)[0])  # one seed: Wilson


def test_demo_selection_and_test_seed_sets_are_disjoint():
    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.demos import episode_seeds
    from cfgdp_jax.evaluation import closed_loop as R

    demos = episode_seeds(get_config("cpu"))
    assert demos[0] == 0 and len(demos) == 200
    sets = {"demos": demos, "selection": R.seed_set("selection", 100_000), "test": R.seed_set("test", 100_000)}
    R.check_disjoint(sets)  # the defaults never overlap
    assert R.seed_set("test", 2) == [30_000_000, 30_000_001] and R.seed_set("selection", 1) == [20_000_000]
    assert R.seed_set("dev", 1) == [10_000_000]  # the former test range, readable as the dev set
    R.check_disjoint({**sets, "dev": R.seed_set("dev", 100_000)})
    # the demos stay below every closed-loop range: data.seed 100 reaches the dev range, 300 the test range
    with pytest.raises(ValueError, match="demos and dev"):
        R.check_disjoint({**sets, "dev": R.seed_set("dev", 300),
                          "demos": episode_seeds(get_config("cpu", ["data.seed=100"]))})
    with pytest.raises(ValueError, match="demos and test"):
        R.check_disjoint({**sets, "demos": episode_seeds(get_config("cpu", ["data.seed=300"]))})
    # every set holds 10_000_000 seeds, so no set runs into the next
    for a, b in (("dev", "selection"), ("selection", "test")):
        assert R.SEED_SETS[a] + R.SEED_RANGE <= R.SEED_SETS[b]
    with pytest.raises(ValueError, match="past its range"):
        R.seed_set("selection", R.SEED_RANGE + 1)
    with pytest.raises(ValueError, match="selection and test"):
        R.check_disjoint({"selection": R.seed_set("selection", 3), "test": R.eval_seeds(3, 20_000_002)})
    with pytest.raises(ValueError, match="unknown"):
        R.seed_set("train", 3)


def test_at_least_k_success_counts_extra_cycles_but_not_fewer_or_no_retraction():
    """"At least K cycles, then retracted": K or more cycles, released, rested in the end-zone."""
    m = _metrics(_trace(2, True, 45), _trace(3, True, 55), _trace(4, True, 59), _trace(1, True, 35),
                 _trace(3, False, None), _trace(2, True, None))
    np.testing.assert_array_equal(m.success, [True, False, False, False, False, False])
    np.testing.assert_array_equal(m.success_at_least, [True, True, True, False, False, False])
    assert not (m.success_at_least & m.premature_stop).any()  # fewer than K never counts
    s = summarize(m)
    assert s["success_at_least_rate"]["count"] == 3 and s["success_rate"]["count"] == 1
    # still grasping at the end (never released) is no success of either kind
    cycles, done, grasped, zone, phase = _trace(3, True, 55)
    grasped = np.ones_like(grasped)
    m2 = rollout_metrics(cycles, done, grasped, zone, phase, required_cycles=K, max_steps=600)
    assert not m2.success_at_least[0] and not m2.success[0]


@pytest.mark.parametrize("k", range(0, 7))
def test_memoryless_ceiling_is_the_brute_force_maximum(k):
    """K^K / (K+1)^(K+1) against p (1 - p)^K maximised over a fine grid of p, and against a
    simulated memoryless policy at its best p."""
    p = np.linspace(0.0, 1.0, 200_001)
    brute = (p * (1 - p) ** k).max()
    assert memoryless_ceiling(k) == pytest.approx(brute, abs=1e-9)
    assert p[(p * (1 - p) ** k).argmax()] == pytest.approx(1 / (k + 1), abs=1e-5)
    # a policy stopping with probability p at each of K + 1 look-alike states succeeds when it
    # first stops at the (K + 1)-th
    rng = np.random.default_rng(k)
    first_stop = rng.geometric(1 / (k + 1), size=400_000)  # 1-based index of the first stop
    assert np.mean(first_stop == k + 1) == pytest.approx(memoryless_ceiling(k), abs=4e-3)


def test_memoryless_ceiling_values():
    assert memoryless_ceiling(1) == 0.25 and memoryless_ceiling(2) == pytest.approx(4 / 27)
    assert round(100 * memoryless_ceiling(2), 1) == 14.8 and memoryless_ceiling(0) == 1.0
    with pytest.raises(ValueError):
        memoryless_ceiling(-1)


def test_t_interval_against_scipy_and_by_hand():
    st = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 5, 10, 29, 30, 31, 40, 60, 200):
        assert t_quantile_975(df) == pytest.approx(st.t.ppf(0.975, df), abs=2e-4)
    x = np.array([0.95, 0.97, 0.93])
    lo, hi = t_interval(x)
    half = 4.3027 * x.std(ddof=1) / np.sqrt(3)
    assert (lo, hi) == pytest.approx((x.mean() - half, x.mean() + half))
    assert all(np.isnan(t_interval([1.0])))
    s = summarize_seeds([rollout_metrics(*[np.stack(a) for a in zip(*[_trace(2, True, 45)] * n + [_trace(3, True, 55)] * (4 - n))],
                                         required_cycles=K, max_steps=600) for n in (1, 2, 3)])
    per = np.array([0.25, 0.5, 0.75])
    assert (s["success_rate"]["t_lo"], s["success_rate"]["t_hi"]) == pytest.approx(t_interval(per))
    assert s["success_at_least_rate"]["value"] == 1.0  # three cycles are at least two


def test_paired_difference_against_a_direct_computation():
    rng = np.random.default_rng(0)
    n = 50
    seeds = np.arange(1000, 1000 + n)
    pose = rng.normal(size=n)  # a pose effect both rows share
    a = pose + 0.3 + 0.1 * rng.normal(size=n)
    b = pose + 0.1 * rng.normal(size=n)
    perm = rng.permutation(n)  # row b lists its rollouts in another order: paired by seed, not by index
    d = paired_difference([seeds], [a], [seeds[perm]], [b[perm]], num_resamples=4000, seed=7)
    assert d["diff"] == pytest.approx(np.mean(a - b)) and d["n"] == n and d["seeds"] == 1
    # one training seed: the percentile bootstrap of the mean of a - b over the poses, draw for draw
    r = np.random.default_rng(7)
    means = (a - b)[r.integers(0, n, (4000, n))].mean(axis=1)
    assert (d["lo"], d["hi"]) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))
    assert d["t_lo"] is None
    # pairing removes the shared pose effect: far narrower than unpaired intervals
    lo_a, hi_a = bootstrap_interval(a)
    assert d["hi"] - d["lo"] < 0.3 * (hi_a - lo_a)
    # several training seeds: poses and seeds resampled, the same pose draw for every seed
    S = 3
    A = [pose + 0.3 + 0.1 * s + 0.1 * rng.normal(size=n) for s in range(S)]
    B = [pose + 0.1 * rng.normal(size=n) for _ in range(S)]
    d3 = paired_difference([seeds] * S, A, [seeds] * S, B, num_resamples=2000, seed=3)
    D = np.stack(A) - np.stack(B)
    assert d3["diff"] == pytest.approx(D.mean()) and d3["per_seed"] == pytest.approx(D.mean(axis=1).tolist())
    r = np.random.default_rng(3)
    ip, isd = r.integers(0, n, (2000, n)), r.integers(0, S, (2000, S))
    direct = np.array([D[isd[j]][:, ip[j]].mean() for j in range(2000)])
    assert (d3["lo"], d3["hi"]) == pytest.approx(tuple(np.quantile(direct, [0.025, 0.975])))
    assert (d3["t_lo"], d3["t_hi"]) == pytest.approx(t_interval(D.mean(axis=1)))
    # only the poses both rows hold are paired; none in common, or a seed count that differs: refused
    part = paired_difference([seeds[:30]], [a[:30]], [seeds[10:]], [b[10:]], num_resamples=100)
    assert part["n"] == 20 and part["diff"] == pytest.approx(np.mean(a[10:30] - b[10:30]))
    with pytest.raises(ValueError, match="share no initial condition"):
        paired_difference([seeds[:10]], [a[:10]], [seeds[10:]], [b[10:]])
    with pytest.raises(ValueError, match="same training seeds"):
        paired_difference([seeds] * 2, [a, a], [seeds], [b])
