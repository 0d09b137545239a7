"""Presentation films (`cfgdp video`, evaluation/film.py, sim/present.py).

Recorded rollouts come from the scripted demonstrator in the closed loop (4 environments, like
test_evaluation: the jitted control step is shared); films are rendered at a small size."""

import av
import numpy as np
import pytest

from cfgdp_jax import cli
from cfgdp_jax.data.mcap_io import read_episode, write_episode
from cfgdp_jax.evaluation import film as F
from cfgdp_jax.evaluation import closed_loop as R
from cfgdp_jax.sim import present
from cfgdp_jax.tasks.screw import scene
from cfgdp_jax.tasks.screw.film import estimate_wrench_angle
from cfgdp_jax.sim.render import BatchRenderer
from cfgdp_jax.sim.scripted import cached_env

H, W = 180, 320  # film size in these tests (the default is 640x360)


@pytest.fixture(scope="module")
def recorded(sim_cfg2, tmp_path_factory):
    """Two recorded scripted rollouts written as rollout MCAPs (PNG: images exact)."""
    env = cached_env(sim_cfg2)
    res = R.closed_loop(env, R.scripted_controller(env, exec_steps=4), [0, 1, 2, R.EVAL_SEED_BASE],
                        record=(0, 3))
    eps = R.rollout_episodes(res, sim_cfg2, source="rollout:scripted")
    d = tmp_path_factory.mktemp("rollouts")
    for i, ep in enumerate(eps):
        write_episode(d / f"rollout_{i:03d}.mcap", ep, image_format="png")
    return d, eps


def test_policy_cameras_unchanged_by_the_presentation_camera(sim_cfg2, recorded):
    ep = recorded[1][0]
    task = scene.load_model(sim_cfg2)
    assert present.PRESENT_CAMERA not in scene.build_mjcf(sim_cfg2)
    qpos, mpos, mquat = F.scene_states(ep, sim_cfg2)
    rows = [0, len(qpos) // 2, len(qpos) - 1]
    inputs = {"qpos": qpos[rows], "mocap_pos": mpos[rows], "mocap_quat": mquat[rows]}
    before = BatchRenderer(task, sim_cfg2.image_height, sim_cfg2.image_width).render(inputs)
    # the task's MJCF + the presentation camera + a bigger buffer, same quality: same head/wrist
    import mujoco

    pm = mujoco.MjModel.from_xml_string(present.build_present_mjcf(sim_cfg2, H, W, shadows=False, samples=0))
    assert pm.ncam == task.ncam + 1 and (pm.nq, pm.nmocap, pm.ngeom) == (task.nq, task.nmocap, task.ngeom)
    with_cam = BatchRenderer(pm, sim_cfg2.image_height, sim_cfg2.image_width).render(inputs)
    pr = present.PresentRenderer(sim_cfg2, H, W)  # a presentation renderer in use beside it
    pr.render(qpos[rows], mpos[rows], mquat[rows])
    after = BatchRenderer(task, sim_cfg2.image_height, sim_cfg2.image_width).render(inputs)
    pr.close()
    for c in ("head", "wrist"):
        assert np.array_equal(before[c], with_cam[c]) and np.array_equal(before[c], after[c])
        assert before[c].std() > 5  # real images


def test_recorded_scene_replays_the_policy_view_exactly(sim_cfg2, recorded):
    """The /scene topic round-trips, and the replayed states give back the recorded head and
    wrist images bit for bit (the scene is rebuilt exactly, nothing re-simulated)."""
    d, eps = recorded
    back = read_episode(d / "rollout_000.mcap")
    assert np.array_equal(back["scene"]["wrench_angle"], eps[0]["scene"]["wrench_angle"])
    w = back["scene"]["wrench_angle"]
    assert w.max() > 1.0  # the wrench turned (two 60 deg strokes)
    qpos, mpos, mquat = F.scene_states(back, sim_cfg2)
    img = BatchRenderer(scene.load_model(sim_cfg2), sim_cfg2.image_height, sim_cfg2.image_width).render(
        {"qpos": qpos, "mocap_pos": mpos, "mocap_quat": mquat})
    assert np.array_equal(img["head"], back["head"]) and np.array_equal(img["wrist"], back["wrist"])
    # files without /scene (older rollouts, demos): the wrench angle rebuilt from the joints
    pose = [back["meta"]["workpiece_pose"][k] for k in ("x", "y", "yaw")]
    est = estimate_wrench_angle(scene.load_model(sim_cfg2), back["qpos"], back["grasped"], pose)
    assert np.abs(est - w).max() < 0.1


def test_outcomes_and_the_choice_of_initial_conditions(recorded):
    ep = recorded[1][0]
    assert ep["meta"]["rested"] is True and F.outcome_of(ep) == "success"
    assert F.outcome_of({**ep, "meta": {k: v for k, v in ep["meta"].items() if k != "rested"}}) == "success"
    more = {**ep, "cycles": np.where(ep["cycles"] >= 2, ep["cycles"] + 1, ep["cycles"])}
    assert F.outcome_of(more) == "repeated cycles"
    fewer = {**ep, "cycles": np.minimum(ep["cycles"], 1)}
    assert F.outcome_of(fewer) == "premature stop"
    T = len(ep["phase"]) - 3  # cut before the end: never done
    cut = {k: (v[:T] if isinstance(v, np.ndarray) else v) for k, v in ep.items()}
    cut["meta"] = {**ep["meta"], "rested": False}
    assert F.outcome_of(cut) == "timeout"
    out = {"dp": {1: "timeout", 2: "success", 3: "premature stop", 4: "timeout"},
           "act": {1: "timeout", 2: "success", 3: "timeout", 4: "success"},
           "cfgdp": {1: "timeout", 2: "success", 3: "success", 4: "success"},
           "cfgdp-nocfg": {1: "success", 2: "success", 3: "success", 4: "success"}}
    assert F.choose_initial_conditions(out, 3) == [3, 4, 1]  # 3 kinds, 2 kinds, then all-timeout
    # other primary rows rank otherwise: seed 1 now differs among them (nocfg succeeds), as seed 4 does
    assert F.choose_initial_conditions(out, 3, primary=("dp", "act", "cfgdp-nocfg")) == [3, 1, 4]
    assert R.selection_seeds(2) == [R.SELECTION_SEED_BASE, R.SELECTION_SEED_BASE + 1]
    assert R.SELECTION_SEED_BASE + R.SEED_RANGE <= R.EVAL_SEED_BASE  # disjoint from the test seeds


def _decode(path):
    with av.open(str(path)) as c:
        codec = c.streams.video[0].codec_context.name
        return codec, [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def test_cfgdp_video_frames_size_and_overlay_text(sim_cfg2, recorded, tmp_path):
    d, _ = recorded
    out = tmp_path / "films"
    assert cli.main(["video", str(d), "--seeds", str(R.EVAL_SEED_BASE), "--out", str(out), "--height", str(H),
                     "--width", str(W), "--no-progress"]) == 0
    assert [p.name for p in out.iterdir()] == ["rollout_001.mp4"]  # only the chosen seed
    ep = read_episode(d / "rollout_001.mcap")  # the reference: the recorded file itself
    codec, frames = _decode(out / "rollout_001.mp4")
    T = len(ep["timestep"])
    assert codec == "h264" and len(frames) == T + 10 and frames[0].shape == (H, W, 3)
    r = present.PresentRenderer(sim_cfg2, H, W)
    fl = F.EpisodeFilm(ep, r, sim_cfg2)
    for t in (5, int(np.argmax(ep["cycles"] >= 1)), T - 1):
        lines = F.overlay_lines(ep, t)
        assert lines[0] == "scripted"
        assert lines[1] == f"S_t {t}   cycles {int(ep['cycles'][t])}/2"
        right = fl.frame(t).astype(float)
        base = r.render_one(*(a[t] for a in fl.states))
        wrong = F.draw_overlay(base, [lines[0], f"S_t {t + 7}   cycles {int(ep['cycles'][t]) + 1}/2", lines[2]],
                               fl.outcome if t == T - 1 else None).astype(float)
        got = frames[t].astype(float)
        where = np.abs(right - wrong).sum(-1) > 0  # the pixels where the two texts differ
        assert where.sum() > 50
        err_right = np.abs(got[where] - right[where]).mean()
        err_wrong = np.abs(got[where] - wrong[where]).mean()
        assert err_right < 0.6 * err_wrong, (t, err_right, err_wrong)
    r.close()


def test_missing_or_corrupt_mcap_is_a_clear_error(recorded, tmp_path, capsys):
    d, _ = recorded
    bad = tmp_path / "bad"
    bad.mkdir()
    raw = (d / "rollout_000.mcap").read_bytes()
    (bad / "rollout_000.mcap").write_bytes(raw[: len(raw) // 2])
    assert cli.main(["video", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(bad / "rollout_000.mcap") in err and "corrupt" in err
    assert not (bad / "video" / "rollout_000.mp4").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["video", str(empty)]) == 2
    assert str(empty) in capsys.readouterr().err
    assert cli.main(["video", str(d), "--seeds", "12345"]) == 2
    assert "12345" in capsys.readouterr().err


def test_compose_frames_tiles_any_cameras_of_the_episode():
    """`cfgdp eval`'s MP4 frames: every camera the episode's features declare, in their order,
    each upscaled by the same factor and padded to the tallest; the simulator's head | wrist
    when an episode has no features."""
    from cfgdp_jax.data.features import CameraFeature, RobotFeatures
    from cfgdp_jax.evaluation.video import compose_frames

    T, rng = 3, np.random.default_rng(0)
    ims = {"high": rng.integers(0, 256, (T, 24, 32, 3), np.uint8), "left": rng.integers(0, 256, (T, 12, 16, 3), np.uint8),
           "right": rng.integers(0, 256, (T, 12, 16, 3), np.uint8)}
    feats = RobotFeatures(("a",), ("a",), tuple(CameraFeature(c, v.shape[1], v.shape[2]) for c, v in ims.items()), 30.0)
    ep = {**ims, "features": feats, "timestep": np.arange(T, dtype=np.int32), "qpos": np.zeros((T, 1), np.float32)}
    out = compose_frames(ep, scale=2)
    assert out.shape == (T, 48, 2 * (32 + 16 + 16), 3)
    # below the text band: each camera in its place, nearest-neighbour upscaled; padding black
    np.testing.assert_array_equal(out[1, 30:48, :64], np.repeat(np.repeat(ims["high"][1], 2, 0), 2, 1)[30:48])
    up = lambda a: np.repeat(np.repeat(a, 2, 0), 2, 1)  # noqa: E731
    np.testing.assert_array_equal(out[2, 16:24, 64:96], up(ims["left"][2])[16:24])
    np.testing.assert_array_equal(out[2, 16:24, 96:128], up(ims["right"][2])[16:24])
    assert not out[:, 24:, 64:].any()  # the shorter cameras padded below
    sim = {"head": ims["high"], "wrist": ims["high"][:, ::-1].copy(), "timestep": np.arange(T), "cycles": np.zeros(T)}
    assert compose_frames(sim, scale=1).shape == (T, 24, 64, 3)
    with pytest.raises(ValueError, match="camera 'left'"):
        compose_frames({**ep, "left": ims["left"][:2]})
