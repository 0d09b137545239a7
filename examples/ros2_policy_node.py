"""A ROS 2 node that drives a robot with a policy served by `cfgdp serve` (docs/serving.md).

    pip install ./clients/python             # cfgdp_client: numpy, msgpack, websockets
    python3 examples/ros2_policy_node.py --ros-args -p url:=ws://gpu-box:8765 \\
        -p mapping:=robot.toml -p command_topic:=/arm_controller/joint_command

It subscribes to the topics of the import mapping file (docs/data.md: [cameras], any number
and names, which must be the served run's; [joints] state, in the recording's joint names,
any number), and at the served run's control rate
(info["control_hz"], the training data's) sends the latest frames to the server and publishes
the targets (sensor_msgs/JointState with the mapping's action names, its joint names by default)
on command_topic (the mapping's joints.action by default). On a server error, a timeout or a lost connection it holds
the robot where it is (publishes the measured position) and calls the policy no more until the
episode is started again (PolicyLoop.start_episode; here: the node restarted).

Two parts: PolicyLoop (below), the plain logic with no ROS import (tested by
tests/test_ros2_node.py with messages faked), and main(), the thin rclpy shell, which the
repository's tests do not run (no ROS 2 on the development machines): marked below.
"""

from __future__ import annotations

import json
import logging
from typing import Any, Dict, Optional, Sequence

import numpy as np

from cfgdp_client import ChunkRunner, PolicyClient, preprocess_image
from cfgdp_client.features import robot_features

RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")

_log = logging.getLogger("cfgdp_policy_node")


def load_mapping(path: str) -> dict:
    """The import mapping file (TOML or JSON, docs/data.md): the topics and joint names."""
    with open(path, "rb") as f:
        raw = f.read()
    if path.endswith(".json"):
        m = json.loads(raw)
    else:
        try:
            import tomllib  # Python >= 3.11
        except ImportError:  # ROS 2 Humble: Python 3.10
            import tomli as tomllib  # type: ignore[no-redef]
        m = tomllib.loads(raw.decode())
    for key in ("cameras", "joints"):
        if not isinstance(m.get(key), dict):
            raise ValueError(f"{path}: [{key}] missing")
    cams = {}
    for name, v in m["cameras"].items():  # cam = "topic", or a table with its topic and sizes
        topic = v.get("topic") if isinstance(v, dict) else v
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"{path}: cameras.{name}: needs a topic")
        cams[name] = topic
    if not cams:
        raise ValueError(f"{path}: [cameras] must name at least one camera and its topic")
    m["cameras"] = cams
    names = m["joints"].get("names")
    if not isinstance(names, list) or not names or not isinstance(m["joints"].get("state"), str):
        raise ValueError(f"{path}: [joints] needs state and names (the joints in the policy's order)")
    acts = m["joints"].get("action_names", names)
    if not isinstance(acts, list) or not acts:
        raise ValueError(f"{path}: joints.action_names must be a list of joint names")
    m["joints"]["action_names"] = list(acts)
    return m


def image_from_msg(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, mono8) or CompressedImage (JPEG / PNG) -> uint8 RGB
    [h, w, 3], as `cfgdp import` decodes them."""
    if hasattr(msg, "format"):  # CompressedImage
        import cv2

        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot decode a {msg.format!r} image")
        return np.ascontiguousarray(img[..., ::-1])
    enc = str(msg.encoding).lower()
    if enc not in RAW_ENCODINGS:
        raise ValueError(f"image encoding {msg.encoding!r}: one of {', '.join(RAW_ENCODINGS)} expected")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    ch = 1 if enc == "mono8" else 3
    data = np.frombuffer(bytes(msg.data), np.uint8)
    img = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if enc == "mono8":
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img[..., ::-1] if enc == "bgr8" else img)


def joints_from_msg(msg, names: Sequence[str]) -> np.ndarray:
    """float32 [len(names)]: a JointState's positions of `names` (the mapping's), in that order."""
    pos = {n: i for i, n in enumerate(msg.name)}
    missing = [n for n in names if n not in pos]
    if missing:
        raise ValueError(f"joint state has no joint {', '.join(missing)}")
    return np.array([msg.position[pos[n]] for n in names], np.float32)


class PolicyLoop:
    """One robot, one episode at a time. step(latest) with the newest message of each topic
    ({camera: Image, ..., "joint_state": JointState}) -> the command [A] for this control step
    (targets in the order of `action_names`), or None while a topic has sent nothing yet. The
    cameras, joints and actions must be the served run's (`info`), checked at the start. On an
    error it holds: returns the measured position of the action joints, sets `error`, and
    calls the policy no more until start_episode()."""

    def __init__(self, client, joint_names: Sequence[str], prefetch: int = 0,
                 cameras: Optional[Sequence[str]] = None, action_names: Optional[Sequence[str]] = None):
        self.client = client
        self.info = client.info()
        feats = robot_features(self.info)
        self.joint_names = list(joint_names)
        self.action_names = list(action_names or joint_names)
        self.cameras = list(cameras or feats["cameras"])
        if sorted(self.cameras) != sorted(feats["cameras"]):
            raise ValueError(f"the mapping's cameras {self.cameras} are not the served run's {list(feats['cameras'])}")
        for what, ours, served in (("joints", self.joint_names, feats["joint_names"]),
                                   ("actions", self.action_names, feats["action_names"])):
            if len(ours) != len(served):
                raise ValueError(f"the mapping names {len(ours)} {what}, the served run takes {len(served)} "
                                 f"({', '.join(served)})")
        self.runner = ChunkRunner(client, prefetch=prefetch)
        self.t = 0
        self.running = False
        self.error: Optional[str] = None

    def start_episode(self, seed: int = 0, allow_jump: bool = False) -> None:
        self.client.reset(seed, allow_jump=allow_jump)
        self.runner.reset_state()
        self.t, self.running, self.error = 0, True, None

    def observation(self, latest: Dict[str, Any]) -> Optional[dict]:
        if any(latest.get(k) is None for k in (*self.cameras, "joint_state")):
            return None
        obs = {cam: preprocess_image(image_from_msg(latest[cam]), self.info, camera=cam) for cam in self.cameras}
        obs["qpos"] = joints_from_msg(latest["joint_state"], self.joint_names)
        obs["timestep"] = self.t
        return obs

    def hold(self, latest: Dict[str, Any]) -> Optional[np.ndarray]:
        """The measured position of the action joints (None if the state does not have them all)."""
        try:
            return joints_from_msg(latest["joint_state"], self.action_names)
        except ValueError:
            return None

    def step(self, latest: Dict[str, Any]) -> Optional[np.ndarray]:
        obs = self.observation(latest)
        if obs is None:
            return None
        if not self.running:
            return self.hold(latest)
        try:
            command = np.asarray(self.runner.step(obs), np.float32)
        except Exception as e:  # ServerError, TimeoutError, a lost connection: hold, whatever it is
            self.running = False
            self.error = f"{type(e).__name__}: {e}"
            _log.error(f"policy stopped, holding position: {self.error}")
            return self.hold(latest)
        self.t += 1
        return command


# ------------------------------------------------------------------------------------------------
# The rclpy shell. NOT RUN by the repository's tests (no ROS 2 there); keep the logic above.
# ------------------------------------------------------------------------------------------------


def main(argv=None) -> None:  # pragma: no cover
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage, Image, JointState

    class PolicyNode(Node):
        def __init__(self):
            super().__init__("cfgdp_policy")
            p = {n: self.declare_parameter(n, d).value for n, d in (
                ("url", "ws://127.0.0.1:8765"), ("token", ""), ("mapping", "robot.toml"), ("command_topic", ""),
                ("timeout", 2.0), ("prefetch", 2), ("seed", 0), ("allow_jump", False))}
            mapping = load_mapping(p["mapping"])
            self.client = PolicyClient(p["url"], token=p["token"] or None, timeout=p["timeout"])
            self.loop = PolicyLoop(self.client, mapping["joints"]["names"], prefetch=p["prefetch"],
                                   cameras=list(mapping["cameras"]), action_names=mapping["joints"]["action_names"])
            self.names = self.loop.action_names
            self.latest: Dict[str, Any] = {}
            for cam, topic in mapping["cameras"].items():
                typ = CompressedImage if topic.rstrip("/").endswith("compressed") else Image
                self.create_subscription(typ, topic, lambda m, c=cam: self.latest.__setitem__(c, m), 1)
            self.create_subscription(JointState, mapping["joints"]["state"],
                                     lambda m: self.latest.__setitem__("joint_state", m), 1)
            out = p["command_topic"] or mapping["joints"]["action"]
            if out == "next_state":
                raise SystemExit("the mapping has no command topic (action = next_state): set command_topic")
            self.pub = self.create_publisher(JointState, out, 1)
            self.loop.start_episode(p["seed"], allow_jump=p["allow_jump"])
            self.create_timer(1.0 / float(self.loop.info["control_hz"]), self.tick)

        def tick(self):
            command = self.loop.step(self.latest)
            if command is None:
                return
            msg = JointState()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.name = self.names
            msg.position = [float(x) for x in command]
            self.pub.publish(msg)

    rclpy.init(args=argv)
    node = PolicyNode()
    try:
        rclpy.spin(node)
    finally:
        node.client.close()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
