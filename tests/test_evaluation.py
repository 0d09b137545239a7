"""Closed-loop evaluation (`cfgdp eval`), the lambda_max ablation and the conditional entropy.

One tiny cfgdp run is trained per module on the session's scripted episodes (sim_small, 32x40);
every closed loop here runs 4 environments, so the jitted control step compiles once.
The scripted demonstrator replayed inside the same loop must reproduce its demos and succeed
(this validates the loop); a controller that holds still must fail (timeouts)."""

import dataclasses
import json
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from cfgdp_jax import cli, distributed
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.mcap_io import read_episode
from cfgdp_jax.evaluation import ablate_lambda as AL
from cfgdp_jax.evaluation import entropy as EN
from cfgdp_jax.evaluation import closed_loop as R
from cfgdp_jax.evaluation.video import read_video_frames
from cfgdp_jax.evaluation import evaluate as E
from cfgdp_jax.policies import api
from cfgdp_jax.policies.api import load_run, with_overrides
from cfgdp_jax.sim.scripted import cached_env
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling
from conftest import TINY, older_run

N_ENVS = 4  # every closed loop below: 4 envs (one compile of the control step)
MAX_STEPS = 24


@pytest.fixture(scope="module")
def dataset(sim_dataset):
    return sim_dataset


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, dataset):
    from cfgdp_jax.training.train import train_run

    run_dir = tmp_path_factory.mktemp("evalrun") / "cfgdp-tiny"
    cfg = get_config("tiny", TINY + ["policy.name=cfgdp", "train.tracker=tensorboard"])  # evaluations log to it
    assert train_run(cfg, dataset, run_dir, progress=False, log=lambda *a, **k: None) == 0
    return run_dir


@pytest.fixture(scope="module")
def env(sim_cfg2):
    return cached_env(sim_cfg2)


def test_scripted_demonstrator_in_the_loop_reproduces_demos_and_succeeds(env, sim_small, sim_cfg2):
    demos = sim_small[2]  # seeds 0, 1, 2
    seeds = [0, 1, 2, R.EVAL_SEED_BASE]  # the last one is a held-out initial condition
    res = R.closed_loop(env, R.scripted_controller(env, exec_steps=4), seeds, record=(0,))
    m = R.rollout_metrics_of(res, sim_cfg2)
    assert m.success.all() and not m.timeout.any() and (m.repetitive == 0).all()
    assert (m.cycles == 2).all()
    for i, demo in enumerate(demos):
        T = len(demo["timestep"])
        assert R.episode_end(res, i) == T
        assert m.termination_step[i] == T - 1
        np.testing.assert_allclose(res.traces["qpos"][i, :T], demo["qpos"], atol=1e-4)
        np.testing.assert_allclose(res.traces["action"][i, :T], demo["action"], atol=1e-5)
        np.testing.assert_array_equal(res.traces["cycles"][i, :T], demo["cycles"])
    T0 = len(demos[0]["timestep"])
    diff = np.abs(res.images[0]["head"][:T0].astype(int) - demos[0]["head"].astype(int))
    assert diff.mean() < 1.0  # same frames (up to an ulp of physics)
    ep = R.rollout_episodes(res, sim_cfg2, source="rollout:scripted")[0]
    assert ep["meta"]["success"] and ep["meta"]["length"] == T0


def test_a_controller_that_holds_still_times_out(env, sim_cfg2):
    def hold(state, window, t, key):
        q = np.repeat(window["qpos"][:, -1:], 4, axis=1)
        return state, q, np.zeros(q.shape[0], np.float32)

    ctrl = R.Controller("hold", 2, 4, False, lambda n, keys: None, hold)
    res = R.closed_loop(env, ctrl, R.eval_seeds(N_ENVS), max_steps=MAX_STEPS)
    m = R.rollout_metrics_of(res, sim_cfg2, MAX_STEPS)
    assert not m.success.any() and m.timeout.all()
    assert (m.termination_step == MAX_STEPS).all() and (m.cycles == 0).all()
    assert res.traces["qpos"].shape == (N_ENVS, MAX_STEPS + 1, 7)


def test_the_clock_perturbation_holds_the_arm_exactly_while_S_t_counts_on(env, sim_cfg2):
    """sim.hold_steps / sim.hold_at (per rollout through env_params, one compile): from the step
    the grasp engages (hold_at 0) or the step cycle k is counted (hold_at k) the arm, the tool and
    the task stand exactly still for hold_steps control steps while S_t counts on; before it the
    rollout is bit for bit the unperturbed one, after it the arm moves again; hold_steps 0 changes
    nothing."""
    from cfgdp_jax.tasks.screw.env import EnvParams

    seeds = [0, 1, 2, R.EVAL_SEED_BASE]
    ctrl = R.scripted_controller(env, exec_steps=4)
    base = R.closed_loop(env, ctrl, seeds, max_steps=120)
    d = env.default_params
    holds = [(0, 0), (12, 0), (7, 1), (12, 2)]  # (hold_steps, hold_at) per rollout
    params = EnvParams(*[np.full(4, np.asarray(x)) for x in d])._replace(
        hold_steps=np.asarray([h for h, _ in holds], np.int32), hold_at=np.asarray([a for _, a in holds], np.int32))
    res = R.closed_loop(env, ctrl, seeds, max_steps=120, env_params=params)
    tb, tr = base.traces, res.traces
    for k in ("qpos", "cycles", "bolt_angle", "grasped", "timestep"):
        np.testing.assert_array_equal(tr[k][0], tb[k][0])  # hold_steps 0: the same rollout
    for i, (n, at) in enumerate(holds[1:], start=1):
        g = tb["grasped"][i]
        f = int(np.argmax(g & ~np.roll(g, 1))) if at == 0 else int(np.argmax(tb["cycles"][i] == at))
        assert 0 < f and (at > 0 or tb["cycles"][i, f] == 0)
        for k in ("qpos", "cycles", "bolt_angle", "grasped"):
            np.testing.assert_array_equal(tr[k][i, :f + 1], tb[k][i, :f + 1])  # the same until it starts
            for j in range(1, n + 1):
                np.testing.assert_array_equal(tr[k][i, f + j], tr[k][i, f])  # exactly still
        np.testing.assert_array_equal(tr["timestep"][i], np.arange(tr["timestep"].shape[1]))  # the clock runs
        assert np.abs(tr["qpos"][i, f + n + 2] - tr["qpos"][i, f]).max() > 1e-4  # and the arm moves again
    with pytest.raises(ValueError, match="leading axis of 4"):
        R.closed_loop(env, ctrl, seeds, max_steps=8, env_params=d)


def test_clock_study_rolls_every_condition_in_one_loop_and_reuses_finished_rows(tiny_run, env, tmp_path,
                                                                              monkeypatch):
    """cfgdp clock-study's library: one closed loop per row with the conditions' task settings
    per rollout (condition c: rollouts c * episodes ...), the same initial conditions under every
    condition, a summary per condition; a rerun with the same settings rolls nothing out, other
    conditions redo the row."""
    from cfgdp_jax.evaluation import clock_study as CS

    run = load_run(tiny_run)
    conds = (CS.Condition(), CS.Condition(12, 0))
    params = CS.condition_params(env, conds, 2)
    np.testing.assert_array_equal(params.hold_steps, [0, 0, 12, 12])
    np.testing.assert_array_equal(params.hold_at, [0, 0, 0, 0])
    np.testing.assert_array_equal(params.required_cycles, np.full(4, env.default_params.required_cycles))
    with pytest.raises(ValueError, match="hold_at"):
        CS.condition_params(env, (CS.Condition(5, 9),), 2)
    calls = []
    real = R.closed_loop

    def spy(*a, **k):
        calls.append((list(a[2]), np.asarray(k["env_params"].hold_steps)))
        return real(*a, **k)

    monkeypatch.setattr(R, "closed_loop", spy)
    out = tmp_path / "clock"
    study = CS.run_clock_study({"cfgdp": run}, out, episodes=2, conditions=conds, max_steps=MAX_STEPS,
                               progress=False)
    assert len(calls) == 1 and calls[0][0] == R.eval_seeds(2) * 2
    np.testing.assert_array_equal(calls[0][1], [0, 0, 12, 12])
    row = study["rows"]["cfgdp"]
    assert list(row["conditions"]) == ["none", "held 12 at the grasp"] == study["conditions"]
    assert all(c["success_rate"]["n"] == 2 for c in row["conditions"].values())
    assert np.shape(row["success"]) == (2, 2) and (out / "clock_study.png").exists()
    assert json.loads((out / "clock_study.json").read_text())["rows"]["cfgdp"]["settings"] == row["settings"]
    CS.run_clock_study({"cfgdp": run}, out, episodes=2, conditions=conds, max_steps=MAX_STEPS, progress=False)
    assert len(calls) == 1  # finished: reused
    # another call with another row (other inference settings) adds it to the same study
    const = with_overrides(run, ["policy.lambda_mode=constant", "policy.lambda_max=1.5"])
    both = CS.run_clock_study({"constant": const}, out, episodes=2, conditions=conds, max_steps=MAX_STEPS,
                              progress=False)
    assert list(both["rows"]) == ["cfgdp", "constant"] and len(calls) == 2
    assert both["rows"]["constant"]["settings"]["guidance"]["mode"] == "constant"
    shorter = CS.run_clock_study({"constant": const}, out, episodes=2, conditions=conds, max_steps=MAX_STEPS - 1,
                                 progress=False)
    assert list(shorter["rows"]) == ["constant"] and len(calls) == 3  # another timeout: not the same study
    CS.run_clock_study({"cfgdp": run}, out, episodes=2, conditions=(CS.Condition(), CS.Condition(12, 1)),
                       max_steps=MAX_STEPS, progress=False)
    assert len(calls) == 4  # other conditions: redone (and the rows of others dropped)
    assert list(json.loads((out / "clock_study.json").read_text())["rows"]) == ["cfgdp"]
    assert CS.Condition(20, 1).label == "held 20 at cycle 1" and CS.Condition(arm_speed=0.5).label == "arm speed 0.5"


def test_clock_study_figure_draws_a_study_whose_interval_misses_its_rate_by_rounding(tmp_path):
    from cfgdp_jax.evaluation import clock_study as CS

    # studies written before wilson_interval held the rate exactly: lo = 3.5e-18 above a 0 % rate
    rate = {"value": 0.0, "lo": 3.469446951953614e-18, "hi": 0.037, "count": 0, "n": 100}
    study = {"conditions": ["none"], "rows": {"act": {"conditions": {"none": {"success_rate": rate}},
                                                      "required_cycles": 2}}}
    CS.figure(tmp_path / "f.png", study, (CS.Condition(),))
    assert (tmp_path / "f.png").stat().st_size > 0


def test_clock_study_command_checks_its_arguments(tiny_run, capsys):
    assert cli.main(["clock-study", "--runs", str(tiny_run), "--labels", "a", "b"]) == 2
    assert "--labels" in capsys.readouterr().err
    assert cli.main(["clock-study", "--runs", str(tiny_run), "--holds", "0"]) == 2
    assert "--holds" in capsys.readouterr().err


def test_clock_perturbation_settings_are_checked_and_refused_for_demos(tmp_path):
    from cfgdp_jax.data.demos import make_demos

    for bad, match in (("sim.hold_steps=-1", "sim.hold_steps"), ("sim.hold_at=3", "sim.hold_at"),
                       ("sim.arm_speed=0", "sim.arm_speed"), ("sim.arm_speed=1.5", "sim.arm_speed")):
        with pytest.raises(ConfigError, match=match):
            get_config("tiny", [bad])
    with pytest.raises(ConfigError, match="evaluation only"):
        make_demos(get_config("tiny", ["sim.hold_steps=10"]), tmp_path / "d")
    assert not (tmp_path / "d").exists()


@pytest.fixture(scope="module")
def evaluated(tiny_run):
    out = tiny_run / "eval"
    code = cli.main(["eval", "--run", str(tiny_run), "--episodes", str(N_ENVS), "--record", "2",
                     "--max-steps", str(MAX_STEPS), "--no-progress"])
    assert code == 0
    return out


def test_eval_writes_metrics_table_figure_mcap_and_mp4(evaluated, tiny_run):
    m = json.loads((evaluated / "metrics.json").read_text())
    pr = m["per_rollout"]
    assert len(pr["seed"]) == N_ENVS and pr["seed"][0] == R.EVAL_SEED_BASE
    assert m["summary"]["success_rate"]["n"] == N_ENVS
    # a 20-step policy cannot finish in 24 steps: every rollout times out, with consistent metrics
    assert pr["timeout"] == [True] * N_ENVS and pr["termination_step"] == [MAX_STEPS] * N_ENVS
    assert m["summary"]["success_rate"]["value"] == 0.0
    table = (evaluated / "table.md").read_text()
    assert "| success rate (exactly K cycles) | 0.0 % |" in table
    assert "| success rate (at least K cycles, then retracted) | 0.0 % |" in table
    assert pr["success_at_least"] == [False] * N_ENVS
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = EventAccumulator(str(tiny_run / "tensorboard")).Reload()  # the run's train.tracker
    assert [(e.step, e.value) for e in tb.Scalars("eval/success_rate")] == [(20, 0.0)]
    img = cv2.imread(str(evaluated / "termination_hist.png"))
    assert img is not None and img.shape[0] > 100
    tr = np.load(evaluated / "traces.npz", allow_pickle=False)
    assert tr["qpos"].shape == (N_ENVS, MAX_STEPS + 1, 7)
    run = load_run(tiny_run)
    s_t0, lam_max, T_a = run.cfg.policy.s_t0, run.cfg.policy.lambda_max, run.policy.action_horizon
    for i in range(2):
        ep = read_episode(evaluated / f"rollout_{i:03d}.mcap")
        T = len(ep["timestep"])
        assert T == MAX_STEPS + 1 and ep["meta"]["source"] == "rollout:cfgdp"
        assert ep["meta"]["seed"] == R.EVAL_SEED_BASE + i
        # lambda at frame t: the paper's sigmoid at the S_t of the call that produced its action
        q = (np.arange(T) // T_a) * T_a
        q[-1] = q[-2]  # the last frame holds the last command
        ref = lam_max / (1.0 + np.exp(-(q.astype(np.float64) - s_t0)))
        np.testing.assert_allclose(ep["policy"]["lambda"], ref, rtol=1e-5, atol=1e-7)
        lat = ep["policy"]["latency_ms"]
        assert (lat[q == np.arange(T)][:-1] > 0).all() and (lat[q != np.arange(T)] == 0).all()
        np.testing.assert_allclose(ep["qpos"], tr["qpos"][i], atol=1e-6)
        assert ep["head"].shape == (T, 32, 40, 3) and ep["head"].std() > 1.0
        n, hw = read_video_frames(evaluated / f"rollout_{i:03d}.mp4")
        assert n == T and hw[1] == 2 * hw[0] * 40 // 32


def test_eval_rerun_skips_and_other_settings_need_force(evaluated, tiny_run, capsys):
    mtime = (evaluated / "metrics.json").stat().st_mtime_ns
    args = ["eval", "--run", str(tiny_run), "--record", "2", "--max-steps", str(MAX_STEPS), "--no-progress"]
    assert cli.main(args + ["--episodes", str(N_ENVS)]) == 0
    assert (evaluated / "metrics.json").stat().st_mtime_ns == mtime
    assert cli.main(args + ["--episodes", "3"]) == 2
    assert "--force" in capsys.readouterr().err
    assert cli.main(args + ["--episodes", "3", "policy.down_dims=32"]) == 2  # not an inference setting
    assert (evaluated / "metrics.json").stat().st_mtime_ns == mtime
    # the dev set (the former test range) is readable, beside the test set's results
    assert cli.main(args + ["--episodes", str(N_ENVS), "--set", "dev", "--record", "0"]) == 0
    dev = json.loads((tiny_run / "eval_dev" / "metrics.json").read_text())
    assert dev["per_rollout"]["seed"] == [R.DEV_SEED_BASE + i for i in range(N_ENVS)] == [10_000_000 + i for i in range(N_ENVS)]
    assert (evaluated / "metrics.json").stat().st_mtime_ns == mtime


def test_a_run_from_before_the_task_settings_is_the_legacy_task_with_the_return(tiny_run, tmp_path):
    """A run written before sim.task_variant and sim.final_return existed was trained on the
    legacy task, every cycle with its return: it loads as that task, and the reuse check of
    `cfgdp paper` accepts it for that task only."""
    import dataclasses

    from cfgdp_jax.training.train import check_run_settings

    old = older_run(tiny_run, tmp_path / "old-run", {"sim": ("task_variant", "final_return")}, "eval*")

    cfg = load_run(old).cfg
    assert (cfg.sim.task_variant, cfg.sim.final_return) == ("legacy", True)
    new = load_run(tiny_run).cfg  # the same run as it was written, today's settings present
    as_task = lambda **kw: dataclasses.replace(new, sim=dataclasses.replace(new.sim, **kw))  # noqa: E731
    check_run_settings(as_task(task_variant="legacy", final_return=True), old)
    with pytest.raises(ConfigError, match=r"\(sim.task_variant\)"):
        check_run_settings(as_task(task_variant="paper", final_return=True), old)
    with pytest.raises(ConfigError, match=r"\(sim.final_return\)"):
        check_run_settings(as_task(task_variant="legacy", final_return=False), old)


def test_overridden_guidance_is_the_lambda_the_closed_loop_samples_with(tiny_run, env, dataset):
    """A run with lambda_max, tau and mode overridden at evaluation (in memory, no reload) samples
    with exactly that lambda: the closed loop's lambda trace equals a float64 numpy sigmoid of
    the override's values, and the actions follow it. Other guidance values reuse the compiled
    policy call; s_t0_fraction takes effect; a training setting is refused."""
    run = load_run(tiny_run)
    s_t0, T_a = run.cfg.policy.s_t0, run.policy.action_horizon
    seeds = R.eval_seeds(N_ENVS)
    key = jax.random.PRNGKey(0)
    base = R.closed_loop(env, R.policy_controller(run), seeds, max_steps=MAX_STEPS, key=key)
    act_fn = api.batched_act(run)
    compiled = act_fn.program._cache_size()
    q = np.minimum((np.arange(MAX_STEPS + 1) // T_a) * T_a, (MAX_STEPS - 1) // T_a * T_a)  # S_t of the call
    mixed = False
    for ov, ref in ((["policy.lambda_max=3.5", "policy.tau=6"], 3.5 / (1.0 + np.exp(-(q - s_t0) / 6.0))),
                    (["policy.s_t0=10", "policy.lambda_max=0.7", "policy.tau=2.5"],
                     0.7 / (1.0 + np.exp(-(q - 10.0) / 2.5)))):
        sub = with_overrides(run, ov)
        assert sub.policy is run.policy and sub.params is run.params  # no reload, no rebuild
        res = R.closed_loop(env, R.policy_controller(sub), seeds, max_steps=MAX_STEPS, key=key)
        np.testing.assert_allclose(res.traces["lam"], np.broadcast_to(ref, (N_ENVS, MAX_STEPS + 1)),
                                   rtol=1e-5, atol=1e-7)
        if np.abs(res.traces["lam"] - base.traces["lam"]).max() > 0.1:  # (the first override's lambda
            # stays ~0, like the base's, over these 24 steps: S_t << S_t0)
            assert np.abs(res.traces["action"] - base.traces["action"]).max() > 1e-4  # lambda reached the mix
            mixed = True
    assert mixed
    # nothing recompiled
    assert api.batched_act(sub).program is act_fn.program and act_fn.program._cache_size() == compiled
    const = with_overrides(run, ["policy.lambda_mode=constant", "policy.lambda_max=2.25"])
    res = R.closed_loop(env, R.policy_controller(const), seeds, max_steps=MAX_STEPS, key=key)
    np.testing.assert_array_equal(res.traces["lam"], np.full((N_ENVS, MAX_STEPS + 1), 2.25, np.float32))
    # s_t0_fraction at evaluation: S_t0 = fraction x the mean train episode length (numpy)
    mean_len = float(np.mean(dataset.episode_lengths[dataset.train_episodes()]))
    assert run.cfg.policy.s_t0 == pytest.approx(mean_len)
    half = with_overrides(run, ["policy.s_t0_fraction=0.5"])
    assert half.guidance.s_t0 == pytest.approx(0.5 * mean_len) and half.cfg.policy.s_t0 == half.guidance.s_t0
    with pytest.raises(ConfigError, match="policy.p_uncond"):
        with_overrides(run, ["policy.p_uncond=0.3"])  # a training setting
    with pytest.raises(ConfigError, match="sim.image_height"):
        with_overrides(run, ["sim.image_height=64"])
    with pytest.raises(ConfigError, match="s_t0_fraction"):  # a checkpoint without the mean length
        with_overrides(run._replace(train_episode_length=None), ["policy.s_t0_fraction=0.5"])


def test_runs_of_one_recipe_share_the_compiled_act_with_their_own_normaliser(tiny_run, dataset):
    """Two runs of one architecture (here: the same run with other parameters and another
    normaliser, one action dimension held constant) run one shared jitted program, and each
    gets exactly what a program of its own (make_batched_act) returns: its own normaliser and
    parameters are used, not the first run's."""
    from cfgdp_jax.policies import normalizer as N

    run = load_run(tiny_run)
    n = run.normalizer
    fixed = np.zeros(len(n.action_scale), bool)
    fixed[3] = True
    other = run._replace(params=jax.tree_util.tree_map(lambda x: x * 0.9, run.params),
                         normalizer=n._replace(qpos_scale=np.asarray(n.qpos_scale) * 1.3,
                                               action_scale=np.asarray(n.action_scale) * 0.7,
                                               action_offset=np.asarray(n.action_offset) + 0.05,
                                               action_fixed=fixed))
    w = {c: np.repeat(np.asarray(getattr(dataset, c)[:2])[None], 2, 0) for c in ("head", "wrist")}
    w.update(qpos=np.repeat(np.asarray(dataset.qpos[:2], np.float32)[None], 2, 0),
             timestep=np.asarray([[0, 1], [40, 41]], np.float32))
    key = jax.random.PRNGKey(3)
    a, b = api.batched_act(run), api.batched_act(other)
    assert a.program is b.program
    for r, fn in ((run, a), (other, b)):
        got, lam = fn(r.params, w, key, r.guidance)
        want, want_lam = api.make_batched_act(r)(r.params, w, key, r.guidance)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        np.testing.assert_array_equal(np.asarray(lam), np.asarray(want_lam))
    got_a = np.asarray(a(run.params, w, key, run.guidance)[0])
    got_b = np.asarray(b(other.params, w, key, other.guidance)[0])
    assert np.abs(got_a - got_b).max() > 1e-3
    # the held dimension returns the train split's constant, as the host-side inverse says
    const = -np.asarray(other.normalizer.action_offset, np.float64) / np.asarray(other.normalizer.action_scale)
    np.testing.assert_allclose(got_b[..., 3], const[3], rtol=1e-6)
    host = N.unnormalize_action(other.normalizer, np.zeros((1, 7), np.float32))
    np.testing.assert_allclose(np.asarray(host)[0, 3], const[3], rtol=1e-6)
    assert np.ptp(got_a[..., 3]) > 0  # (the first run's dimension 3 is not held)


def test_ablate_lambda_shapes_and_lambda_zero_is_the_unconditional_branch(tiny_run, dataset, tmp_path):
    run = load_run(tiny_run)
    res = AL.run_ablation(run, dataset, tmp_path, trials=2, max_windows=6, vmap_budget=30, progress=False,
                          log=lambda *a, **k: None)
    lams = np.asarray(res["lambda_max"])
    assert len(lams) == 22 and np.isclose(lams, 1.1).sum() == 1 and lams[0] == 0 and lams[-1] == 5
    assert np.asarray(res["mse_exec"]).shape == (22, 2) and res["vmap_group"] == 5
    assert res["argmin_lambda_max"] in lams
    assert (tmp_path / "ablate_lambda.png").exists() and (tmp_path / "ablate_lambda.json").exists()
    # reference: lambda_max = 0 is the unconditional branch with the trial's key (float64 MSE)
    obs, target = AL.validation_windows(run, dataset, max_windows=6)
    key0 = jax.random.split(jax.random.PRNGKey(0), 2)[1]
    chunk = np.asarray(run.policy.sample_branch(run.params, obs, key0, cond=False), np.float64)
    s0 = run.policy.obs_horizon - 1
    ref = np.mean((chunk[:, s0:s0 + run.policy.action_horizon] - target[:, s0:s0 + run.policy.action_horizon]) ** 2)
    np.testing.assert_allclose(res["mse_exec"][0][1], ref, rtol=1e-4)
    assert np.std(np.asarray(res["mse_exec"])[:, 0]) > 0  # lambda_max changes the samples


def test_entropy_shapes_bounds_and_numpy_reference(tiny_run, dataset, tmp_path, monkeypatch):
    run = load_run(tiny_run)
    S = 8
    res = EN.run_entropy([run, run], dataset, tmp_path, episodes=1, samples=S, block=16, stride=1,
                         labels=["a", "b"], log=lambda *a, **k: None)
    T = int(dataset.episode_lengths[dataset.val_episodes()[0]])
    lines = (tmp_path / "entropy.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 2 * T and lines[0].endswith("H_sum,H_chunk_sum")
    # a stride keeps every k-th frame counted back from the termination step (t_rel = 0 kept)
    per = EN.conditional_entropy(run, dataset, [int(dataset.val_episodes()[0])], samples=S, stride=5)
    assert per[0]["t_rel"][-1] == 0 and (np.diff(per[0]["t_rel"]) == 5).all() and len(per[0]["t"]) == -(-T // 5)
    H = np.array([[float(x) for x in ln.split(",")[5:12]] for ln in lines[1:]])
    assert (H >= -1e-6).all() and (H <= np.log(S) + 1e-5).all() and H.max() > 0
    assert (tmp_path / "entropy.png").exists() and res["runs"]["a"]["policy"] == "cfgdp"
    # a rerun of the same settings reuses entropy.json; other settings (labels, samples) are redone
    def no_recompute(*a, **k):
        raise AssertionError("recomputed")
    with monkeypatch.context() as m:
        m.setattr(EN, "conditional_entropy", no_recompute)
        kw = dict(episodes=1, samples=S, block=16, stride=1, log=lambda *a, **k: None)
        assert EN.run_entropy([run, run], dataset, tmp_path, labels=["a", "b"], **kw) == res
        for other in (dict(kw, labels=["a", "c"]), dict(kw, labels=["a", "b"], samples=S + 1)):
            with pytest.raises(AssertionError, match="recomputed"):
                EN.run_entropy([run, run], dataset, tmp_path, **other)
    # float64 numpy reference of the binned entropy on the same samples
    fn = EN.make_entropy_fn(run, S)
    obs = {k: v[:16] for k, v in EN.episode_windows(run, dataset, int(dataset.val_episodes()[0])).items()}
    h, h_chunk, chunk = fn(run.params, obs, jax.random.PRNGKey(3))
    x = np.asarray(chunk, np.float64)  # [S, B, T_a, 7]
    assert x.shape[2] == run.policy.action_horizon
    idx = np.clip(np.floor((x + 1.0) / 2.0 * 100), 0, 99).astype(int)
    ref = np.zeros(x.shape[1:])  # [B, T_a, 7]
    for b in range(x.shape[1]):
        for j in range(x.shape[2]):
            for d in range(7):
                p = np.bincount(idx[:, b, j, d], minlength=100) / S
                p = p[p > 0]
                ref[b, j, d] = -(p * np.log(p)).sum()
    # a dimension the demos never move is executed as a constant: entropy 0 by definition
    fixed = np.asarray(run.normalizer.action_fixed, bool)
    assert fixed.any() and ref[:, :, fixed].max() > 0  # the network's output there is not constant
    ref[:, :, fixed] = 0.0
    np.testing.assert_allclose(np.asarray(h), ref[:, 0], atol=1e-5)  # the first action
    np.testing.assert_allclose(np.asarray(h_chunk), ref.mean(axis=1), atol=1e-5)  # the executed chunk


def test_finished_result_needs_the_same_settings_and_its_files(tmp_path):
    from cfgdp_jax import fileio
    j = tmp_path / "r.json"
    assert fileio.finished_result(j, {"a": 1}) is None  # absent
    fileio.write_json_atomic(j, {"settings": {"a": 1}, "x": 2})
    assert fileio.finished_result(j, {"a": 1}) == {"settings": {"a": 1}, "x": 2}
    assert fileio.finished_result(j, {"a": 2}) is None  # other settings
    assert fileio.finished_result(j, {"a": 1}, ("r.png",)) is None  # a file it needs is missing
    (tmp_path / "r.png").write_bytes(b"")
    assert fileio.finished_result(j, {"a": 1}, ("r.png",))["x"] == 2
    j.write_text('{"settings": {"a": 1}')  # cut short
    assert fileio.finished_result(j, {"a": 1}, ("r.png",)) is None


def test_act_runs_in_the_loop_with_temporal_ensembling(act_runs, env, sim_cfg2):
    from cfgdp_jax.policies import normalizer as nz

    # the original's single frame (the act default is the preset's T_o = 2, tested below)
    run = load_run(act_runs[1])
    assert run.policy.execution == "temporal_ensemble" and run.policy.obs_horizon == 1
    steps = 5
    res = R.closed_loop(env, R.policy_controller(run), R.eval_seeds(N_ENVS), max_steps=steps,
                        record=range(N_ENVS))
    assert res.timing["calls"] == steps  # queried every control step
    assert (res.traces["latency_ms"][:, :steps] > 0).all() and (res.traces["lam"] == 0).all()
    # step 0: one chunk in the buffer, so the executed action is that chunk's first action
    w = {"head": np.stack([res.images[i]["head"][:1] for i in range(N_ENVS)]),
         "wrist": np.stack([res.images[i]["wrist"][:1] for i in range(N_ENVS)]),
         "qpos": res.traces["qpos"][:, :1], "timestep": res.traces["timestep"][:, :1].astype(np.float32)}
    chunk, _ = run.policy.sample(run.params, nz.normalize_batch(run.normalizer, w),
                                 jax.random.fold_in(jax.random.PRNGKey(0), 0), run.guidance)
    ref = np.asarray(nz.unnormalize_action(run.normalizer, chunk[:, 0]))
    np.testing.assert_allclose(res.traces["action"][:, 0], ref, atol=1e-5)
    assert not np.allclose(res.traces["action"][:, 1], res.traces["action"][:, 0])


def test_two_frame_act_runs_chunked_in_the_loop(act_runs, env):
    """T_o = 2 ACT with act.temporal_ensemble=false: T_a actions per call, chunk[1 : 1 + T_a] of
    the window [frame 0, frame 0] first, then of [frame T_a - 1, frame T_a]."""
    from cfgdp_jax.policies import normalizer as nz

    run = load_run(act_runs[2], overrides=["act.temporal_ensemble=false"])
    assert run.policy.execution == "chunk" and run.policy.obs_horizon == 2
    ta = run.policy.action_horizon
    res = R.closed_loop(env, R.policy_controller(run), R.eval_seeds(N_ENVS), max_steps=2 * ta,
                        record=range(N_ENVS))
    assert res.timing["calls"] == 2  # one query per T_a steps

    def chunk(frames):
        w = {c: np.stack([res.images[i][c][frames] for i in range(N_ENVS)]) for c in ("head", "wrist")}
        w["qpos"] = res.traces["qpos"][:, frames]
        w["timestep"] = res.traces["timestep"][:, frames].astype(np.float32)
        out, _ = run.policy.sample(run.params, nz.normalize_batch(run.normalizer, w), None, run.guidance)
        return np.asarray(nz.unnormalize_action(run.normalizer, out))

    np.testing.assert_allclose(res.traces["action"][:, :ta], chunk([0, 0])[:, 1:1 + ta], atol=1e-5)
    np.testing.assert_allclose(res.traces["action"][:, ta:2 * ta], chunk([ta - 1, ta])[:, 1:1 + ta],
                               atol=1e-5)


def test_paper_refuses_a_finished_run_of_other_settings(tiny_run, sim_small, tmp_path):
    """`cfgdp paper` reuses a finished run only if its settings are the ones it would train
    (a changed preset must not be evaluated under the new name): a cfgdp run where the dp run
    belongs is refused before anything is trained or evaluated."""
    import shutil

    from cfgdp_jax.data.mcap_io import write_episode
    from cfgdp_jax.evaluation import paper

    data = tmp_path / "data"
    data.mkdir()
    for i, ep in enumerate(sim_small[2]):
        meta = {**ep["meta"], "split": "val" if i == 2 else "train"}
        write_episode(data / f"episode_{i:04d}.mcap", {**ep, "meta": meta})
    runs = tmp_path / "runs"
    shutil.copytree(tiny_run, runs / "dp-tiny-seed0")
    with pytest.raises(ConfigError, match="policy.name"):
        paper.run_paper("tiny", 1, str(data), runs_root=str(runs), reports_root=str(tmp_path / "reports"),
                        overrides=TINY, progress=False, estimate=False,
                        scope=dataclasses.replace(paper.FULL, control=False), log=lambda *a, **k: None)
    assert not (tmp_path / "reports").exists()


def test_train_side_by_side_runs_at_most_n_and_stops_launching_after_a_failure(tmp_path):
    """Each job's process runs with its output appended to its log; never more than `parallel`
    at a time; after a failure the jobs not yet started are not started, the running one ends,
    and SystemExit names the failed command and its log."""
    import sys
    import time

    from cfgdp_jax.evaluation import paper as P

    def job(name, seconds, rc=0):  # a stand-in for `cfgdp train`: records when it ran
        code = (f"import time, pathlib; t0 = time.time(); print('out of {name}'); time.sleep({seconds}); "
                f"pathlib.Path(r'{tmp_path}/{name}.t').write_text(f'{{t0}} {{time.time()}}'); raise SystemExit({rc})")
        return [code], tmp_path / name / "train.log"

    def command(argv):
        return [sys.executable, "-c", argv[0]]

    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "train.log").write_text("an earlier attempt\n")
    P.train_side_by_side([job(n, 0.6) for n in "abcd"], 2, command=command, log=lambda *a: None)
    spans = [tuple(map(float, (tmp_path / f"{n}.t").read_text().split())) for n in "abcd"]
    edges = sorted([(t0, 1) for t0, _ in spans] + [(t1, -1) for _, t1 in spans])
    running = np.cumsum([d for _, d in edges])
    assert running.max() == 2  # two side by side, never three
    assert (tmp_path / "a" / "train.log").read_text() == "an earlier attempt\nout of a\n"
    assert (tmp_path / "d" / "train.log").read_text() == "out of d\n"

    t = time.time()
    with pytest.raises(SystemExit, match=r"exit 3; its output: .*f/train\.log") as e:
        P.train_side_by_side([job("e", 1.0), job("f", 0.0, rc=3), job("g", 0.0), job("h", 0.0)], 2,
                             command=command, log=lambda *a: None)
    assert "e/train.log" not in str(e.value)
    assert (tmp_path / "e.t").exists() and time.time() - t >= 1.0  # the running one finished
    assert not (tmp_path / "g.t").exists() and not (tmp_path / "h.t").exists()  # never started
    with pytest.raises(ConfigError, match="--train-parallel=0"):
        P.train_side_by_side([], 0)


def test_paper_train_parallel_launches_the_report_training_commands(sim_small, tmp_path, monkeypatch):
    """`cfgdp paper --train-parallel N` trains each run of the plan as its own `cfgdp train`
    process (N at a time), with the command line the report gives, its output in RUN/train.log,
    and trains nothing in-process; N = 0 is refused."""
    import shlex

    from cfgdp_jax.data.mcap_io import write_episode
    from cfgdp_jax.evaluation import paper as P
    from cfgdp_jax.evaluation.paper import run as paper_run

    data = tmp_path / "data"
    data.mkdir()
    for i, ep in enumerate(sim_small[2]):
        write_episode(data / f"episode_{i:04d}.mcap", {**ep, "meta": {**ep["meta"], "split": "val" if i == 2 else "train"}})
    runs = tmp_path / "runs"
    seen = {}

    class Stop(Exception):
        pass

    def side_by_side(jobs, parallel, log):
        seen.update(jobs=jobs, parallel=parallel)
        raise Stop

    monkeypatch.setattr(paper_run, "train_side_by_side", side_by_side)
    monkeypatch.setattr(paper_run, "train_run", lambda *a, **k: pytest.fail("trained in-process"))
    scope = dataclasses.replace(P.FULL, control=False)
    with pytest.raises(Stop):
        P.run_paper("tiny", 1, str(data), runs_root=str(runs), reports_root=str(tmp_path / "reports"),
                    overrides=TINY, progress=False, estimate=False, scope=scope, train_parallel=3,
                    log=lambda *a, **k: None)
    assert seen["parallel"] == 3
    jobs, pols = seen["jobs"], P.TINY.policies  # the tiny preset runs its own scope
    assert [log for _, log in jobs] == [runs / f"{p}-tiny-seed0" / "train.log" for p in pols]
    for (argv, _), pol in zip(jobs, pols):
        flags = shlex.split(P.train_flags(pol))
        assert argv[:1 + len(flags)] == ["train", *flags] and argv[-1] == "--no-progress"
        assert argv[argv.index("--run") + 1] == str(runs / f"{pol}-tiny-seed0")
        assert argv[argv.index("--data") + 1] == str(data) and set(TINY) <= set(argv)
    with pytest.raises(ConfigError, match="--train-parallel=0"):
        P.run_paper("tiny", 1, str(data), runs_root=str(runs), overrides=TINY, estimate=False, scope=scope,
                    train_parallel=0)
    # the command line's --train-parallel reaches run_paper
    called = {}
    monkeypatch.setattr(P, "run_paper", lambda *a, **k: called.update(k))
    assert cli.main(["paper", "--config", "tiny", "--data", str(data), "--train-parallel", "3"]) == 0
    assert called["train_parallel"] == 3


def test_finished_evaluation_is_reused_refused_or_redone(tmp_path):
    """Same settings + all files: complete; other settings: refused (False); written by another
    EVAL_VERSION, or of the same settings with a file missing: redone (None), so `make paper`
    redoes it after an upgrade or a kill, and never refuses its own settings."""
    settings = {"version": E.EVAL_VERSION, "episodes": 5, "record": 1, "overrides": []}
    assert E.is_complete(tmp_path, settings) is None
    (tmp_path / "metrics.json").write_text(json.dumps({"settings": settings}))
    for f in ("table.md", "termination_hist.png", "traces.npz", "rollout_000.mcap"):
        (tmp_path / f).write_bytes(b"x")
    assert E.is_complete(tmp_path, settings) is None  # the recorded rollout's MP4 is missing
    assert E.is_complete(tmp_path, dict(settings, episodes=6)) is False
    (tmp_path / "rollout_000.mp4").write_bytes(b"x")
    assert E.is_complete(tmp_path, settings) is True
    assert E.is_complete(tmp_path, dict(settings, episodes=6)) is False
    (tmp_path / "metrics.json").write_text(json.dumps({"settings": dict(settings, version=E.EVAL_VERSION - 1)}))
    assert E.is_complete(tmp_path, settings) is None


def test_paper_time_estimate_times_each_config_once_and_keeps_its_compile(dataset, env):
    from cfgdp_jax.evaluation import paper as P
    from cfgdp_jax.training import train as T

    cfg = T.resolve_config(get_config("tiny", TINY + ["policy.name=cfgdp", "num_steps=40"]), dataset)
    before = set(T._COMPILED)
    lines = []
    est = P.estimate_seconds([(cfg, 40), (cfg, 20)], dataset, episodes=N_ENVS, seeds=1,
                             log=lines.append)
    step = est["train_step_s"]["cfgdp"]
    assert 0 < step < 5
    assert est["train_s"] == pytest.approx(60 * step)  # one timing for the two runs of one config
    assert est["eval_s"] > 0 and est["other_s"] > 0
    assert est["total_s"] == pytest.approx(est["train_s"] + est["eval_s"] + est["other_s"])
    assert len(lines) == 1 and "min in all" in lines[0]
    # nothing left to train (a rerun): the evaluations are still estimated and printed
    again = P.estimate_seconds([], dataset, episodes=N_ENVS, seeds=1, eval_config=cfg, log=lines.append)
    assert again["train_s"] == 0 and again["eval_s"] > 0 and again["train_step_s"] == {}
    assert len(lines) == 2 and "training 0.0 min" in lines[1]
    # the warm-up's compiled step is the one the training that follows gets
    added = set(T._COMPILED) - before
    assert len(added) == 1
    assert T.make_train(cfg, dataset).train_step is T._COMPILED[added.pop()][2]


def _np_sigmoid_lambda(s_t, lm, s0, tau, const):
    """float64 reference of the guidance factor: lambda_max / (1 + exp(-(S_t - S_t0) / tau))."""
    s_t, lm, s0, tau = (np.asarray(a, np.float64) for a in (s_t, lm, s0, tau))
    return np.where(const, lm, lm / (1.0 + np.exp(-(s_t - s0) / tau)))


def test_lambda_study_settings_reach_each_environment_and_resume(tiny_run, dataset, tmp_path):
    from cfgdp_jax.evaluation import lambda_study as LS

    run = load_run(tiny_run)
    cand = LS.s_t0_candidates(dataset, 2)
    # S_t0 candidates against the train episodes' cycle counters, counted by hand here
    ends = []
    for e in dataset.train_episodes():
        c = np.asarray(dataset.cycles[dataset.episode_slice(int(e))])
        ends.append((np.flatnonzero(c >= 1)[0], np.flatnonzero(c >= 2)[0], len(c)))
    ends = np.array(ends, np.float64)
    assert list(cand.values()) == pytest.approx([0.0, ends[:, 0].min(), ends[:, 0].mean(), ends[:, 1].mean(),
                                                 ends[:, 2].mean()])
    full = LS.grid(cand)
    assert len(full.label) == 5 * 4 * 6 + 6 + 6 == len(set(full.label))
    # every environment of the batched closed loop samples with ITS setting
    sub = LS._take(full, [0, 37, 119, 121, 131])
    ctrl = LS.grid_controller(run, sub)
    T_o = run.policy.obs_horizon
    H, W = run.cfg.sim.image_height, run.cfg.sim.image_width
    s_t = np.array([0.0, 40.0, 75.0, 130.0, 300.0], np.float32)
    window = {"head": np.zeros((5, T_o, H, W, 3), np.uint8), "wrist": np.zeros((5, T_o, H, W, 3), np.uint8),
              "qpos": np.zeros((5, T_o, 7), np.float32), "timestep": np.repeat(s_t[:, None], T_o, 1)}
    _, acts, lam = ctrl.act(None, window, 0, jax.random.PRNGKey(0))
    assert acts.shape == (5, run.policy.action_horizon, 7)
    ref = _np_sigmoid_lambda(s_t, sub.lambda_max, sub.s_t0, sub.tau, sub.constant)
    np.testing.assert_allclose(lam, ref, rtol=1e-5, atol=1e-7)
    assert sub.constant[-1] and lam[-1] == pytest.approx(sub.lambda_max[-1])
    # --only: shell patterns over the labels
    assert LS.selected(full.label, ["constant*"]) == list(range(126, 132))
    assert LS.selected(full.label, ["sigmoid S_t0=zero* tau=10 lambda_max=1.[15]"]) == [14, 15]
    with pytest.raises(ConfigError, match="matches none"):
        LS.selected(full.label, ["tau=1"])
    # the study itself: a one-value grid, 4 selection rollouts per setting (4 envs per loop),
    # first only the constant (every setting gets its validation MSE), then the rest
    logs = []
    part = LS.run_study(run, dataset, tmp_path / "study", episodes=N_ENVS, batch_envs=N_ENVS, max_steps=MAX_STEPS,
                        lambda_max=(1.1,), taus=(1.0,), only=("constant*",), progress=False, log=logs.append)
    assert [r["label"] for r in part["rows"] if "success_rate" in r] == ["constant lambda_max=1.1"]
    assert all(np.isfinite(r["mse_exec"]) for r in part["rows"])
    logs.clear()
    out = LS.run_study(run, dataset, tmp_path / "study", episodes=N_ENVS, batch_envs=N_ENVS, max_steps=MAX_STEPS,
                       lambda_max=(1.1,), taus=(1.0,), progress=False, log=logs.append)
    assert sum("lambda study:" in m for m in logs) == 6 and not any("validation MSE" in m for m in logs)
    assert out["rows"][-1]["success_rate"] == part["rows"][-1]["success_rate"]  # kept, not redone
    assert len(out["rows"]) == 7 and all(r["success_rate"]["n"] == N_ENVS for r in out["rows"])
    assert all(np.isfinite(r["mse_exec"]) for r in out["rows"])
    assert len({round(r["mse_exec"], 9) for r in out["rows"]}) > 1  # the setting changes the samples
    assert out["settings"]["seed_set"] == "selection" and out["settings"]["first_seed"] == R.SELECTION_SEED_BASE
    # where the decisions fall, by hand from the train demos: the first frame held, the cycle ends
    grasp = [np.flatnonzero(np.asarray(dataset.grasped[dataset.episode_slice(int(e))]))[0]
             for e in dataset.train_episodes()]
    dec = out["decisions"]
    assert dec["grasp"] == pytest.approx(np.mean(grasp)) and dec["first"] == dec["grasp"]
    assert dec["cycle ends"] == pytest.approx(ends[:, :2].mean(axis=0).tolist())
    for r in out["rows"]:
        lam = _np_sigmoid_lambda(dec["grasp"], r["lambda_max"], r["s_t0"], r["tau"], r["constant"])
        assert r["lambda_at_grasp"] == pytest.approx(float(lam), rel=1e-6, abs=1e-12)
        assert r["schedule_class"] == ("dynamic" if lam <= 0.9 * r["lambda_max"] else "constant-like")
    assert {r["label"]: r["schedule_class"] for r in out["rows"]}["constant lambda_max=1.1"] == "constant-like"
    assert (tmp_path / "study" / "heatmap.png").exists() and (tmp_path / "study" / "table.md").exists()
    logs.clear()
    again = LS.run_study(run, dataset, tmp_path / "study", episodes=N_ENVS, batch_envs=N_ENVS, max_steps=MAX_STEPS,
                         lambda_max=(1.1,), taus=(1.0,), progress=False, log=logs.append)
    assert not any("lambda study:" in m or "validation MSE" in m for m in logs)  # resumed: nothing redone
    assert again["rows"] == json.loads((tmp_path / "study" / "study.json").read_text())["rows"]
    with pytest.raises(ConfigError, match="other settings"):  # never overwritten silently
        LS.run_study(run, dataset, tmp_path / "study", episodes=2, batch_envs=N_ENVS, max_steps=MAX_STEPS,
                     lambda_max=(1.1,), taus=(1.0,), progress=False, log=logs.append)


def test_dynamic_or_constant_like_on_hand_made_schedules():
    """A schedule is dynamic only if lambda at the first decision (the grasp) is at most 0.9
    lambda_max: S_t0 = 0, tau = 1 is lambda_max / 2 at S_t = 0 but lambda_max at every decision."""
    from cfgdp_jax.evaluation import lambda_study as LS

    dec = {"first": 40.0, "grasp": 40.0, "cycle ends": [75.0, 110.0]}
    cls = lambda lm, s0, tau, const=False: LS.schedule_at_decisions(lm, s0, tau, const, dec)  # noqa: E731
    zero = cls(1.5, 0.0, 1.0)
    assert zero["schedule_class"] == "constant-like" and zero["lambda_at_grasp"] == pytest.approx(1.5)
    assert LS.schedule_lambda(0.0, 1.5, 0.0, 1.0, False) == pytest.approx(0.75)  # "dynamic" only before the grasp
    paper = cls(1.1, 133.0, 1.0)  # the paper's S_t0 = the mean episode length
    assert paper["schedule_class"] == "dynamic" and paper["lambda_at_grasp"] < 1e-30
    assert paper["lambda_at_cycle_ends"] == pytest.approx(_np_sigmoid_lambda([75.0, 110.0], 1.1, 133.0, 1.0, False))
    assert cls(2.0, 40.0, 5.0)["lambda_at_grasp"] == pytest.approx(1.0)  # half way at S_t0
    assert cls(2.0, 40.0, 5.0)["schedule_class"] == "dynamic"
    assert cls(2.0, 0.0, 1.0, True)["schedule_class"] == "constant-like"  # a constant is constant
    # the boundary: lambda = 0.9 lambda_max exactly at the grasp is dynamic, a little later S_t0 is not
    edge = 40.0 - 10.0 * np.log(9.0)
    assert cls(1.0, edge, 10.0)["lambda_at_grasp"] == pytest.approx(0.9)
    assert cls(1.0, edge, 10.0)["schedule_class"] == "dynamic"
    assert cls(1.0, edge - 0.5, 10.0)["schedule_class"] == "constant-like"
    assert LS.classify_schedule(0.0, 0.0) == "constant-like"  # lambda_max = 0: nothing varies
    # the selection prefers the best truly dynamic schedule over a constant-like one of higher success
    def row(label, sr, const=False, klass="dynamic", mse=0.1):
        return {"label": label, "constant": const, "schedule_class": klass, "success_rate": {"value": sr},
                "mse_exec": mse}
    study = {"rows": [row("const", 1.0, True, "constant-like"), row("S_t0=0", 0.97, klass="constant-like"),
                      row("late", 0.9), row("later", 0.9, mse=0.05), row("bad", 0.2)]}
    chosen, best = LS.choose_schedule(study)
    assert chosen["label"] == "later" and best["label"] == "S_t0=0"  # ties by validation MSE
    chosen, best = LS.choose_schedule({"rows": study["rows"][:2]})  # nothing dynamic: the best, said so
    assert chosen is best and chosen["schedule_class"] == "constant-like"


def test_selected_schedule_overrides_reach_the_sampler(tiny_run):
    from cfgdp_jax.evaluation.paper import selected_overrides

    row = {"constant": False, "lambda_max": 2.0, "s_t0": 46.4, "tau": 5.0}
    s_t = np.array([0.0, 40.0, 46.4, 60.0, 200.0], np.float32)
    for r, ref in ((row, _np_sigmoid_lambda(s_t, 2.0, 46.4, 5.0, False)), ({**row, "constant": True}, np.full(5, 2.0))):
        run = load_run(tiny_run, overrides=selected_overrides(r))
        T_o, H, W = run.policy.obs_horizon, run.cfg.sim.image_height, run.cfg.sim.image_width
        window = {"head": np.zeros((5, T_o, H, W, 3), np.uint8), "wrist": np.zeros((5, T_o, H, W, 3), np.uint8),
                  "qpos": np.zeros((5, T_o, 7), np.float32), "timestep": np.repeat(s_t[:, None], T_o, 1)}
        _, _, lam = R.policy_controller(run).act(None, window, 0, jax.random.PRNGKey(0))
        np.testing.assert_allclose(lam, ref, rtol=1e-5)


def test_paper_scopes_rows_directories_and_work(dataset):
    """`cfgdp paper`'s scopes: the whole paper keeps the directories it always had (so finished
    evaluations are reused); --quick trains dp and cfgdp only, has its own evaluation, study and
    report directories (100 test rollouts never clash with the whole paper's 300), and its
    estimate counts the work it does; bad --policies are refused naming the flag."""
    from cfgdp_jax.evaluation import lambda_study as LS
    from cfgdp_jax.evaluation import paper as P

    chosen = ("policy.lambda_mode=sigmoid", "policy.lambda_max=1.5")
    full = P.FULL.table_rows(chosen)
    assert full == {"dp": ("dp", "eval", ()), "act": ("act", "eval", ()),
                    "cfgdp (paper's schedule)": ("cfgdp", "eval", ()),
                    "cfgdp (schedule chosen on selection)": ("cfgdp", "eval_selected_lambda", chosen)}
    assert P.FULL.extra_rows() == P.EXTRA_ROWS and P.FULL.sub("lambda_study") == "lambda_study"
    # the constant row runs at the chosen schedule's lambda_max, in a directory of that value
    ex = P.FULL.extra_rows(chosen)
    assert ex[P.CONSTANT_ROW] == ("cfgdp", "eval_lambda_constant_1.5", ("policy.lambda_mode=constant",
                                                                         "policy.lambda_max=1.5"))
    assert ex["act (z ~ prior)"] == ("act", "eval_z_prior", ("act.z_mode=prior",))
    assert ex["act + S_t (act-step)"] == ("act-step", "eval", ())
    # act-step is ACT with the step token, trained in runs/act-step-<config>-seed<k>
    assert P.policy_settings("act-step") == ("policy.name=act", "act.step_token=true")
    assert P.policy_settings("dp") == ("policy.name=dp",)
    assert P.train_flags("act-step") == "--policy act act.step_token=true" and P.train_flags("dp") == "--policy dp"
    cfg = get_config("tiny", list(P.policy_settings("act-step")))
    assert cfg.policy.name == "act" and cfg.act.step_token and cfg.train.weight_decay == 1e-4  # ACT's preset
    assert P.FULL.control_policies() == P.TABLE_POLICIES and P.FULL.entropy()
    assert P.FULL.report_dir("reports", "cpu") == Path("reports/cpu")
    q = P.QUICK.table_rows(chosen)
    assert list(q) == ["dp", "cfgdp (paper's schedule)", "cfgdp (schedule chosen on selection)"]
    assert [d for _, d, _ in q.values()] == ["eval_quick", "eval_quick", "eval_selected_lambda_quick"]
    assert list(P.QUICK.extra_rows()) == [P.CONSTANT_ROW]
    assert P.QUICK.control_policies() == () and not P.QUICK.entropy() and not P.QUICK.lambda_sweep
    assert P.QUICK.report_dir("reports", "cpu") == Path("reports/cpu-quick")
    assert list(P.film_rows(P.QUICK)) == ["dp", "cfgdp, chosen schedule", "cfgdp, paper schedule"]
    # the study's grid size is the grid run_study rolls out, on this dataset's S_t0 candidates
    cand = LS.s_t0_candidates(dataset, 2)
    for scope in (P.FULL, P.QUICK):
        grid = LS.grid(cand, taus=scope.study_taus, lambda_max=scope.study_lambda_max)
        assert scope.study_settings() == len(grid.label)
    assert {float(t) for t in LS.grid(cand, taus=P.QUICK.study_taus, lambda_max=P.QUICK.study_lambda_max).tau
            if t < 100} == {1.0}
    wf, wq = P.work_of(P.FULL), P.work_of(P.QUICK)
    assert (wf["evals_per_seed"], wf["control_evals"], wf["film_rows"]) == (9, 3, 5)
    assert (wq["evals_per_seed"], wq["control_evals"], wq["film_rows"]) == (4, 0, 3)
    assert wq["chunks"] < wf["chunks"] / 50  # no Fig. 6 sweep, no entropy, 14 of 132 study settings
    # --policies: the rows follow, the report goes beside the others, a bad list is refused
    sub = P.scope_of(False, "dp,cfgdp,cfgdp-nocfg")
    assert list(sub.extra_rows()) == ["cfgdp-nocfg", P.CONSTANT_ROW] and not sub.entropy()
    assert sub.sub("eval") == "eval" and sub.report_dir("r", "cpu") == Path("r/cpu-dp-cfgdp-cfgdp-nocfg")
    assert sub.control_policies() == ("dp", "cfgdp")
    assert P.scope_of(True, "dp,cfgdp") is P.QUICK and P.scope_of(False, None) is P.FULL
    assert P.scope_of(True, "cfgdp,act").report_dir("r", "cpu") == Path("r/cpu-quick-cfgdp-act")
    with pytest.raises(ConfigError, match="--policies=dp,act: must include cfgdp"):
        P.scope_of(False, "dp,act")
    with pytest.raises(ConfigError, match="--policies=dp,cfgdpp"):
        P.scope_of(False, "dp,cfgdpp")
    with pytest.raises(ConfigError, match="none twice"):
        P.scope_of(True, "cfgdp,cfgdp")
    # the report's study command: the defaults' flags left out, any other grid or directory spelled out
    rd = Path("runs/cfgdp-cpu-seed0")
    assert P.study_command(P.FULL, rd, "d", 30) == "cfgdp lambda-study --run runs/cfgdp-cpu-seed0 --data d --episodes 30"
    assert P.study_command(P.QUICK, rd, "d", 30).endswith(
        "--out runs/cfgdp-cpu-seed0/lambda_study_quick --taus 1 --lambda-max 1.1 1.5")
    same_size = dataclasses.replace(P.FULL, study_taus=(2.0, 5.0, 10.0, 20.0))
    assert same_size.study_settings() == P.FULL.study_settings()
    assert "--taus 2 5 10 20 --lambda-max 0.5 1 1.1 1.5 2 3" in P.study_command(same_size, rd, "d", 30)
    # --episodes and --no-control change the scope that run_paper reads (and its report line)
    e = P.scope_of(True, None, episodes=7, no_control=True)
    assert (e.episodes, e.control, e.name, e.policies) == (7, False, "quick", P.QUICK.policies)
    assert (P.QUICK.episodes, P.FULL.episodes, P.FULL.control) == (100, 300, True)
    f = P.scope_of(False, None, no_control=True)
    assert not f.control and f.control_policies() == () and f.episodes == 300
    with pytest.raises(ConfigError, match="--episodes=0"):
        P.scope_of(False, None, episodes=0)


def test_paper_tiny_scope_has_every_section_at_small_sizes():
    """`cfgdp paper --config tiny` (the smoke test) runs the tiny preset's scope: every section
    of the whole paper (all policies and rows, the control, Figs. 5 and 6, five film rows) at
    small sizes, in directories of its own; the command line's --episodes, --selection-episodes,
    --control-episodes, --policies and --no-control still win; its timeout is shorter than the
    whole paper's and still longer than the longest demo."""
    from cfgdp_jax.evaluation import paper as P
    from cfgdp_jax.tasks.screw import demonstrator

    T, F = P.TINY, P.FULL
    assert P.scope_of(config="tiny") is T and P.scope_of(config="cpu") is F
    assert P.scope_of(True, config="tiny") is P.QUICK
    # the command line of today builds on FULL without the config: run_paper rebuilds it on TINY
    assert P.for_config(F, "tiny", selection_episodes=F.selection_episodes, control_episodes=F.control_episodes) == T
    assert P.for_config(F, "cpu") is F and P.for_config(P.QUICK, "tiny") is P.QUICK
    # every report section's work is there, but no training of its own for act-step (left out,
    # and said so) and one closed-loop row more than before the ACT rows: act with z ~ prior
    assert T.policies == tuple(p for p in P.POLICIES if p != "act-step") and T.entropy() and T.lambda_sweep
    assert list(T.table_rows()) == list(F.table_rows())
    assert list(T.extra_rows()) == [r for r in P.EXTRA_ROWS if r not in ("act + S_t (act-step)", "act (z ~ prior)")]
    assert "act (z ~ prior)" in F.extra_rows() and "policies not trained: act-step" in P.scope_lines(T)[0]
    assert "the row(s) act (z ~ prior)" in P.scope_lines(T)[0]
    assert list(P.film_rows(T)) == list(P.film_rows(F))
    wt, wf = P.work_of(T), P.work_of(F)
    assert wt["film_rows"] == wf["film_rows"] and wt["evals_per_seed"] == wf["evals_per_seed"] - 2 == 4 + 3
    # the control's section, with its cfgdp row only (the report names the rows left out)
    assert T.control_policies() == ("cfgdp",) and F.control_policies() == P.TABLE_POLICIES and wt["control_evals"] == 1
    assert "the control's dp, act row(s)" in P.scope_lines(T)[0]
    assert 0 < wt["study_settings"] <= 14 and 0 < wt["chunks"] < wf["chunks"] / 40
    # small counts, and apart from any other scope's results
    assert T.episodes <= 21 and T.selection_episodes <= 10 and T.control_episodes <= 21 and T.films == 1
    # one width of closed loop (one compile of the physics step and of each policy call): the
    # evaluations, the control's, Fig. 3, the films' selection rollouts and every study loop
    per_loop = T.study_batch_envs // T.selection_episodes
    assert T.study_settings() % per_loop == 0 and per_loop * T.selection_episodes == T.episodes
    assert T.episodes == T.control_episodes == T.fig3_width == T.film_seeds
    assert T.sub("eval") not in ("eval", P.QUICK.sub("eval"))
    assert T.report_dir("reports", "tiny") == Path("reports/tiny")
    assert P.scope_lines(T) and "21 test rollouts a row (300)" in P.scope_lines(T)[0]
    # explicit flags win, with or without the config
    for s in (P.scope_of(False, None, episodes=7, config="tiny"),
              P.for_config(P.scope_of(False, None, episodes=7), "tiny")):
        assert s.episodes == 7 and dataclasses.replace(s, episodes=T.episodes) == T
    s = P.for_config(P.scope_of(False, "dp,cfgdp", no_control=True), "tiny", selection_episodes=5, control_episodes=3)
    assert (s.selection_episodes, s.control_episodes, s.control, s.policies) == (5, 3, False, ("dp", "cfgdp"))
    assert (s.name, s.report, s.study_settings()) == (T.name, "dp-cfgdp", T.study_settings())
    assert P.scope_of(False, None, config="tiny", selection_episodes=4, control_episodes=6).control_episodes == 6
    with pytest.raises(ConfigError, match="--selection-episodes=0"):
        P.for_config(F, "tiny", selection_episodes=0)
    # the preset: a shorter timeout that every demo still fits in
    tiny, cpu = get_config("tiny"), get_config("cpu")
    assert demonstrator.max_demo_steps(tiny.sim) < tiny.sim.max_steps < cpu.sim.max_steps


@pytest.mark.parametrize("kw, match", [({"taus": (0.0,)}, "--taus"), ({"taus": ()}, "--taus"),
                                       ({"lambda_max": (-1.0,)}, "--lambda-max"),
                                       ({"lambda_max": (float("nan"),)}, "--lambda-max")])
def test_lambda_study_refuses_a_bad_grid(kw, match, tmp_path):
    from cfgdp_jax.evaluation import lambda_study as LS

    with pytest.raises(ConfigError, match=match):
        LS.run_study(None, None, tmp_path / "study", **kw)
    assert not (tmp_path / "study").exists()


def test_paper_estimate_leaves_out_what_is_finished(tmp_path):
    """A rerun's estimate counts only the work still to do: evaluations with a finished
    metrics.json of the scope's rollout count, lambda-study settings already rolled out, the
    finished Fig. 6 sweep and Fig. 5 entropy; an evaluation of another count is not finished."""
    from cfgdp_jax.evaluation import paper as P

    root, reps = tmp_path / "runs", tmp_path / "reports"

    def put_eval(d, n):
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"settings": {"version": E.EVAL_VERSION, "episodes": n}}))

    kw = dict(episodes=300, control_episodes=100, reports_root=reps)
    none = P.finished_work(root, "cpu", 1, P.FULL, **kw)
    assert none == {"evals": 0, "control_evals": 0, "study_settings": 0, "study_mse": False,
                    "lambda_sweep": False, "entropy": False}
    put_eval(root / "dp-cpu-seed0" / "eval", 300)
    put_eval(root / "cfgdp-cpu-seed0" / "eval_selected_lambda", 300)
    put_eval(root / "act-cpu-seed0" / "eval", 100)  # another rollout count: to be redone
    put_eval(root / "dp-cpu-control-seed0" / "eval", 100)
    put_eval(root / "dp-cpu-seed0" / "eval_quick", 100)
    study = root / "cfgdp-cpu-seed0" / "lambda_study"
    study.mkdir()
    rows = [{"label": str(i), "mse_exec": 0.1, **({"success_rate": {}} if i < 40 else {})} for i in range(132)]
    (study / "study.json").write_text(json.dumps({"rows": rows}))
    (root / "cfgdp-cpu-seed0" / "ablate_lambda").mkdir()
    (root / "cfgdp-cpu-seed0" / "ablate_lambda" / "ablate_lambda.json").write_text("{}")
    f = P.finished_work(root, "cpu", 1, P.FULL, **kw)
    assert f == {"evals": 2, "control_evals": 1, "study_settings": 40, "study_mse": True,
                 "lambda_sweep": True, "entropy": False}
    assert P.finished_work(root, "cpu", 1, P.QUICK, **dict(kw, episodes=100))["evals"] == 1
    (study / "study.json").write_text("{not json")
    assert P.finished_work(root, "cpu", 1, P.FULL, **kw)["study_settings"] == 0
    # the seconds: one evaluation 60 s, a sampling call 0.5 s, 600 steps
    args = (60.0, 0.5, 600)
    ws = dict(seeds=1, episodes=300, selection_episodes=30, control_episodes=100)
    e0, o0 = P.work_seconds(*args, **ws, scope=P.FULL)
    e1, o1 = P.work_seconds(*args, **ws, scope=P.FULL, finished=f)
    study_s = 60.0 * 0.5 * 30 / 300  # one setting: half the steps, 30 of 300 rollouts
    assert e0 - e1 == pytest.approx(2 * 60.0 + 60.0 * 100 / 300 + 40 * study_s)
    assert o0 - o1 == pytest.approx((132 * 2 * 256 + 22 * 10 * 256) * 0.5 / 300)
    everything = {"evals": 9, "control_evals": 3, "study_settings": 132, "study_mse": True,
                  "lambda_sweep": True, "entropy": True}
    e2, o2 = P.work_seconds(*args, **ws, scope=P.FULL, finished=everything)
    assert e2 == pytest.approx(5 * 60.0 * 8 / 300) and o2 == pytest.approx(P.FILM_RENDER_S)  # the films only


def test_paper_paired_rows_ceiling_and_schedule_lines():
    """REPORT.md's pieces beyond Table I on hand-made evaluations: each row against dp and
    cfgdp-nocfg on the same poses (paired by rollout seed, in any order), the t interval with
    several seeds, the memoryless ceiling beside dp, the schedules' class at the decisions."""
    from cfgdp_jax.diffusion.guidance import make_guidance
    from cfgdp_jax.evaluation import paper as P

    rng = np.random.default_rng(0)
    seeds = list(range(30_000_000, 30_000_040))

    def ev(p_success, order):
        s = (rng.random(40) < p_success)
        sd = [seeds[i] for i in order]
        return {"per_rollout": {"seed": sd, "success": [bool(s[i]) for i in order],
                                "success_at_least": [bool(s[i]) or i % 2 == 0 for i in order]}}

    evals = {"dp": [ev(0.15, range(40)), ev(0.15, range(40))],
             "cfgdp-nocfg": [ev(0.95, range(39, -1, -1)), ev(0.95, range(40))],
             "cfgdp (chosen)": [ev(0.95, rng.permutation(40)), ev(0.9, range(40))]}
    paired = P.paired_table(evals)
    assert set(paired["dp"]) == {"cfgdp-nocfg"} and set(paired["cfgdp (chosen)"]) == {"dp", "cfgdp-nocfg"}
    d = paired["cfgdp (chosen)"]["dp"]["success"]

    def by_seed(e):
        return np.array([dict(zip(e["per_rollout"]["seed"], e["per_rollout"]["success"]))[s] for s in seeds], float)

    direct = np.mean([by_seed(a) - by_seed(b) for a, b in zip(evals["cfgdp (chosen)"], evals["dp"])])
    assert d["diff"] == pytest.approx(direct) and d["seeds"] == 2 and d["lo"] < d["diff"] < d["hi"]
    assert d["t_lo"] is not None
    md = P.paired_md(paired, 2)
    assert "vs dp (exactly K)" in md and "vs cfgdp-nocfg (at least K)" in md and " t [" in md
    # the ceiling beside dp
    table = {"dp": {"success_rate": {"value": 0.16, "lo": 0.127, "hi": 0.194}}}
    line = P.ceiling_lines(memoryless_ceiling(2), 2, table["dp"])[0]
    assert "14.8 %" in line and "dp: 16.0 % [12.7, 19.4]" in line
    assert P.ceiling_lines(None, 1, table["dp"]) == []  # the control: no look-alike states
    # the schedules at the decisions
    dec = {"grasp": 40.0, "grasp_min": 35.0, "grasp_max": 46.0, "first": 40.0, "cycle ends": [75.0, 110.0]}

    class _Run:
        def __init__(self, g):
            self.guidance = g

    runs = {"paper": _Run(make_guidance(1.1, 133.0, 1.0)), "S_t0=0": _Run(make_guidance(1.5, 0.0, 1.0)),
            "constant": _Run(make_guidance(1.5, 0.0, 1.0, "constant"))}
    chosen = {"label": "late", "schedule_class": "dynamic"}
    best = {"label": "S_t0=0", "schedule_class": "constant-like", "success_rate": {"value": 1.0},
            "lambda_at_grasp": 1.5}
    text = "\n".join(P.schedule_lines(runs, dec, chosen, best))
    assert "| paper | lambda_max 1.1, S_t0 133.0, tau 1 | 0.00 |" in text and text.count("constant-like") >= 3
    assert "| S_t0=0 | lambda_max 1.5, S_t0 0.0, tau 1 | 1.50 | 1.50, 1.50 | constant-like |" in text
    assert "the best truly dynamic one" in text
    # the answer reads the paired interval where there is one, the rows' own intervals where not
    row = lambda v, lo, hi: {"success_rate": {"value": v, "lo": lo, "hi": hi}}  # noqa: E731
    tab = {"dp": row(0.16, 0.13, 0.19), "cfgdp (paper's schedule)": row(0.13, 0.10, 0.17),
           "cfgdp (schedule chosen on selection)": row(0.966, 0.94, 0.98)}
    ext = {"cfgdp-nocfg": row(0.963, 0.94, 0.98), P.CONSTANT_ROW: row(0.95, 0.92, 0.97)}
    pr = {"cfgdp (schedule chosen on selection)": {
        "cfgdp-nocfg": {"success": {"diff": 0.003, "lo": -0.01, "hi": 0.017}},
        P.CONSTANT_ROW: {"success": {"diff": 0.016, "lo": 0.002, "hi": 0.03}}}}
    ans = P.answer_lines(tab, ext, {"label": "late", "schedule_class": "dynamic"}, 3, pr)
    assert "cfgdp-nocfg 96.3 % [94.0, 98.0]: not distinguishable (the paired interval holds 0)" in ans
    assert f"{P.CONSTANT_ROW} 95.0 % [92.0, 97.0]: higher (paired interval above 0) (+1.6 points" in ans
    assert "dp 16.0 % [13.0, 19.0]: higher, intervals apart (+80.6 points)" in ans and "(late, dynamic)" in ans


def test_paper_spreads_its_evaluations_and_study_through_the_commands(tmp_path, monkeypatch):
    """`cfgdp paper --eval-processes N` hands each test evaluation and the lambda study to
    `cfgdp eval` / `cfgdp lambda-study` over N processes (whose results equal one process's,
    the test below): their command lines carry the report's settings, and a failed command
    stops the report naming it."""
    from cfgdp_jax.evaluation import paper as P

    ns = cli.build_parser("eval").parse_args(P.eval_argv(tmp_path / "r", tmp_path / "r/eval_x", 21, 1,
                                                         ("policy.lambda_max=1.5",)))
    assert (ns.run, ns.out, ns.episodes, ns.set, ns.record) == (str(tmp_path / "r"), str(tmp_path / "r/eval_x"),
                                                                21, "test", 1)
    assert ns.overrides == ["policy.lambda_max=1.5"] and ns.no_progress
    ns = cli.build_parser("lambda-study").parse_args(P.study_argv(P.TINY, tmp_path / "c", "data/d", 3, 200))
    assert (ns.episodes, ns.max_steps, ns.trials, ns.batch_envs) == (3, 200, 1, 21)
    assert (ns.out, tuple(ns.taus), tuple(ns.lambda_max)) == (str(tmp_path / "c" / "lambda_study_smoke"), (1.0,),
                                                              (1.1, 1.5))
    ns = cli.build_parser("lambda-study").parse_args(P.study_argv(P.FULL, tmp_path / "c", "data/d", 30, 300))
    assert ns.out == str(tmp_path / "c" / "lambda_study")
    monkeypatch.setattr(distributed, "launch_local", lambda argv, n: 3)
    with pytest.raises(RuntimeError, match="cfgdp eval --run .* over 2 processes: exit code 3"):
        P._in_processes(P.eval_argv(tmp_path, tmp_path, 2, 0), 2, tmp_path / "metrics.json")
    with pytest.raises(ConfigError, match="--eval-processes=0"):
        P.run_paper("tiny", 1, str(tmp_path), eval_processes=0)


def test_eval_spread_over_two_processes_is_the_one_process_eval(tiny_run, tmp_path):
    """`cfgdp eval --processes 2`: each process steps and renders its share of the rollouts
    (rollout 2 and 3 on process 1, which also records one), every policy call samples the whole
    gathered batch: the traces, metrics and recorded episodes are those of one process."""
    import subprocess
    import sys

    one = E.evaluate(load_run(tiny_run), tmp_path / "one", episodes=N_ENVS, record=3,
                            max_steps=MAX_STEPS, progress=False)
    proc = subprocess.run([sys.executable, "-m", "cfgdp_jax.cli", "eval", "--run", str(tiny_run),
                           "--episodes", str(N_ENVS), "--record", "3", "--max-steps", str(MAX_STEPS),
                           "--no-progress", "--processes", "2", "--out", str(tmp_path / "two")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.count("success") == 1  # process 0 alone reports (and writes)
    two = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert two["summary"] == json.loads(json.dumps(one["summary"]))
    assert two["per_rollout"] == json.loads(json.dumps(one["per_rollout"]))
    a, b = np.load(tmp_path / "one" / "traces.npz"), np.load(tmp_path / "two" / "traces.npz")
    for k in a.files:
        if k != "latency_ms":  # wall time
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert np.abs(np.diff(a["qpos"], axis=1)).max() > 0  # the arms moved
    for i in range(3):
        ea, eb = (read_episode(tmp_path / d / f"rollout_{i:03d}.mcap") for d in ("one", "two"))
        for k in ("head", "wrist", "qpos", "action"):
            np.testing.assert_array_equal(ea[k], eb[k], err_msg=f"rollout {i} {k}")
