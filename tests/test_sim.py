"""Simulator tests: scripted demos succeed with exactly K cycles (K = 2 simulated; the plan for
K = 1..4), aliasing of the hex head,
determinism by seed, IK against MuJoCo FK (float64), ratchet and cycle counter, frozen done.

MJX compiles once per session (tests/conftest.py fixtures, one batch width)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cfgdp_jax.config import SimConfig
from cfgdp_jax.data.episode import ARRAY_FIELDS, validate_episode
from cfgdp_jax.sim import ik, scripted, spec
from cfgdp_jax.tasks.screw import demonstrator, scene
from cfgdp_jax.tasks.screw.spec import PHASE_INDEX
from cfgdp_jax.sim.render import get_renderer


# ---------------------------------------------------------------------------------------------
# scripted episodes
# ---------------------------------------------------------------------------------------------


def test_the_plan_strokes_K_times_for_any_K():
    """Any K (the simulated K = 2 below, K = 1 in tests/test_task_variants.py's control): K
    forward strokes of one angle, a return after each but the last when final_return is off,
    and a plan that ends later with every cycle, within max_demo_steps."""
    pose = jnp.asarray([0.38, -0.12, 0.2], jnp.float32)
    for final_return in (True, False):
        ends = []
        for K in (1, 2, 3, 4):
            cfg = SimConfig(cycles=K, final_return=final_return)
            plan = demonstrator.plan_demo(cfg, pose, jax.random.PRNGKey(7))
            dur = np.asarray(plan.seg_dur)
            arc = (np.asarray(plan.mode) == demonstrator.MODE_ARC) & (dur > 0)
            turn = (np.asarray(plan.wb) - np.asarray(plan.wa))[arc]
            strokes, returns = turn[turn > 0.5], turn[turn < -0.5]
            assert len(strokes) == K and len(returns) == K - 1 + final_return, (K, final_return)
            np.testing.assert_allclose(np.abs(np.concatenate([strokes, returns])), strokes[0], rtol=1e-6)
            ends.append(float(np.asarray(plan.seg_end)[-2]))  # the last segment is the endless rest
            assert ends[-1] < demonstrator.max_demo_steps(cfg)
        assert np.all(np.diff(ends) > 0), ends


def test_scripted_episodes_succeed_with_exactly_K_cycles(sim_small):
    K = 2
    cfg = sim_small[f"cfg{K}"]
    for ep in sim_small[K]:
        ep = validate_episode(ep)
        m = ep["meta"]
        T = len(ep["timestep"])
        assert m["success"] is True and m["required_cycles"] == K and m["length"] == T
        assert m["source"] == "scripted" and m["split"] is None
        assert int(ep["cycles"][-1]) == K
        assert np.all(np.diff(ep["cycles"]) >= 0) and np.all(np.diff(ep["cycles"]) <= 1)
        assert np.all(np.diff(ep["bolt_angle"]) >= -1e-7)  # the ratchet never loosens
        # K strokes of ~62 deg turn the bolt; the returns do not
        assert abs(float(ep["bolt_angle"][-1]) - K * demonstrator.STROKE_ANGLE) < math.radians(8)
        assert ep["phase"][0] == PHASE_INDEX["reach"] and ep["phase"][-1] == PHASE_INDEX["done"]
        assert np.all(np.diff(ep["phase"]) >= 0)  # reach -> screw -> retract -> rest -> done
        assert ep["in_end_zone"][-1] and not ep["grasped"][-1]
        assert ep["head"].shape == (T, cfg.image_height, cfg.image_width, 3)
        assert ep["wrist"].shape == (T, cfg.image_height, cfg.image_width, 3)
        assert ep["head"].std() > 10 and ep["wrist"].std() > 10  # real pictures, not blank
        pose = m["workpiece_pose"]
        assert abs(pose["x"] - scene.WORKPIECE_NOMINAL[0]) <= cfg.workpiece_xy_range + 1e-6
        assert abs(pose["y"] - scene.WORKPIECE_NOMINAL[1]) <= cfg.workpiece_xy_range + 1e-6
        assert abs(pose["yaw"]) <= math.radians(cfg.workpiece_yaw_range_deg) + 1e-6
    lengths = [len(ep["timestep"]) for ep in sim_small[K]]
    assert all(90 <= n <= 170 + 30 * (K - 2) for n in lengths), lengths


def test_same_seed_same_episode_bitwise_whatever_the_batch(sim_small):
    cfg, B = sim_small["cfg2"], sim_small["batch"]
    ref = sim_small[2][2]  # seed 2, generated together with seeds 0 and 1
    # alone, and after seed 6 that wants the same lane (two batches, order kept)
    timing = {}
    eps = scripted.generate_episodes(cfg, [6, 2], render=True, batch_size=B, timing=timing)
    assert timing["simulate_s"] > 0 and timing["render_s"] > 0
    assert [e["meta"]["seed"] for e in eps] == [6, 2]
    again = eps[1]
    for k in ARRAY_FIELDS:
        assert again[k].dtype == ref[k].dtype and again[k].shape == ref[k].shape, k
        assert np.array_equal(again[k], ref[k]), k
    assert again["meta"] == ref["meta"]
    # the two-stage path (env, keys) with the same lanes gives the same arrays
    env = scripted.cached_env(cfg)
    traj = scripted.scripted_rollout(env, scripted.episode_keys([0, 1, 2]), batch_size=B)
    (cut,) = scripted.episodes_from_rollout({k: v[2:3] for k, v in traj.items()}, [2], cfg, env, render=False)
    for k in ("qpos", "qvel", "action", "bolt_angle", "cycles", "phase"):
        assert np.array_equal(cut[k], ref[k]), k
    assert scripted.lane_batches([0, 1, 5, 4, 9], 4) == [[0, 1, None, None], [4, 5, None, None],
                                                       [None, 9, None, None]]
    # and different seeds give different episodes
    assert not np.array_equal(sim_small[2][0]["action"][:50], sim_small[2][1]["action"][:50])


def test_cycle_end_steps_statistic(sim_small):
    """Cycle ends on the simulator's K = 2 episodes (hand-made counters, K up to 3:
    tests/test_data.py::test_cycle_end_steps_against_loop)."""
    from cfgdp_jax.tasks.screw.stats import cycle_end_steps, cycle_end_summary

    ends = np.stack([cycle_end_steps(ep["cycles"], 2) for ep in sim_small[2]])
    assert ends.shape == (3, 2) and np.all(ends > 0) and np.all(np.diff(ends, axis=1) > 0)
    for ep, e in zip(sim_small[2], ends):
        for k, s in enumerate(e, 1):
            assert ep["cycles"][s] == k and ep["cycles"][s - 1] == k - 1
    summ = cycle_end_summary([ep["cycles"] for ep in sim_small[2]], 2)
    assert summ["gaps"]["1-2"] == summ["per_cycle"]["2"]["min"] - summ["per_cycle"]["1"]["max"] > 0


# ---------------------------------------------------------------------------------------------
# aliasing: the hex head is 6-fold symmetric and sinks < 0.5 mm a cycle
# ---------------------------------------------------------------------------------------------


def _bolt_mocap_np(pose, theta):
    pos = np.array([pose[0], pose[1], scene.WORKPIECE_Z - scene.SINK_PER_RAD * theta])
    h = 0.5 * (pose[2] - theta)
    return pos, np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def test_aliasing_bolt_at_theta_and_theta_plus_60_look_the_same(sim_small):
    cfg = sim_small["cfg2"]
    m = scene.load_model(cfg)
    ep = sim_small[2][0]
    t = int(np.argmax(ep["grasped"])) + 2  # hand on the handle, start of cycle 1
    p = ep["meta"]["workpiece_pose"]
    pose = (p["x"], p["y"], p["yaw"])
    d = mujoco.MjData(m)
    d.qpos[:7] = ep["qpos"][t]
    d.mocap_pos[scene.MOCAP_WORKPIECE] = (pose[0], pose[1], scene.WORKPIECE_Z)
    d.mocap_pos[scene.MOCAP_WRENCH] = (pose[0], pose[1], scene.WORKPIECE_Z)
    for i in (scene.MOCAP_WORKPIECE, scene.MOCAP_WRENCH):
        d.mocap_quat[i] = (math.cos(pose[2] / 2), 0, 0, math.sin(pose[2] / 2))
    theta = 0.3
    angles = [theta, theta + math.pi / 3, theta + math.pi / 6]
    inp = {"qpos": np.repeat(d.qpos[None], 3, 0), "mocap_pos": np.repeat(d.mocap_pos[None], 3, 0),
           "mocap_quat": np.repeat(d.mocap_quat[None], 3, 0)}
    for j, a in enumerate(angles):
        inp["mocap_pos"][j, scene.MOCAP_BOLT], inp["mocap_quat"][j, scene.MOCAP_BOLT] = _bolt_mocap_np(pose, a)
    out = get_renderer(m, 64, 64).render(inp)
    for cam in spec.CAMERA_NAMES:
        im = out[cam].astype(np.int16)
        d60, d30 = np.abs(im[1] - im[0]), np.abs(im[2] - im[0])
        assert d60.mean() < 1.0, (cam, d60.mean())
        n60, n30 = int((d60.max(-1) > 20).sum()), int((d30.max(-1) > 20).sum())
        if cam == "wrist":  # close-up of the hex: at +30 deg the corners move, at +60 only the sink
            assert n30 >= 15 and n30 > 3 * n60, (n30, n60)
        else:  # the hex is a few pixels wide in the head camera
            assert d60.max() <= 10 and d30.max() > 100, (d60.max(), d30.max())


def test_bolt_sink_setting_makes_the_count_weakly_visible(sim_small):
    """sim.bolt_sink_mm: the default sinks the bolt the scene's 0.4 mm per 60 deg (invisible, the
    test above); 3 mm a cycle shows in the wrist camera after one cycle, through the env's own
    mocap_for (what env.step and the films use)."""
    from cfgdp_jax.tasks.screw import env as sim_env

    cfg = sim_small["cfg2"]
    assert sim_env.sink_per_rad(cfg) == scene.SINK_PER_RAD
    deep = dataclasses.replace(cfg, bolt_sink_mm=3.0)
    assert sim_env.sink_per_rad(deep) == pytest.approx(0.003 / (math.pi / 3))
    m = scene.load_model(cfg)
    ep = sim_small[2][0]
    t = int(np.argmax(ep["grasped"])) + 2
    p = ep["meta"]["workpiece_pose"]
    pose = np.asarray([p["x"], p["y"], p["yaw"]], np.float32)
    changed = {}
    for name, c in (("default", cfg), ("deep", deep)):
        frames = []
        for bolt in (0.3, 0.3 + math.pi / 3):
            mpos, mquat = sim_env.mocap_for(pose, 0.0, bolt, m.nmocap, sink=sim_env.sink_per_rad(c))
            frames.append({"qpos": ep["qpos"][t][None].astype(np.float64), "mocap_pos": np.asarray(mpos)[None],
                           "mocap_quat": np.asarray(mquat)[None]})
        bolt_z = [f["mocap_pos"][0, scene.MOCAP_BOLT, 2] for f in frames]
        np.testing.assert_allclose(bolt_z[0] - bolt_z[1], c.bolt_sink_mm / 1000, atol=1e-6)  # float32 z
        ims = [get_renderer(m, 64, 64).render(f)["wrist"][0].astype(np.int16) for f in frames]
        changed[name] = int((np.abs(ims[1] - ims[0]).max(-1) > 20).sum())
    assert changed["deep"] >= 10 and changed["deep"] > 3 * changed["default"], changed


# ---------------------------------------------------------------------------------------------
# IK against MuJoCo forward kinematics (float64)
# ---------------------------------------------------------------------------------------------


def test_ik_matches_mujoco_fk(sim_cfg2):
    m = scene.load_model(sim_cfg2)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    n = 40
    targets = np.stack([rng.uniform(0.18, 0.45, n), rng.uniform(-0.5, -0.05, n), rng.uniform(0.82, 1.05, n)], 1)
    yaws = rng.uniform(-math.pi, math.pi, n)
    q = np.asarray(ik.arm_ik(targets, yaws), np.float64)
    lo, hi = m.jnt_range[:6, 0], m.jnt_range[:6, 1]
    for i in range(n):
        assert np.all(q[i] >= lo) and np.all(q[i] <= hi), (targets[i], q[i])
        d.qpos[:] = 0
        d.qpos[:6] = q[i]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site("grip").xpos, targets[i], atol=2e-5)
        R = d.body("hand").xmat.reshape(3, 3)  # columns: hand axes in world
        np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-5)  # hand points down
        zyaw = math.atan2(R[1, 2], R[0, 2])
        assert abs(float(ik.wrap_angle(zyaw - yaws[i]))) < 1e-4


def test_demonstrator_targets_reachable_over_the_pose_range(sim_cfg2):
    r, y = sim_cfg2.workpiece_xy_range, math.radians(sim_cfg2.workpiece_yaw_range_deg)
    poses = np.array([[scene.WORKPIECE_NOMINAL[0] + sx * r, scene.WORKPIECE_NOMINAL[1] + sy * r, sw * y]
                      for sx in (-1, 1) for sy in (-1, 1) for sw in (-1, 1)], np.float32)
    w = np.linspace(0, demonstrator.STROKE_ANGLE, 7, dtype=np.float32)
    p, _ = demonstrator.handle_grip_pose(jnp.asarray(poses)[:, None], jnp.asarray(w)[None])
    assert float(jnp.min(ik.reach_margin(p))) > 0.03
    assert float(jnp.min(ik.reach_margin(p + jnp.array([0, 0, demonstrator.PRE_GRASP_HEIGHT])))) > 0.03
    corners = np.array([[scene.END_ZONE_CENTER[0] + sx * (scene.END_ZONE_HALF[0] - demonstrator.END_MARGIN),
                         scene.END_ZONE_CENTER[1] + sy * (scene.END_ZONE_HALF[1] - demonstrator.END_MARGIN),
                         scene.TABLE_Z + demonstrator.END_HEIGHT] for sx in (-1, 1) for sy in (-1, 1)])
    assert float(jnp.min(ik.reach_margin(corners))) > 0.03


# ---------------------------------------------------------------------------------------------
# ratchet, cycle counter and frozen-after-done on a hand-driven wrench
# ---------------------------------------------------------------------------------------------


def test_ratchet_and_cycle_counter_on_a_hand_driven_wrench(sim_small):
    cfg, B = sim_small["cfg2"], sim_small["batch"]
    env = scripted.cached_env(cfg)
    keys = scripted.episode_keys([5] * B)
    demo = demonstrator.make_demo(cfg)
    # the plans init_episode draws (pose key, demonstrator key), without the env reset's MJX ops
    plans = jax.jit(jax.vmap(lambda k: demo.plan(env.sample_pose(jax.random.split(k)[0]),
                                                 jax.random.split(k)[1])))(keys)
    # the 4 stroke segments (K = 2) driven through: 0 -> 40 (< 45: no count) -> 0 -> 55 (count)
    # -> 25 (back 30: not re-armed); then the settle (or, without one, the open segment) drags
    # the wrench back to 0 (re-arm)
    deg = math.radians
    mode, wa0, wb0 = (np.asarray(x[0]) for x in (plans.mode, plans.wa, plans.wb))
    arc = np.nonzero((mode == demonstrator.MODE_ARC) & (wa0 != wb0))[0]  # not the pause, settles
    assert len(arc) == 4
    wa, wb = np.asarray(plans.wa).copy(), np.asarray(plans.wb).copy()
    for seg, (a, b) in zip(arc, [(0, 40), (40, 0), (0, 55), (55, 25)]):
        wa[:, seg], wb[:, seg] = deg(a), deg(b)
    plans = plans._replace(wa=jnp.asarray(wa), wb=jnp.asarray(wb))
    traj = scripted.scripted_rollout(env, demo, keys, batch_size=B, plans=plans)
    w, bolt, cyc = traj["wrench_angle"][0], traj["bolt_angle"][0], traj["cycles"][0]
    # ratchet: the bolt turns by exactly the positive part of every wrench increment
    np.testing.assert_allclose(np.diff(bolt), np.maximum(0.0, np.diff(w)), atol=1e-5)
    assert abs(bolt[-1] - deg(95)) < deg(6), np.degrees(bolt[-1])
    assert w.max() > deg(50) and w.max() < deg(60)
    assert cyc[-1] == 1  # only the 55-deg stroke counted
    first = int(np.argmax(cyc >= 1))
    assert w[first] - w[:first].min() >= deg(45) and w[first - 1] - w[:first].min() < deg(45)
    # cycles != K: resting in the end-zone ends the episode, but not as a success
    done = traj["done"][0]
    assert done.any() and not traj["success"][0].any()
    T = int(np.argmax(done))
    # frozen after done: every recorded field stays constant
    for k, v in traj.items():
        if v.ndim >= 2 and v.shape[1] == done.shape[0] and k != "action":
            assert np.array_equal(v[0, T:], np.repeat(v[0, T:T + 1], v.shape[1] - T, 0)), k
