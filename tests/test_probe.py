"""The linear probe (cfgdp_jax/evaluation/probe.py) against closed forms and hand-made traces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfgdp_jax.evaluation import probe


def test_fit_logistic_matches_the_closed_form_of_one_binary_feature():
    # With one 0/1 feature and no penalty the maximum-likelihood fit reproduces the two
    # conditional frequencies: sigmoid(b) = P(y=1 | x=0), sigmoid(w + b) = P(y=1 | x=1).
    x = np.array([0] * 10 + [1] * 8, np.float64)[:, None]
    y = np.array([1] * 3 + [0] * 7 + [1] * 6 + [0] * 2)
    w, b = probe.fit_logistic(x, y, l2=0.0)
    assert abs(b - math.log(3 / 7)) < 1e-8
    assert abs(w[0] + b - math.log(6 / 2)) < 1e-8


def test_probe_separates_a_separable_set_and_stays_at_chance_on_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1200, 5))
    y = (x[:, 0] - 0.5 * x[:, 3] > 0).astype(int)
    r = probe.logistic_probe(x[:800], y[:800], x[800:], y[800:])
    assert r.accuracy > 0.97 and not r.at_chance and r.n == 400
    y_noise = rng.integers(0, 2, 1200)
    r = probe.logistic_probe(x[:800], y_noise[:800], x[800:], y_noise[800:])
    assert r.at_chance and abs(r.accuracy - 0.5) < 0.08
    assert r.chance == max(y_noise[800:].mean(), 1 - y_noise[800:].mean())
    # the interval is Wilson's: at 0.5 on 400 frames, 0.5 -+ 1.96 sqrt(0.25 / 400) to 1e-3
    half = 1.96 * math.sqrt(0.25 / 400)
    lo, hi = probe.wilson_interval(200, 400)
    assert abs(lo - (0.5 - half)) < 1e-3 and abs(hi - (0.5 + half)) < 1e-3
    r = probe.logistic_probe(x[:800], y[:800], x[800:], np.ones(400, int))  # one class only
    assert r.chance == 1.0


def _trace():
    """An episode of 40 frames: grasp engages at frame 5, released after frame 30; two
    strokes of 60 deg (frames 8-13, 20-25), creep of 0.01 deg while closing and opening."""
    deg = math.radians
    turn = np.zeros(40)
    turn[5:7] = deg(0.01)  # creep while the hand closes: no stroke
    turn[8:14] = deg(10.0)
    turn[20:26] = deg(10.0)
    turn[29] = deg(0.05)  # creep while the hand opens
    bolt = np.concatenate([[0.0], np.cumsum(turn)[:-1]])  # frame t+1 has turned by turn[t]
    grasped = np.zeros(40, bool)
    grasped[5:31] = True
    q = np.tile(np.arange(40, dtype=np.float64)[:, None], (1, 7))
    return {"bolt_angle": bolt, "grasped": grasped, "qpos": q}


def test_stroke_and_grasp_frames_of_a_hand_made_trace():
    ep = _trace()
    idx, lab = probe.stroke_frames(ep)
    np.testing.assert_array_equal(idx, list(range(8, 14)) + list(range(20, 26)))
    np.testing.assert_array_equal(lab, [1] * 6 + [2] * 6)
    idx, lab = probe.grasp_frames(ep, window=3)
    np.testing.assert_array_equal(idx, [2, 3, 4, 31, 32, 33])
    np.testing.assert_array_equal(lab, [0, 0, 0, 1, 1, 1])
    x, y, tr = probe.probe_dataset([ep, ep], ["train", "val"], "stroke", "qpos+change", head=2)
    np.testing.assert_array_equal(x[:4, 0], [8, 9, 20, 21])  # first two frames of each stroke
    np.testing.assert_array_equal(x[:, 7:], 1.0)  # qpos change since the previous frame
    np.testing.assert_array_equal(y, [0, 0, 1, 1] * 2)
    np.testing.assert_array_equal(tr, [True] * 4 + [False] * 4)


def test_feature_scale_is_the_spread_over_all_train_frames():
    ep = _trace()
    ep["qpos"][:, 2] = 1e-6 * np.sin(np.arange(40))  # a joint the demos hold still (jitter)
    other = {**ep, "qpos": ep["qpos"] * 3.0}
    s = probe.feature_scale([ep, other], ["train", "val"], "qpos+change")
    q = ep["qpos"]
    assert s.shape == (14,)
    np.testing.assert_allclose(s[0], 1.0 / q[:, 0].std())
    np.testing.assert_allclose(s[7], 1.0, atol=1e-12)  # every change is 1: std 0 -> unit scale
    assert s[2] == 1.0 and s[9] == 1.0  # the still joint keeps its raw units


def test_probe_rejects_bad_input():
    ep = _trace()
    with pytest.raises(ValueError, match="question"):
        probe.probe_episodes([ep], ["train"], "cycles")
    with pytest.raises(ValueError, match="split"):
        probe.probe_episodes([ep], ["test"], "stroke")
    with pytest.raises(ValueError, match="features"):
        probe.frame_features(ep, np.array([1]), "pixels")
    with pytest.raises(ValueError, match="images"):
        probe.frame_features({**ep, "head": np.zeros((40, 0, 0, 3)), "wrist": np.zeros((40, 0, 0, 3))},
                             np.array([1]), "images")
