"""The task variants of the scripted demonstrator (sim.task_variant), the probes that say what
they alias (docs/sim.md, "Task variants"), and the one-cycle control."""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError, SimConfig, get_config
from cfgdp_jax.evaluation import probe
from cfgdp_jax.sim import scripted
from cfgdp_jax.tasks.screw import demonstrator, scene

# demo_action of the demonstrator before the task variants existed (commit 8abcd57), for
# pose (0.38, -0.12, 0.2) and PRNGKey(7): `legacy` must reproduce it
OLD_ACTIONS = {
    0: [-0.7265999913215637, 1.4907000064849854, 0.0, -2.261399984359741, 2.341399908065796, -1.0266000032424927, 0.0],
    30: [-0.13937349617481232, 1.213869333267212, 0.0, -1.2133092880249023, 1.570236325263977, -1.9101699590682983, 1.7213822502526455e-05],
    41: [-0.1537799835205078, 1.2827991247177124, 0.0, -1.3055367469787598, 1.593533992767334, -1.768883228302002, 0.02500000037252903],
    52: [-0.03341947868466377, 1.656050205230713, 0.0, -1.718883991241455, 1.6336301565170288, -0.7232210636138916, 0.02500000037252903],
    70: [-0.1477726846933365, 1.250011920928955, 0.0, -1.2622665166854858, 1.5830509662628174, -1.8367583751678467, 0.02500000037252903],
    110: [-0.13937349617481232, 1.1807907819747925, 0.0, -1.4378186464309692, 1.8278242349624634, -1.9101699590682983, 0.0],
    125: [-0.42727965116500854, 1.2186988592147827, 0.0, -1.4010339975357056, 1.753131628036499, -2.198076009750366, 0.0],
}
OLD_SEG_END = [19.322534561157227, 19.322534561157227, 27.910327911376953, 29.910327911376953, 35.2776985168457,
               37.2776985168457, 52.30633544921875, 67.33497619628906, 82.36361694335938, 97.39225769042969,
               101.6861572265625, 104.6861572265625, 112.20047760009766, 115.20047760009766, 134.52301025390625]


def _plan(variant, K=2):
    cfg = SimConfig(cycles=K, task_variant=variant)
    return demonstrator.plan_demo(cfg, jnp.asarray([0.38, -0.12, 0.2], jnp.float32), jax.random.PRNGKey(7))


def test_task_variant_is_validated():
    with pytest.raises(ConfigError, match="sim.task_variant"):
        get_config("tiny", ["sim.task_variant=hard"])
    assert get_config("tiny").sim.task_variant == "paper"


def test_legacy_variant_is_the_earlier_demonstrator():
    plan = _plan("legacy")
    for t, a in OLD_ACTIONS.items():
        np.testing.assert_allclose(np.asarray(demonstrator.demo_action(plan, t)), a, rtol=0, atol=1e-6)
    # the same segment ends, plus zero-length settles (which no control step ever falls in)
    ends = np.asarray(plan.seg_end)[np.asarray(plan.seg_dur) > 0]
    old = np.asarray(OLD_SEG_END)[np.diff(np.r_[0.0, OLD_SEG_END]) > 0]
    np.testing.assert_allclose(ends[:-1], old, rtol=0, atol=1e-4)


def _grip(plan, t, m, d):
    import mujoco

    d.qpos[:] = np.asarray(demonstrator.demo_action(plan, t), np.float64)
    mujoco.mj_kinematics(m, d)
    return d.site("grip").xpos.copy()


def test_paper_variant_approaches_along_the_handle_and_settles_between_strokes():
    import mujoco

    m = scene.load_model(SimConfig())
    d = mujoco.MjData(m)
    new, old = _plan("paper"), _plan("legacy")
    grasp, yaw = demonstrator.handle_grip_pose(new.pose, jnp.float32(0.0))
    grasp, out = np.asarray(grasp), -np.array([math.cos(float(yaw)), math.sin(float(yaw)), 0.0])
    # the hover before the descent: paper beyond the handle's tip at handle height, legacy 8 cm above
    t_new, t_old = float(new.seg_end[0]) + 0.5, float(old.seg_end[0]) + 0.5
    p_new, p_old = _grip(new, t_new, m, d), _grip(old, t_old, m, d)
    np.testing.assert_allclose(p_new, grasp + 0.10 * out + [0, 0, 0.01], atol=2e-3)
    np.testing.assert_allclose(p_old, grasp + [0, 0, 0.08], atol=2e-3)
    assert np.linalg.norm(p_new[:2] - grasp[:2]) > 0.09  # comes in from the side ...
    # ... while both retreat straight up: 10 cm above the grasp point after the lift
    def after_lift(plan):
        lifts = [i for i in range(len(plan.mode)) if int(plan.mode[i]) == demonstrator.MODE_LINE
                 and float(plan.pb[i][2]) > float(plan.pa[i][2]) + 0.05]
        return _grip(plan, float(plan.seg_end[lifts[0]]) + 0.01, m, d)
    for plan in (new, old):
        np.testing.assert_allclose(after_lift(plan), grasp + [0, 0, 0.10], atol=2e-3)
    # settles: a hold before the first stroke and after every return stroke; none in legacy
    def arc_holds(p):  # durations of the wrench-still segments while grasped: pause, settles
        return [float(p.seg_dur[i]) for i in range(len(p.mode))
                if int(p.mode[i]) == demonstrator.MODE_ARC and float(p.wa[i]) == float(p.wb[i])]
    assert arc_holds(new)[1:] == [demonstrator.SETTLE_STEPS] * 3 and arc_holds(old)[1:] == [0.0] * 3
    assert arc_holds(new)[0] == arc_holds(old)[0] <= 3  # the same random pause
    stroke = lambda p: max(float(w) for w in p.wb)  # noqa: E731
    assert stroke(new) == pytest.approx(math.radians(60.07)) and stroke(old) == pytest.approx(math.radians(62))
    # every target of the paper variant stays above the handle's height (table at 0.80 m)
    zs = [_grip(new, t, m, d)[2] for t in np.arange(0.0, float(new.seg_end[-2]), 0.5)]
    assert min(zs) > scene.WORKPIECE_Z + scene.HANDLE_Z - 1e-3


def _episodes(sim_small, variant, seeds):
    """qpos-only scripted episodes of `variant` on the fixture's compiled env (same width)."""
    cfg, B = sim_small["cfg2"], sim_small["batch"]
    env = scripted.cached_env(cfg)
    keys = scripted.episode_keys(seeds)
    vcfg = dataclasses.replace(cfg, task_variant=variant)
    plans = jax.jit(jax.vmap(lambda k: demonstrator.plan_demo(
        vcfg, env.sample_pose(jax.random.split(k)[0]), jax.random.split(k)[1])))(keys)
    traj = scripted.scripted_rollout(env, None, keys, batch_size=B, plans=plans)
    return scripted.episodes_from_rollout(traj, seeds, cfg, env, render=False)


def test_default_task_strokes_alike_and_approach_unlike_retreat(sim_small):
    """On the default task a probe on (qpos, qpos change) tells stroke 1 from stroke 2 no better
    than chance, also on the first two frames of a stroke, where the earlier demonstrator's
    carried-over return stroke showed; and it tells the approach from the retreat."""
    t0 = time.perf_counter()
    assert sim_small["cfg2"].task_variant == "paper"
    seeds = list(range(300, 336))
    split = ["val" if i % 4 == 0 else "train" for i in range(len(seeds))]  # 27 train, 9 val
    eps = _episodes(sim_small, "paper", seeds)
    assert all(ep["meta"]["success"] for ep in eps)
    r = probe.probe_episodes(eps, split, "stroke", "qpos+change")
    assert r.n > 200 and r.at_chance and r.accuracy < r.chance + 0.07, r
    for head in (1, 2):
        r = probe.probe_episodes(eps, split, "stroke", "qpos+change", head=head)
        assert r.at_chance, (head, r)
    r = probe.probe_episodes(eps, split, "grasp", "qpos+change")
    assert r.n == 180 and r.lo > 0.95, r
    # control: the earlier demonstrator's second stroke starts from the lagging return stroke,
    # which the same probe sees on the stroke's first frame (all 18 validation strokes)
    old = _episodes(sim_small, "legacy", seeds)
    r = probe.probe_episodes(old, split, "stroke", "qpos+change", head=1)
    assert r.lo > r.chance + 0.2, r
    assert time.perf_counter() - t0 < 60


def _settled_grasps(plan):
    """Joint targets at the middle of every settle (a wrench-still grasped hold of > 0 steps)."""
    mids = [float(plan.seg_end[i]) - float(plan.seg_dur[i]) / 2 for i in range(len(plan.mode))
            if int(plan.mode[i]) == demonstrator.MODE_ARC and float(plan.wa[i]) == float(plan.wb[i])
            and float(plan.seg_dur[i]) == demonstrator.SETTLE_STEPS]
    return np.stack([np.asarray(demonstrator.demo_action(plan, t)) for t in mids])


def test_without_the_final_return_the_release_looks_like_no_other_decision():
    """With the return stroke even K = 1 has two look-alike decision states: the settled grasp
    before the stroke (tighten next) and after the return (release next) are the same targets.
    sim.final_return=false releases at the top of the stroke instead: the two settles differ by
    the 60 deg swing, and the hand lets go and lifts at the handle's turned grip point."""
    import mujoco

    pose = jnp.asarray([0.38, -0.12, 0.2], jnp.float32)
    plan = lambda **kw: demonstrator.plan_demo(SimConfig(cycles=1, **kw), pose, jax.random.PRNGKey(7))  # noqa: E731
    alias, ctrl = _settled_grasps(plan()), _settled_grasps(plan(final_return=False))
    assert len(alias) == len(ctrl) == 2
    np.testing.assert_allclose(alias[0], alias[1], atol=1e-6)  # before the stroke == after the return
    np.testing.assert_allclose(ctrl[0], alias[0], atol=1e-6)  # the same first settle ...
    assert np.abs(ctrl[1] - ctrl[0]).max() > 0.3  # ... but the release settle is 60 deg away
    p = plan(final_return=False)
    assert len(p.mode) == len(plan().mode) - 1  # one stroke fewer
    # the hand opens at the turned grip point (the handle at +60.07 deg) and lifts 10 cm from it
    m = scene.load_model(SimConfig())
    d = mujoco.MjData(m)
    top, _ = demonstrator.handle_grip_pose(pose, jnp.float32(math.radians(demonstrator.PAPER_STROKE_DEG)))
    opens = [i for i in range(len(p.mode)) if float(p.ha[i]) > float(p.hb[i])]
    t_open = float(p.seg_end[opens[0]]) - 0.5
    np.testing.assert_allclose(_grip(p, t_open, m, d), np.asarray(top), atol=2e-3)
    lifts = [i for i in range(len(p.mode)) if int(p.mode[i]) == demonstrator.MODE_LINE
             and float(p.pb[i][2]) > float(p.pa[i][2]) + 0.05]
    np.testing.assert_allclose(_grip(p, float(p.seg_end[lifts[0]]) + 0.01, m, d), np.asarray(top) + [0, 0, 0.10],
                               atol=2e-3)
    # K = 2 without the final return: the first cycle still returns, the second does not
    p2 = demonstrator.plan_demo(SimConfig(cycles=2, final_return=False), pose, jax.random.PRNGKey(7))
    strokes = [(float(p2.wa[i]), float(p2.wb[i])) for i in range(len(p2.mode))
               if int(p2.mode[i]) == demonstrator.MODE_ARC and float(p2.wa[i]) != float(p2.wb[i])]
    assert [b > a for a, b in strokes] == [True, False, True]


def test_control_demos_success_and_rollout_metrics(tmp_path, sim_cfg2):
    """The control (evaluation/paper/scope.py CONTROL_OVERRIDES): one cycle, no return, nothing to
    count. The demonstrator, the env's success check, the rollout metrics and the dataset summary
    all work with a single stroke released at its top."""
    from cfgdp_jax.data import demos
    from cfgdp_jax.evaluation import paper
    from cfgdp_jax.evaluation import closed_loop as R

    cfg1 = dataclasses.replace(sim_cfg2, cycles=1, final_return=False)
    assert get_config("tiny", list(paper.CONTROL_OVERRIDES)).sim == dataclasses.replace(get_config("tiny").sim,
                                                                                         cycles=1, final_return=False)
    env = scripted.cached_env(cfg1)
    seeds = [0, 1, 2]
    res = R.closed_loop(env, R.scripted_controller(env, exec_steps=8), seeds, record=(0, 1, 2))
    m = R.rollout_metrics_of(res, cfg1)
    np.testing.assert_array_equal(m.success, True)
    np.testing.assert_array_equal(m.cycles, 1)
    np.testing.assert_array_equal(m.repetitive, 0)
    np.testing.assert_array_equal(res.traces["success"][:, -1], True)  # the env's own check
    np.testing.assert_allclose(np.degrees(res.traces["wrench_angle"][:, -1]), 60.0, atol=1.0)  # left at the top
    eps = R.rollout_episodes(res, cfg1, source="scripted")
    for ep in eps:
        assert np.degrees(ep["bolt_angle"][-1]) == pytest.approx(60.0, abs=0.5)

    cfg = get_config("tiny", [*paper.CONTROL_OVERRIDES, "sim.image_height=32", "sim.image_width=40",
                              "policy.crop_height=0", "policy.crop_width=0",
                              "data.num_episodes=3", "data.batch_envs=4", f"sim.max_steps={cfg1.max_steps}"])
    assert cfg.sim == cfg1
    summary = demos.make_demos(cfg, tmp_path / "k1", generate=lambda *a, **k: [dict(e) for e in eps],
                               progress=False, log=lambda s: None)
    assert summary["success_rate"] == 1.0 and summary["num_failed"] == 0
    ce = summary["cycle_end_steps"]
    assert list(ce["per_cycle"]) == ["1"] and ce["per_cycle"]["1"]["n"] == 3 and ce["gaps"] == {}


def test_a_dataset_from_before_the_variants_is_the_legacy_task(tmp_path):
    import json

    from cfgdp_jax.config import to_dict
    from cfgdp_jax.data import demos

    cfg = get_config("tiny")
    sim = to_dict(cfg.sim)
    sim.pop("task_variant")  # a summary written before the settings existed
    sim.pop("final_return")
    fp = {"sim": sim, "data": {k: getattr(cfg.data, k) for k in demos._DATA_FINGERPRINT}}
    (tmp_path / "dataset.json").write_text(json.dumps({"fingerprint": fp}))
    with pytest.raises(ConfigError, match="sim.task_variant='legacy' there, 'paper' now"):
        demos.check_compatible(cfg, tmp_path)
    demos.check_compatible(get_config("tiny", ["sim.task_variant=legacy"]), tmp_path)
    with pytest.raises(ConfigError, match="sim.final_return=True there, False now"):  # it had the return
        demos.check_compatible(get_config("tiny", ["sim.task_variant=legacy", "sim.final_return=false"]), tmp_path)


def test_timing_spread_between_cycles_changes_only_the_cycles():
    """sim.cycle_speed_spread / sim.cycle_pause_steps: each cycle's strokes get a factor of their
    own within [1 - c, 1 + c] of the episode's, the settle before each cycle a pause in
    0..cycle_pause_steps, and every other segment (and the episode's own draws) stays as it was."""
    K, c, P = 4, 0.3, 12
    pose = jnp.asarray([0.38, -0.12, 0.2], jnp.float32)
    base_cfg = SimConfig(cycles=K)
    cfg = dataclasses.replace(base_cfg, cycle_speed_spread=c, cycle_pause_steps=P)
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    plan = jax.vmap(lambda k: demonstrator.plan_demo(cfg, pose, k))(keys)
    base = jax.vmap(lambda k: demonstrator.plan_demo(base_cfg, pose, k))(keys)
    dur, bdur, mode = np.asarray(plan.seg_dur), np.asarray(base.seg_dur), np.asarray(plan.mode[0])
    wa, wb = np.asarray(plan.wa[0]), np.asarray(plan.wb[0])
    strokes = np.flatnonzero((mode == demonstrator.MODE_ARC) & (wa != wb))  # 2K: tighten, return
    # the settle before cycle 1 and the one after each return stroke
    settles = [int(strokes[0]) - 1] + [i + 1 for i in strokes[1::2]]
    assert len(strokes) == 2 * K and len(settles) == K + 1
    f = np.asarray(plan.speed)[:, None]
    g = dur[:, strokes] / (demonstrator.STROKE * f)  # each stroke's own factor
    np.testing.assert_allclose(g[:, 0::2], g[:, 1::2], rtol=1e-6)  # a cycle's two strokes alike
    assert g.min() >= 1 - c - 1e-6 and g.max() <= 1 + c + 1e-6 and g.std(axis=1).min() > 0.01
    extra = dur[:, settles] - demonstrator.SETTLE_STEPS
    assert np.all(extra[:, -1] == 0)  # the last settle is the release's: no pause
    assert set(np.unique(extra[:, :-1]).astype(int)) == set(range(P + 1))  # 0..P, every value seen
    rest = np.setdiff1d(np.arange(dur.shape[1]), np.r_[strokes, settles])
    np.testing.assert_array_equal(dur[:, rest], bdur[:, rest])  # nothing else moved
    np.testing.assert_array_equal(np.asarray(plan.speed), np.asarray(base.speed))
    # the episode bound covers the slowest draw (the rest segment starts before it)
    assert float(np.asarray(plan.seg_end)[:, -2].max()) < demonstrator.max_demo_steps(cfg) - cfg.rest_steps
    with pytest.raises(ConfigError, match="sim.cycle_speed_spread"):
        get_config("tiny", ["sim.cycle_speed_spread=0.5"])
    with pytest.raises(ConfigError, match="sim.cycle_pause_steps"):
        get_config("tiny", ["sim.cycle_pause_steps=-1"])
