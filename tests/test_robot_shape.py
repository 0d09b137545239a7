"""Any robot's shape, end to end: a 5-joint arm with a gripper (6 values) and one camera, and a
14-joint bimanual robot with three cameras of two sizes, each recorded as a ROS 2 bag and as a
LeRobot dataset (test_import's writers), imported with `cfgdp import`, trained with `cfgdp train
--config tiny` for a few steps, served in process, and driven by the client: its chunks have the
robot's action size, `info` reports the features and the control rate of the import, and
observations of another shape are refused by name. The simulator's closed loop refuses them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cfgdp_client import PolicyClient, ServerError, blank_observation, camera_sizes
from cfgdp_jax import cli
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.data.features import RobotFeatures
from cfgdp_jax.evaluation.closed_loop import check_simulator_features
from cfgdp_jax.policies.api import load_run
from cfgdp_jax.serving.server import BackgroundServer, warm_up
from test_import import write_bag, write_lerobot

ARM = [f"arm_{j}" for j in range(5)] + ["gripper"]
BIMANUAL = [f"{side}_{j}" for side in ("left", "right") for j in range(7)]
ROBOTS = {  # name: (joints, bag cameras {c: (kind, h, w)}, LeRobot cameras {c: (h, w)}, mapping cameras)
    "arm6": (ARM, {"front": ("raw", 48, 60)}, {"front": (48, 60)}, {"front": None}),
    "bimanual14": (BIMANUAL, {"high": ("raw", 48, 60), "left_wrist": ("jpeg", 36, 48), "right_wrist": ("jpeg", 36, 48)},
                   {"high": (48, 60), "left_wrist": (36, 48), "right_wrist": (36, 48)},
                   # the wrist cameras stored smaller, with their own policy crop and input size
                   {"high": None, "left_wrist": {"height": 24, "width": 32, "crop": [20, 28], "input": [10, 14]},
                    "right_wrist": {"height": 24, "width": 32, "crop": [20, 28], "input": [10, 14]}}),
}
HZ = {"rosbag2": 10, "lerobot": 30}  # the LeRobot data are recorded and imported at 30 Hz
TINY = ["--config", "tiny", "image_height=32", "image_width=40", "crop_height=28", "crop_width=36",
        "encoder_channels=8", "encoder_dim=8", "encoder_pool=avgpool", "down_dims=16", "n_groups=4", "diffusion_step_embed_dim=8",
        "step_embed_dim=4", "horizon=8", "action_horizon=4", "batch_size=4", "num_steps=2", "checkpoint_every=2",
        "val_every=0", "log_every=1", "warmup_steps=1", "num_inference_steps=2"]


def _mapping(path, fmt, robot):
    joints, _, _, cams = ROBOTS[robot]
    src = "topic" if fmt == "rosbag2" else "feature"
    kind = dict((c, k) for c, (k, _, _) in ROBOTS[robot][1].items())
    topic = {c: (f"/cam/{c}/image_raw" if kind[c] == "raw" else f"/cam/{c}/compressed")
             if fmt == "rosbag2" else f"observation.images.{c}" for c in cams}
    raw = {"format": fmt, "control_hz": HZ[fmt],
           "cameras": {c: topic[c] if g is None else {src: topic[c], **g} for c, g in cams.items()},
           "joints": {"state": "/joint_states" if fmt == "rosbag2" else "observation.state",
                      "action": "/cmd" if fmt == "rosbag2" else "action", "names": joints,
                      "units": ["rad"] * (len(joints) - 1) + ["m" if robot == "arm6" else "rad"]},
           "split": {"val_fraction": 0.0, "seed": 0}}
    path.write_text(json.dumps(raw))
    return path


@pytest.fixture(scope="module", params=[(r, f) for r in ROBOTS for f in HZ], ids=lambda p: f"{p[0]}-{p[1]}")
def trained(request, tmp_path_factory):
    """(robot, format, data dir, run dir) after `cfgdp import` and `cfgdp train --config tiny`."""
    robot, fmt = request.param
    joints, bag_cams, lr_cams, _ = ROBOTS[robot]
    tmp = tmp_path_factory.mktemp(f"{robot}-{fmt}")
    src = tmp / "recording"
    if fmt == "rosbag2":
        for name, storage in (("run_a", "mcap"), ("run_b", "sqlite3")):
            write_bag(src / name, storage, joints=joints, cameras=bag_cams, duration_s=2.0)
    else:
        write_lerobot(src, joints=joints, cameras=lr_cams, lengths=(36, 30))
    data, run = tmp / "data", tmp / "run"
    assert cli.main(["import", "--input", str(src), "--mapping", str(_mapping(tmp / "m.json", fmt, robot)),
                     "--data", str(data), *TINY[:6]]) == 0
    assert cli.main(["train", "--data", str(data), "--run", str(run), "--policy", "cfgdp", "--no-progress", *TINY]) == 0
    return robot, fmt, data, run


def test_import_writes_the_robots_features(trained):
    robot, fmt, data, _ = trained
    joints, _, _, cams = ROBOTS[robot]
    declared = RobotFeatures.from_json(json.loads((data / "dataset.json").read_text())["features"])
    ds = load_dataset(data, verbose=False)
    assert ds.features == declared and declared.joint_names == tuple(joints) == declared.action_names
    assert declared.camera_names == tuple(cams) and declared.control_hz == HZ[fmt]
    assert ds.qpos.shape[1] == ds.action.shape[1] == len(joints)
    for c in declared.cameras:  # stored at the mapping's size (default: the preset's 32 x 40)
        assert ds.images[c.name].shape[1:] == (c.height, c.width, 3)
        assert (c.height, c.width) == ((24, 32) if "wrist" in c.name else (32, 40))
    assert declared.joint_units[-1] == ("m" if robot == "arm6" else "rad")


def test_served_run_acts_with_the_robots_action_size(trained):
    robot, fmt, data, run_dir = trained
    joints, _, _, cams = ROBOTS[robot]
    run = load_run(run_dir)
    assert run.features == load_dataset(data, verbose=False).features  # the checkpoint stores them
    assert sorted(k for k in run.params["obs"] if k not in ("step", "null", "token")) == sorted(cams)
    warm_up(run)  # compiled before it serves, as `cfgdp serve` does: the client's 5 s are for a reply, not a compile
    with BackgroundServer(run, log=lambda *a: None) as srv, PolicyClient(srv.url) as c:
        info = c.info()
        assert info["cameras"] == list(cams) and info["joint_names"] == joints
        assert info["action_dim"] == info["qpos_dim"] == len(joints)
        assert info["control_hz"] == HZ[fmt] and info["control_hz_source"] == "data"
        assert RobotFeatures.from_json(info["features"]) == run.features
        c.reset(0, allow_jump=True)
        obs = blank_observation(info, rng=np.random.default_rng(0))
        for t in range(3):
            a = c.act({**obs, "timestep": t})
            assert a.shape == (4, len(joints)) and a.dtype == np.float32 and np.isfinite(a).all()
        print(f"{robot} {fmt}: client act -> {a.shape}, cameras {camera_sizes(info)}")
        # a frame of the simulator's shape is refused: by the client, then by the server
        first = next(iter(cams))
        wrong = {**{k: v for k, v in obs.items() if k != first}, "head": obs[first]}
        with pytest.raises(ValueError, match=f"missing key {first}"):
            c.act(wrong)
        with pytest.raises(ValueError, match="obs.qpos: shape"):
            c.act({**obs, "qpos": np.zeros(7, np.float32)})
        h, w = camera_sizes(info)[first]
        c._info = None  # skip the client's own check: the server's
        with pytest.raises(ServerError, match=f"obs.{first}: image is {h + 1}x{w}x3"):
            c.act({**obs, first: np.zeros((h + 1, w, 3), np.uint8)})
        with pytest.raises(ServerError, match="missing key"):
            c.act(wrong)
    with pytest.raises(ConfigError, match="the closed loop in the simulator needs the simulator's features"):
        check_simulator_features(run)


def test_cfgdp_eval_refuses_another_robots_run(trained, capsys):
    robot, _, _, run_dir = trained
    assert cli.main(["eval", "--run", str(run_dir), "--episodes", "1", "--out", str(run_dir / "eval")]) == 2
    err = capsys.readouterr().err
    assert "trained on another robot's data" in err and "cameras" in err
    assert not (run_dir / "eval").exists()


# -- the features themselves: JSON, validation, data from before them ------------------------------

def test_features_round_trip_and_bad_fields_are_named():
    from cfgdp_jax.data.features import CameraFeature, FeaturesError

    f = RobotFeatures(tuple(ARM), tuple(ARM), (CameraFeature("front", 48, 64, (44, 60), (22, 30)),), 30.0,
                      ("rad",) * 5 + ("m",))
    assert RobotFeatures.from_json(json.loads(json.dumps(f.to_json()))) == f.validate()
    assert f.action_units == f.joint_units and f.qpos_dim == f.action_dim == 6
    d = f.to_json()
    for bad, words in (({**d, "observation.images.front": {**d["observation.images.front"], "shape": [0, 64, 3]}},
                        "observation.images.front.shape: height=0"),
                       ({**d, "observation.images.front": {**d["observation.images.front"], "policy_crop": [50, 60]}},
                        "observation.images.front.policy_crop"),
                       ({**d, "observation.images.front": {**d["observation.images.front"], "policy_input": [20, 30]}},
                        "policy_input"),
                       ({**d, "observation.images.qpos": d["observation.images.front"]}, "reserved"),
                       ({k: v for k, v in d.items() if not k.startswith("observation.images.")}, "at least one camera"),
                       ({**d, "action": {**d["action"], "names": ARM[:3] * 2}}, "action.names: lists a joint twice"),
                       ({**d, "fps": 0}, "fps"), ({**d, "colour": 1}, "unknown key")):
        with pytest.raises(FeaturesError, match=words) as e:
            RobotFeatures.from_json(bad, where="data/x/dataset.json")
        assert str(e.value).startswith("data/x/dataset.json: ")


def test_files_and_summaries_from_before_the_features_read_as_the_simulators(tmp_path, monkeypatch):
    from cfgdp_jax.data import mcap_io
    from cfgdp_jax.data.dataset import data_fingerprint
    from cfgdp_jax.data.features import config_features, simulator_features
    from cfgdp_jax.data.synthetic import synthetic_episodes
    from cfgdp_jax.config import get_config

    add = mcap_io.Writer.add_metadata  # an old writer: no features in the cfgdp record
    monkeypatch.setattr(mcap_io.Writer, "add_metadata", lambda self, name, data: add(
        self, name, {k: v for k, v in data.items() if k != "features"}))
    for i, ep in enumerate(synthetic_episodes(2, 12, 16, 20)):
        mcap_io.write_episode(tmp_path / f"episode_{i:04d}.mcap", ep)
    monkeypatch.undo()
    assert "features" not in mcap_io.read_metadata(tmp_path / "episode_0000.mcap")["cfgdp"]
    ds = load_dataset(tmp_path, verbose=False, cache=False)
    assert ds.features == simulator_features(16, 20) and ds.camera_names == ("head", "wrist")
    cfg = get_config("tiny", ["sim.image_height=16", "sim.image_width=20", "crop_height=12", "crop_width=16"])
    summary = {"config": {"sim": {"image_height": 16, "image_width": 20, "control_hz": 10}}, "num_episodes": 2}
    (tmp_path / "dataset.json").write_text(json.dumps(summary))
    before = data_fingerprint(tmp_path)["sha256"]
    (tmp_path / "dataset.json").write_text(json.dumps({**summary, "features": config_features(cfg).to_json()}))
    assert data_fingerprint(tmp_path)["sha256"] == before  # the features it read as: the same data
    other = RobotFeatures.from_json({**config_features(cfg).to_json(), "fps": 30})
    (tmp_path / "dataset.json").write_text(json.dumps({**summary, "features": other.to_json()}))
    assert data_fingerprint(tmp_path)["sha256"] != before
    with pytest.raises(Exception, match="dataset.json: its features differ from the episode files'.*control_hz"):
        load_dataset(tmp_path, verbose=False, cache=False)


def test_a_mapping_with_any_cameras_and_joints_gives_their_features(tmp_path):
    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.importers.mapping import load_mapping

    m = load_mapping(_mapping(tmp_path / "m.json", "rosbag2", "bimanual14"))
    f = m.features(get_config("tiny", TINY[2:6]))
    assert f.camera_names == ("high", "left_wrist", "right_wrist") and f.qpos_dim == 14
    assert [(c.height, c.width, c.crop, c.input) for c in f.cameras] == [
        (32, 40, None, None), (24, 32, (20, 28), (10, 14)), (24, 32, (20, 28), (10, 14))]
