"""examples/ros2_policy_node.py without ROS 2: its PolicyLoop on faked messages (images in the
three raw encodings and a CompressedImage, a JointState with other joints and another order), a fake client
whose chunks encode their S_t, holding position on an error or a timeout, and another robot's
shape (one camera of its own size, 5 joints and a gripper)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from cfgdp_client import ServerError
from cfgdp_client.images import resize

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["j1", "j2", "j3", "j4", "j5", "j6", "grip"]  # the mapping's names, in the project's order


@pytest.fixture(scope="module")
def node():
    spec = importlib.util.spec_from_file_location("ros2_policy_node", ROOT / "examples" / "ros2_policy_node.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert "rclpy" not in sys.modules  # the module itself imports no ROS
    return mod


class Client:
    """info of a 32x40 run, T_a = 4; chunk i of an act at S_t is qpos + (S_t + i) / 100; records
    what it was sent. fail: raise this at the n-th act."""

    def __init__(self, fail=None, at=None):
        self.sent, self.fail, self.at, self.acts = [], fail, at, 0

    def info(self):
        return {"image_height": 32, "image_width": 40, "action_horizon": 4, "control_hz": 10.0,
                "image_preprocessing": {"size": [32, 40], "resize": "area_or_linear"},
                "cameras": ["head", "wrist"], "joint_names": NAMES, "action_dim": 7}

    def reset(self, seed, allow_jump=False):
        self.sent.append(("reset", seed, allow_jump))

    def observe_async(self, obs):
        self.sent.append(("observe", obs))

    def act_async(self, obs):
        self.acts += 1
        if self.fail is not None and self.acts == self.at:
            raise self.fail
        self.sent.append(("act", obs))
        t = obs["timestep"]
        chunk = obs["qpos"][None] + (t + np.arange(4, dtype=np.float32))[:, None] / 100
        return SimpleNamespace(timestep=t, done=lambda: True, result=lambda: chunk)


def image_msg(rgb, encoding):
    h, w = rgb.shape[:2]
    if encoding == "compressed":
        ok, buf = cv2.imencode(".png", rgb[..., ::-1])  # lossless, so the decode is checkable
        return SimpleNamespace(format="png", data=buf.tobytes())
    data = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., :1]}[encoding]
    step = w * data.shape[2] + 8  # rows padded, as drivers may
    padded = np.zeros((h, step), np.uint8)
    padded[:, :w * data.shape[2]] = data.reshape(h, -1)
    return SimpleNamespace(encoding=encoding, height=h, width=w, step=step, data=padded.tobytes())


def joint_msg(q):
    order = [6, "extra", 0, 5, 1, 4, 2, 3]  # another order, and a joint the policy does not drive
    names = [NAMES[i] if i != "extra" else "torso" for i in order]
    pos = [float(q[i]) if i != "extra" else 9.0 for i in order]
    return SimpleNamespace(name=names, position=pos)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "compressed"])
def test_policy_loop_sends_the_served_frames_and_publishes_the_chunk(node, encoding):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (60, 80, 3), np.uint8)
    if encoding == "mono8":
        rgb[..., 1] = rgb[..., 2] = rgb[..., 0]
    q = np.linspace(-0.3, 0.3, 7).astype(np.float32)
    c = Client()
    loop = node.PolicyLoop(c, NAMES)
    latest = {"head": image_msg(rgb, encoding), "wrist": None, "joint_state": joint_msg(q)}
    assert loop.step(latest) is None  # a topic not heard from yet: nothing to publish
    latest["wrist"] = image_msg(rgb[::-1].copy(), encoding)
    loop.start_episode(seed=3)
    cmds = [loop.step(latest) for _ in range(10)]
    assert c.sent[0] == ("reset", 3, False)
    for t, cmd in enumerate(cmds):  # the chunk's action for each step's S_t
        np.testing.assert_allclose(cmd, q + t / 100, atol=1e-6)
    kinds = [k for k, *_ in c.sent[1:]]
    assert kinds == ["act", "observe", "observe", "observe"] * 2 + ["act", "observe"]
    obs = c.sent[1][1]
    np.testing.assert_array_equal(obs["head"], resize(rgb, 32, 40))  # RGB at the served size
    np.testing.assert_array_equal(obs["wrist"], resize(rgb[::-1].copy(), 32, 40))
    np.testing.assert_array_equal(obs["qpos"], q)  # the mapping's joints, in its order
    assert [o[1]["timestep"] for o in c.sent[1:]] == list(range(10))


@pytest.mark.parametrize("error", [ServerError("first_action_jump", "joint elbow"),
                                   TimeoutError("no reply to act within 2 s"), ConnectionError("lost")])
def test_policy_loop_holds_position_on_an_error_and_stops_calling(node, error):
    q = np.full(7, 0.1, np.float32)
    rgb = np.zeros((32, 40, 3), np.uint8)
    latest = {"head": image_msg(rgb, "rgb8"), "wrist": image_msg(rgb, "rgb8"), "joint_state": joint_msg(q)}
    c = Client(fail=error, at=2)
    loop = node.PolicyLoop(c, NAMES)
    loop.start_episode(0, allow_jump=True)
    cmds = [loop.step(latest) for _ in range(4)]  # the second chunk's act fails at step 4
    assert loop.running
    held = loop.step(latest)
    np.testing.assert_array_equal(held, q)  # holds the measured position
    assert not loop.running and type(error).__name__ in loop.error
    acts = c.acts
    for _ in range(5):
        np.testing.assert_array_equal(loop.step(latest), q)
    assert c.acts == acts  # no more policy calls until the episode is started again
    loop.start_episode(1)
    assert loop.running and loop.step(latest) is not None and c.acts == acts + 1
    assert len(cmds) == 4


def test_load_mapping_reads_the_import_mapping(node, tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text('format = "rosbag2"\ncontrol_hz = 10\n[cameras]\nhead = "/h"\nwrist = "/w/compressed"\n'
                 '[joints]\nstate = "/joint_states"\naction = "/cmd"\nnames = ' + repr(NAMES).replace("'", '"') + "\n")
    m = node.load_mapping(str(p))
    assert m["cameras"]["wrist"] == "/w/compressed" and m["joints"]["names"] == NAMES
    p.write_text('[cameras]\nhead = 3\n[joints]\nstate = "/j"\nnames = ["a"]\n')
    with pytest.raises(ValueError, match="cameras.head"):
        node.load_mapping(str(p))
    p.write_text('[cameras]\nhead = "/h"\n[joints]\nnames = ["a"]\n')
    with pytest.raises(ValueError, match="joints"):
        node.load_mapping(str(p))


class OtherRobot(Client):
    """A served run of a 5-joint arm with a gripper and one camera `front` stored at 24 x 32,
    as `cfgdp serve`'s info reports it (features, cameras_info)."""

    def info(self):
        return {"image_height": 64, "image_width": 64, "action_horizon": 4, "control_hz": 30.0,
                "cameras": ["front"], "joint_names": ARM, "action_dim": 6, "action_names": ARM,
                "features": {"observation.images.front": {"shape": [24, 32, 3]}},
                "cameras_info": {"front": {"size": [24, 32], "resize": "area_or_linear"}}}


ARM = ["a1", "a2", "a3", "a4", "a5", "gripper"]


def test_policy_loop_takes_another_robots_cameras_and_joints(node, tmp_path):
    p = tmp_path / "arm.toml"
    p.write_text('format = "rosbag2"\ncontrol_hz = 30\n[cameras.front]\ntopic = "/front/image_raw"\n'
                 'height = 24\nwidth = 32\n[joints]\nstate = "/joint_states"\naction = "/cmd"\nnames = '
                 + repr(ARM).replace("'", '"') + "\n")
    m = node.load_mapping(str(p))
    assert m["cameras"] == {"front": "/front/image_raw"} and m["joints"]["action_names"] == ARM
    loop = node.PolicyLoop(OtherRobot(), m["joints"]["names"], cameras=list(m["cameras"]))
    q = np.linspace(-0.2, 0.2, 6).astype(np.float32)
    js = SimpleNamespace(name=["torso", *ARM[::-1]], position=[9.0, *q[::-1].tolist()])
    rgb = np.random.default_rng(1).integers(0, 256, (48, 64, 3), np.uint8)
    latest = {"front": image_msg(rgb, "rgb8"), "joint_state": js}
    np.testing.assert_array_equal(loop.step(latest), q)  # before the episode: holds, 6 values
    loop.start_episode(0)
    cmd = loop.step(latest)
    assert cmd.shape == (6,)
    obs = loop.client.sent[1][1]
    assert set(obs) == {"front", "qpos", "timestep"} and obs["front"].shape == (24, 32, 3)
    np.testing.assert_array_equal(obs["front"], resize(rgb, 24, 32))
    # the mapping must be the served robot's: other cameras, another joint count
    with pytest.raises(ValueError, match="cameras"):
        node.PolicyLoop(OtherRobot(), ARM, cameras=["head", "wrist"])
    with pytest.raises(ValueError, match="5 joints"):
        node.PolicyLoop(OtherRobot(), ARM[:5], cameras=["front"])
