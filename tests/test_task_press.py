"""The press task (cfgdp_jax/tasks/press): scripted demos, the look-alike decision states, the
press counter's hysteresis, its outcomes and metrics, its episodes through the data layer and
the memoryless ceiling. One compiled rollout (K = 3, 4 lanes) serves every test: the hand-made
presses are edited plans driven through the same program, and the episodes come from the same
cached env and demonstrator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cfgdp_jax.config import SimConfig

K = 3
LANES = 4


@pytest.fixture(scope="module")
def press():
    from cfgdp_jax import tasks
    from cfgdp_jax.sim import scripted
    from cfgdp_jax.tasks.press import demonstrator

    cfg = SimConfig(task="press", image_height=32, image_width=40, cycles=K)
    env = scripted.cached_env(cfg)  # what generate_episodes runs, so its episodes share the compile
    demo = tasks.of(cfg).make_demo(cfg)
    keys = scripted.episode_keys(range(LANES))
    traj = scripted.scripted_rollout(env, demo, keys, max_steps=demonstrator.max_demo_steps(cfg))
    init, _ = scripted._compiled(env, demo)
    _, plans = init(keys)
    return {"cfg": cfg, "env": env, "demo": demo, "keys": keys, "traj": traj, "plans": plans}


def _end(traj, i):
    from cfgdp_jax.sim.scripted import episode_end

    return episode_end(traj["done"][i])


def _decision_steps(plans, i):
    """S_t of the K + 1 settled hovers (the end of each settle segment) of episode i."""
    se = np.asarray(plans.seg_end[i])
    return [int(se[2 + 5 * k]) for k in range(K + 1)]


def test_scripted_demos_succeed_with_exactly_K_presses(press):
    traj = press["traj"]
    for i in range(LANES):
        T = _end(traj, i)
        c = traj["cycles"][i, :T]
        assert traj["success"][i, T - 1] and traj["rested"][i, T - 1], f"demo {i} did not succeed"
        assert c[-1] == K
        steps = np.flatnonzero(np.diff(c))  # each count is one step of +1, during a press
        assert len(steps) == K and np.all(np.diff(c)[steps] == 1)
        assert np.all(traj["pressing"][i, steps + 1]), "a press counted with the presser off the cap"
        # the cap is fully pressed once per stroke and back at exactly 0 between strokes
        down = traj["travel"][i, :T] > 0
        assert np.count_nonzero(np.diff(down.astype(int)) == 1) == K
        assert traj["travel"][i, :T].max() == pytest.approx(0.010)
        ph = traj["phase"][i, :T]
        assert set(np.unique(ph)) == {0, 1, 2, 3, 4} and np.all(np.diff(ph[ph != 1]) >= 0)


def test_the_K_plus_1_hover_states_look_alike(press):
    from cfgdp_jax.sim.render import get_renderer

    traj, env, cfg = press["traj"], press["env"], press["cfg"]
    ren = get_renderer(env.mj_model, cfg.image_height, cfg.image_width)
    for i in range(2):
        idx = _decision_steps(press["plans"], i)
        assert traj["cycles"][i, idx].tolist() == list(range(K + 1))
        # the same joint targets (bit for bit), the arm settled at the same pose
        a = traj["action"][i, [s - 1 for s in idx]]
        assert np.array_equal(a, np.repeat(a[:1], K + 1, 0))
        q = traj["qpos"][i, idx]
        assert np.abs(q - q[0]).max() < 5e-5 and np.abs(traj["qvel"][i, idx]).max() < 1e-3
        # the button: the same scene state as at reset (S_t = 0), bit for bit
        for k in ("render_mocap_pos", "render_mocap_quat"):
            assert np.array_equal(traj[k][i, idx], np.repeat(traj[k][i, :1], K + 1, 0))
        imgs = ren.render({k: traj["render_" + k][i, idx] for k in ("qpos", "mocap_pos", "mocap_quat")})
        for cam, im in imgs.items():
            diff = np.abs(im.astype(int) - im[:1].astype(int))
            assert diff.mean() < 0.01, f"{cam}: hover images differ (mean {diff.mean():.4f})"
        # while the cap is pressed it does look different (the test can see a press)
        mid = int(np.argmax(traj["travel"][i]))
        pressed = ren.render({k: traj["render_" + k][i, [idx[0], mid]] for k in ("qpos", "mocap_pos", "mocap_quat")})
        assert np.abs(pressed["head"][0].astype(int) - pressed["head"][1].astype(int)).sum() > 0


def test_a_press_counts_once_per_stroke_and_a_half_press_not_at_all(press):
    """Edited plans (hand-made presses through the same compiled rollout): lane 0 as planned;
    lane 1 presses to 50 %, 100 %, 60 % of the travel; lane 2 lets the cap up only to 50 %
    between the first two full strokes (no re-arm); lane 3 lets it up to 20 % there (re-arm)."""
    from cfgdp_jax.sim import scripted
    from cfgdp_jax.tasks.press import demonstrator, scene

    plans = press["plans"]
    pa, pb = np.array(plans.pa), np.array(plans.pb)
    tip_z = lambda frac: scene.CAP_TOP_REST - frac * scene.TRAVEL + scene.PRESS_TIP  # noqa: E731
    down = lambda k: 3 + 5 * k  # noqa: E731  (segments of press k: down, hold, up, pause, settle)

    def set_bottom(i, k, frac):
        d = down(k)
        pb[i, d, 2] = pa[i, d + 1, 2] = pb[i, d + 1, 2] = pa[i, d + 2, 2] = tip_z(frac)

    def set_top_after(i, k, frac):  # the cap let up only to `frac` between press k and k + 1
        d = down(k)
        pb[i, d + 2, 2] = pa[i, d + 3, 2] = pb[i, d + 3, 2] = pa[i, d + 4, 2] = pb[i, d + 4, 2] = tip_z(frac)
        pa[i, down(k + 1), 2] = tip_z(frac)

    for k, frac in enumerate((0.5, 1.0 + demonstrator.OVERSHOOT / scene.TRAVEL, 0.6)):
        set_bottom(1, k, frac)
    set_top_after(2, 0, 0.5)
    set_top_after(3, 0, 0.2)
    edited = plans._replace(pa=pa, pb=pb)
    traj = scripted.scripted_rollout(press["env"], press["demo"], press["keys"], plans=edited,
                                    max_steps=demonstrator.max_demo_steps(press["cfg"]))
    cycles = [int(traj["cycles"][i, _end(traj, i) - 1]) for i in range(LANES)]
    assert cycles == [3, 1, 2, 3]
    peak = lambda i, k: traj["travel"][i, int(edited.seg_end[i, down(k) - 1]):int(edited.seg_end[i, down(k) + 2])].max()  # noqa: E731
    assert 0.4 < peak(1, 0) / scene.TRAVEL < 0.6 and 0.5 < peak(1, 2) / scene.TRAVEL < 0.7
    lowest = lambda i: traj["travel"][i, int(edited.seg_end[i, down(0) + 2]):int(edited.seg_end[i, down(1)])].min()  # noqa: E731
    assert 0.4 < lowest(2) / scene.TRAVEL < 0.6 and 0.1 < lowest(3) / scene.TRAVEL < 0.3
    assert traj["success"][0, _end(traj, 0) - 1] and not traj["success"][1, _end(traj, 1) - 1]
    # the task's outcomes of these traces: lane 1 stopped early (a premature stop) after two
    # partial presses; the bounce lanes touched the cap twice (the first two strokes in one touch)
    from cfgdp_jax import tasks

    out = tasks.get("press").outcomes(traj, press["cfg"], press["cfg"].max_steps)
    assert out["success"].tolist() == [True, False, False, True]
    assert out["premature_stop"].tolist() == [False, True, True, False]
    assert out["touches"].tolist() == [3, 3, 2, 2] and out["partial_presses"].tolist() == [0, 2, 0, 0]
    assert not out["timeout"].any() and out["repetitive"].tolist() == [0, 0, 0, 0]


def test_outcomes_of_hand_built_traces():
    from cfgdp_jax import tasks

    task = tasks.get("press")
    T = 8
    tr = {"cycles": np.array([[0, 1, 2, 3, 4, 4, 4, 4], [0, 1, 1, 1, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1, 1, 1]]),
          "pressing": np.array([[1, 0, 1, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0, 0], [0, 1, 1, 0, 0, 0, 0, 0]], bool),
          "in_end_zone": np.array([[0, 0, 0, 0, 1, 1, 1, 1], [0] * T, [0, 0, 0, 1, 1, 1, 1, 1]], bool)}
    tr["rested"] = np.zeros((3, T), bool)
    tr["rested"][[0, 2], 5:] = True
    tr["phase"] = np.where(tr["rested"], 4, 1)
    out = task.outcomes(tr, SimConfig(task="press", cycles=K), 600)
    # rollout 0: 4 presses (one repeated), ended resting off the button; 1: timed out; 2: stopped after 1
    assert out["cycles"].tolist() == [4, 1, 1] and out["repetitive"].tolist() == [1, 0, 0]
    assert out["success"].tolist() == [False] * 3 and out["success_at_least"].tolist() == [True, False, False]
    assert out["timeout"].tolist() == [False, True, False] and out["premature_stop"].tolist() == [False, False, True]
    assert out["termination_step"].tolist() == [5, 600, 5] and out["touches"].tolist() == [3, 1, 1]
    assert [m.key for m in task.metrics][0] == "success_rate"


def test_episodes_through_the_data_layer(press, tmp_path):
    """generate_episodes (the `cfgdp demos` path) gives the task's trace fields and meta; an
    MCAP round trip keeps them; the film's recorded scene is the env's."""
    from cfgdp_jax import tasks
    from cfgdp_jax.data.mcap_io import read_episode, write_episode
    from cfgdp_jax.sim import scripted

    cfg, task = press["cfg"], tasks.get("press")
    eps = scripted.generate_episodes(cfg, [1, 3], render=True, batch_size=LANES)
    for ep in eps:
        assert ep["meta"]["task"] == "press" and ep["meta"]["success"] and ep["meta"]["required_cycles"] == K
        assert set(task.field_names) <= set(ep) and ep["head"].shape[1:] == (32, 40, 3)
        back = read_episode(write_episode(tmp_path / f"e{ep['meta']['seed']}.mcap", ep, "png"))
        for k in task.field_names:
            assert np.array_equal(back[k], ep[k]), k
        assert back["meta"]["plate_pose"] == ep["meta"]["plate_pose"]
        assert task.film_outcome(back) == "success"
        assert "presses 3/3" in task.film_overlay(back, len(back["cycles"]) - 1, "1.0")[0]
    # `cfgdp video` films a recorded file in its own task's scene (no sim.task given)
    from cfgdp_jax import cli

    films = tmp_path / "films"
    films.mkdir()
    write_episode(films / "rollout_000.mcap", eps[0], "png")
    assert cli.main(["video", str(films), "--height", "32", "--width", "48", "--stride", "50", "--no-progress"]) == 0
    assert (films / "video" / "rollout_000.mp4").stat().st_size > 0
    i = 3  # lane 3 of the fixture's rollout is seed 3
    qpos, mpos, mquat = task.scene_states(eps[1], cfg)
    T = len(qpos)
    np.testing.assert_allclose(mpos, press["traj"]["render_mocap_pos"][i, :T], atol=1e-6)
    np.testing.assert_allclose(mquat, press["traj"]["render_mocap_quat"][i, :T], atol=1e-6)
    stats = task.dataset_stats(eps, cfg)["cycle_end_steps"]
    assert stats["missing"] == {"1": 0, "2": 0, "3": 0} and stats["gaps"]["1-2"] > 0
    # a Dataset of them is the press task's; training with another sim.task refuses it
    from cfgdp_jax.config import ConfigError, get_config
    from cfgdp_jax.data.dataset import dataset_from_episodes
    from cfgdp_jax.training.train import check_task

    ds = dataset_from_episodes([{**ep, "meta": {**ep["meta"], "split": s}} for ep, s in zip(eps, ("train", "val"))])
    assert ds.task == "press" and ds.cycles.max() == K
    tiny = get_config("tiny")
    check_task(dataclasses.replace(tiny, sim=cfg), ds)
    with pytest.raises(ConfigError, match="sim.task='screw'.*task 'press'"):
        check_task(dataclasses.replace(tiny, sim=dataclasses.replace(cfg, task="screw")), ds)
    # ... and with another K (sim.cycles) too, naming both values
    from cfgdp_jax.training.train import check_cycles

    check_cycles(dataclasses.replace(tiny, sim=cfg), ds)
    with pytest.raises(ConfigError, match="sim.cycles=2, but .*K = 3"):
        check_cycles(dataclasses.replace(tiny, sim=dataclasses.replace(cfg, cycles=2)), ds)
    # the lambda study's decisions: the first touch of the cap and the presses' counts (train episode)
    from cfgdp_jax.evaluation import lambda_study

    tr = eps[0]
    dec = lambda_study.decision_steps(ds, K)
    assert dec["first_touch"] == dec["first"] == float(np.argmax(tr["pressing"]))
    assert dec["cycle ends"] == [float(np.argmax(tr["cycles"] >= k)) for k in range(1, K + 1)]
    cand = lambda_study.s_t0_candidates(ds, K)
    assert cand["mean last-cycle end"] == dec["cycle ends"][-1] and cand["mean episode length"] == len(tr["cycles"])
    # `cfgdp paper`: the data's task and K are the trainings' settings; another --task is refused
    from cfgdp_jax.evaluation.paper import data_settings

    assert data_settings("tiny", ds, str(tmp_path)) == ["sim.task=press", "sim.cycles=3"]
    assert data_settings("tiny", ds, str(tmp_path), ["sim.cycles=3"], task="press") == ["sim.task=press"]
    with pytest.raises(ConfigError, match=f"--task screw: {tmp_path}/dataset.json .* of task 'press'"):
        data_settings("tiny", ds, str(tmp_path), task="screw")


def test_decision_steps_of_hand_made_episodes():
    """Each task's decisions for the lambda study: the screwing task's first grasped frame, the
    press task's first touch of the cap, and the frames each count k = 1..K is made (-1: never)."""
    from cfgdp_jax import tasks

    cycles = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 2])
    on = np.array([0, 0, 1, 1, 0, 1, 1, 0, 0, 0], bool)
    first, ends = tasks.get("press").decision_steps({"cycles": cycles, "pressing": on, "travel": 0 * cycles}, 3)
    assert first == 2 and ends.tolist() == [3, 6, -1]
    first, ends = tasks.get("screw").decision_steps({"cycles": cycles, "grasped": np.roll(on, 2)}, 2)
    assert first == 4 and ends.tolist() == [3, 6]
    first, _ = tasks.get("press").decision_steps({"cycles": 0 * cycles, "pressing": 0 * on}, 1)
    assert first == -1
    assert (tasks.get("screw").decision_name, tasks.get("press").decision_name) == ("grasp", "first touch")
    for t in ("screw", "press"):  # the study's table column is a declared rate
        assert tasks.get(t).metric(tasks.get(t).decision_metric).is_rate


def test_paper_names_press_runs_as_cfgdp_train_does():
    """`cfgdp paper` on press demos uses (and so reuses) the runs `cfgdp train --data DIR` writes."""
    from cfgdp_jax.cli import default_run_dir
    from cfgdp_jax.evaluation.paper import run_dir, runs_name

    for data in ("data/press", "data/press/", "/x/press-tiny"):
        for config in ("cpu", "tiny"):
            assert str(run_dir(__import__("pathlib").Path("runs"), "dp", runs_name(config, data, "press"), 0)) \
                == default_run_dir("dp", config, 0, data)
    assert runs_name("cpu", "data/screw", "screw") == "cpu" and runs_name("cpu", "/tmp/x", "screw") == "cpu"


def test_memoryless_ceiling_is_the_maximum_over_p():
    from cfgdp_jax import tasks

    memoryless_ceiling = tasks.get("press").memoryless_ceiling

    p = np.linspace(0.0, 1.0, 200_001)
    for k in range(1, 7):
        brute = float(np.max(p * (1.0 - p) ** k))  # stop with probability p at each look-alike hover
        assert memoryless_ceiling(SimConfig(cycles=k)) == pytest.approx(brute, abs=1e-9)
    assert memoryless_ceiling(SimConfig(cycles=3)) == pytest.approx(0.10546875)  # 10.5 %


def test_probe_refuses_press_demos(tmp_path):
    """`cfgdp probe` asks the screwing task's questions: press demos get a clear error (exit 2)."""
    import json

    from cfgdp_jax import cli

    (tmp_path / "dataset.json").write_text(json.dumps({"files": [], "split": {"val": []},
                                                       "config": {"sim": {"task": "press"}}}))
    assert cli.main(["probe", "--data", str(tmp_path)]) == 2
