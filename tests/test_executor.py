"""policies/executor.py against hand-made windows and a numpy reference: the observation window
and its padding at the episode start, the executed slice, each execution mode; and the runner
of one robot (api.PolicyRunner) through it. The policy is an analytic stand-in whose chunk spells
out the window it saw (no network: nothing to train, almost nothing to compile)."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.diffusion.guidance import guidance_from_config
from cfgdp_jax.policies import api, executor
from cfgdp_jax.policies import normalizer as norm_lib
from cfgdp_jax.policies.base import DataSpec, Policy

H = W = 4
A = 7
SCALE = 1000.0  # chunk[b, h, j] = S_t of window frame (j mod T_o) + SCALE * h


def frames(n: int) -> list[dict]:
    """n raw observations; frame t has S_t = t and qpos t."""
    return [{"head": np.full((H, W, 3), t, np.uint8), "wrist": np.zeros((H, W, 3), np.uint8),
             "qpos": np.full(A, t, np.float32), "timestep": t} for t in range(n)]


def spelled_chunk(ts: list[float], horizon: int) -> np.ndarray:
    """The stand-in's chunk [horizon, A] for a window of S_t values `ts` (numpy)."""
    ts = np.asarray(ts, np.float64)
    return np.array([[ts[j % len(ts)] + SCALE * h for j in range(A)] for h in range(horizon)])


def stand_in_run(t_o: int, horizon: int, t_a: int, execution: str, k: float = 0.01):
    cfg = get_config("tiny", ["policy.name=act", f"policy.obs_horizon={t_o}", f"policy.horizon={horizon}",
                              f"policy.action_horizon={t_a}", "image_height=4", "image_width=4",
                              "crop_height=0", "crop_width=0", f"act.ensemble_k={k}", "policy.s_t0=10"])

    def sample(params, obs, key, guidance):
        ts = obs["timestep"]  # [B, T_o]
        h = jnp.arange(horizon, dtype=jnp.float32)[None, :, None]
        j = jnp.arange(A) % t_o
        chunk = ts[:, j][:, None, :] + SCALE * h
        return chunk, jnp.full(ts.shape[:1], 0.25, jnp.float32)

    pol = Policy(name="stand-in", init=lambda key: {}, loss=None, sample=sample, obs_horizon=t_o,
                 horizon=horizon, action_horizon=t_a, execution=execution)
    spec = DataSpec(image_height=H, image_width=W)
    ones = np.array([[-1.0] * A, [1.0] * A])  # the identity normaliser: joint units = normalised
    norm = norm_lib.fit_normalizer(ones, ones, (H, W))
    return api.LoadedRun(cfg, pol, {}, norm, spec, 0, Path("-"), guidance_from_config(cfg.policy))


@pytest.fixture(autouse=True)
def _own_programs(monkeypatch):
    """The stand-in's programs are not shared with real runs of the same config."""
    monkeypatch.setattr(api, "_SHARED", {})


def test_window_pads_the_episode_start_with_its_first_frame():
    assert executor.window_indices(0, 2) == [0, 0]
    assert executor.window_indices(1, 3) == [0, 0, 1]
    assert executor.window_indices(4, 3) == [2, 3, 4]
    assert executor.window_indices(7, 1) == [7]
    fr = [{"t": np.array([10 * i, 10 * i + 1])} for i in range(5)]  # batches of 2 environments
    assert executor.stack_window(fr[:1], 3)["t"].tolist() == [[0, 1], [0, 1], [0, 1]]
    assert executor.stack_window(fr[:2], 3, axis=1)["t"].tolist() == [[0, 0, 10], [1, 1, 11]]
    assert executor.stack_window(fr, 2, axis=1)["t"].tolist() == [[30, 40], [31, 41]]
    with pytest.raises(ValueError, match="no frames"):
        executor.stack_window([], 2)


def test_executed_slice_starts_at_the_current_frame():
    chunk = np.arange(16)
    assert chunk[executor.executed_slice(2, 8)].tolist() == list(range(1, 9))
    assert chunk[executor.executed_slice(1, 4)].tolist() == [0, 1, 2, 3]
    assert chunk[executor.executed_slice(3, 5)].tolist() == [2, 3, 4, 5, 6]


def test_exec_steps_per_mode_and_unknown_mode_refused():
    assert executor.exec_steps(stand_in_run(2, 8, 3, "chunk").policy) == 3
    assert executor.exec_steps(stand_in_run(2, 8, 3, "temporal_ensemble").policy) == 1
    bad = stand_in_run(2, 8, 3, "chunk")
    bad = bad._replace(policy=bad.policy._replace(execution="sideways"))
    with pytest.raises(ConfigError, match="execution mode 'sideways'"):
        executor.make_step(bad)
    with pytest.raises(ConfigError, match="execution mode 'sideways'"):
        api.PolicyRunner(bad)


def test_chunk_mode_executes_the_slice_of_the_window_it_saw():
    t_o, horizon, t_a = 3, 8, 3
    run = stand_in_run(t_o, horizon, t_a, "chunk")
    step = executor.make_step(run)
    assert step.exec_steps == t_a and step.init(2) is None
    fr = frames(6)
    win = executor.stack_window([{k: np.stack([f[k], f[k]]) for k in f} for f in fr[:2]], t_o, axis=1)
    state, actions, lam = step.act(run.params, win, None, jax.random.PRNGKey(0), run.guidance)
    assert state is None and actions.shape == (2, t_a, A) and np.allclose(lam, 0.25)
    want = spelled_chunk([0, 0, 1], horizon)[2:5]  # frames 0, 0, 1; rows T_o - 1 .. T_o - 2 + T_a
    np.testing.assert_array_equal(np.asarray(actions[1]), want)
    # the runner: act at t = 0, 3 (open-loop steps observed), windows [0, 0, 0] then [1, 2, 3]
    runner = api.PolicyRunner(run)
    a0 = runner.act(fr[0])
    runner.observe(fr[1])
    runner.observe(fr[2])
    assert runner.window()["timestep"].tolist() == [0, 1, 2]
    a3 = runner.act(fr[3])
    np.testing.assert_array_equal(a0, spelled_chunk([0, 0, 0], horizon)[2:5])
    np.testing.assert_array_equal(a3, spelled_chunk([1, 2, 3], horizon)[2:5])
    assert runner.info["lambda"] == 0.25
    runner.reset()  # a new episode pads with its own first frame
    np.testing.assert_array_equal(runner.act(fr[4]), spelled_chunk([4, 4, 4], horizon)[2:5])


def ensembled_reference(chunks: list[np.ndarray], t: int, k: float) -> np.ndarray:
    """ACT's temporal ensembling in numpy: every chunk c_s (predicted at step s, its rows from
    the current frame on) that covers step t holds the prediction c_s[t - s]; weights exp(-k i),
    i = 0 for the oldest, normalised."""
    preds = [c[t - s] for s, c in enumerate(chunks[:t + 1]) if 0 <= t - s < len(c)]
    w = np.exp(-k * np.arange(len(preds)))
    return (w[:, None] * np.array(preds)).sum(0) / w.sum()


@pytest.mark.parametrize("t_o", [1, 2])
def test_temporal_ensemble_mode_matches_a_numpy_reference(t_o):
    horizon, k = 5, 0.3
    run = stand_in_run(t_o, horizon, 2, "temporal_ensemble", k=k)
    runner = api.PolicyRunner(run)
    fr = frames(8)
    got = [runner.act(f) for f in fr]
    assert all(a.shape == (1, A) for a in got)
    # the chunk each step predicted (the window of frames t - T_o + 1 .. t, padded), from the
    # current frame on: rows T_o - 1 ..
    windows = {1: [[t] for t in range(8)], 2: [[0, 0]] + [[t - 1, t] for t in range(1, 8)]}[t_o]
    chunks = [spelled_chunk(w, horizon)[t_o - 1:] for w in windows]
    for t in range(8):
        np.testing.assert_allclose(got[t][0], ensembled_reference(chunks, t, k), rtol=1e-6)
    assert math.isclose(float(got[0][0, 0]), SCALE * (t_o - 1))  # step 0: its chunk's row T_o - 1 (S_t 0)
    runner.reset()  # empties the buffer
    np.testing.assert_allclose(runner.act(fr[5])[0], spelled_chunk([5] * t_o, horizon)[t_o - 1])


def test_the_closed_loop_controller_and_the_runner_agree():
    """The closed loop's policy controller (batched over environments) returns, for each
    environment, what a runner fed the same frames returns."""
    from cfgdp_jax.evaluation.closed_loop import policy_controller

    for mode in ("chunk", "temporal_ensemble"):
        run = stand_in_run(2, 6, 2, mode)
        ctrl = policy_controller(run)
        assert ctrl.exec_steps == executor.exec_steps(run.policy)
        fr = frames(4)
        batched = [{k: np.stack([f[k], g[k]]) for k in f} for f, g in zip(fr, fr[::-1])]
        state = ctrl.init(2, None)
        runners = [api.PolicyRunner(run), api.PolicyRunner(run)]
        for t in range(0, 4, ctrl.exec_steps):
            win = executor.stack_window(batched[:t + 1], 2, axis=1)
            state, acts, _ = ctrl.act(state, win, t, jax.random.PRNGKey(t))
            for e, r in enumerate(runners):
                for s in range(max(0, t - ctrl.exec_steps + 1), t):
                    r.observe({k: v[e] for k, v in batched[s].items()})
                np.testing.assert_array_equal(acts[e], r.act({k: v[e] for k, v in batched[t].items()}))
