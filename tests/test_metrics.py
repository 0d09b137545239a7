"""Closed-loop metrics on hand-built task traces, interval formulas, the entropy estimator."""

import numpy as np
import pytest

from cfgdp_jax.evaluation.metrics import (
    bootstrap_interval,
    histogram_entropy,
    rollout_metrics,
    summarize,
    wilson_interval,
)
from cfgdp_jax.sim.spec import PHASE_INDEX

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
    assert s["completion_time_s"]["value"] == pytest.approx(4.55)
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
