"""ROS 2 bags (rosbag2: MCAP or sqlite3 storage, CDR) -> episode dicts, read with `rosbags`
(pure Python; no ROS install).

    bags = find_bags("recordings/")               # every directory holding a metadata.yaml
    for key, ep_or_error in read_bag(bag, mapping, (64, 64)): ...

Message types understood (topic -> part of the episode, by the mapping file):
    cameras   sensor_msgs/msg/Image (rgb8, bgr8, mono8), sensor_msgs/msg/CompressedImage
              (JPEG / PNG)
    state     sensor_msgs/msg/JointState (position by name; velocity when filled)
    action    sensor_msgs/msg/JointState, trajectory_msgs/msg/JointTrajectory (first point),
              std_msgs/msg/Float64MultiArray or Float32MultiArray (values in joints.names order)
Time of a message: its header.stamp (mapping `time = "header"`; types without a header, and
a zero stamp, fall back to the bag's receive time) or the receive time (`time = "log"`).
A bag written by `cfgdp export --format rosbag2` carries the episode's metadata in the bag's
custom_data (`cfgdp.episode`); its seed and split are kept.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from cfgdp_jax.data.importers.mapping import NEXT_STATE, Mapping
from cfgdp_jax.data.importers.resample import (ImportFailure, Stream, build_episode,
                                               check_times, crop, windows)
from cfgdp_jax.data.mcap_io import decode_image

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
ARRAYS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")
CUSTOM_META_KEY = "cfgdp.episode"


def find_bags(root: str | Path) -> list[Path]:
    """`root` itself if it is a bag (holds metadata.yaml), else its bag subdirectories, sorted."""
    root = Path(root)
    if (root / "metadata.yaml").is_file():
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / "metadata.yaml").is_file())


def _stamp(msg, log_ns: int, use_header: bool) -> int:
    if use_header and hasattr(msg, "header"):
        s = msg.header.stamp
        ns = int(s.sec) * 1_000_000_000 + int(s.nanosec)
        if ns:
            return ns
    return int(log_ns)


def _image(msg, msgtype: str, where: str, topic: str, i: int) -> np.ndarray:
    """One message -> uint8 RGB [h, w, 3]."""
    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        if "jpeg" not in fmt and "jpg" not in fmt and "png" not in fmt:
            raise ImportFailure(f"{where}: topic {topic}: message {i}: unknown image format "
                                f"{msg.format!r} (JPEG or PNG are understood)")
        img = decode_image(bytes(msg.data))
        if img is None:
            raise ImportFailure(f"{where}: topic {topic}: message {i}: OpenCV cannot decode the "
                                f"{msg.format!r} image")
        return img
    enc = str(msg.encoding).lower()
    if enc not in RAW_ENCODINGS:
        raise ImportFailure(f"{where}: topic {topic}: message {i}: unknown image encoding "
                            f"{msg.encoding!r} (understood: {', '.join(RAW_ENCODINGS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    ch = 1 if enc == "mono8" else 3
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * ch or data.size < h * step:
        raise ImportFailure(f"{where}: topic {topic}: message {i}: {data.size} bytes for a "
                            f"{w}x{h} {enc} image with step {step}")
    img = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if enc == "mono8":
        return np.repeat(img, 3, axis=2)
    return img[..., ::-1].copy() if enc == "bgr8" else img.copy()


def _by_name(names, values, wanted: tuple, where: str, topic: str, i: int, what: str) -> list:
    names = list(names)
    values = np.asarray(values, dtype=np.float64)
    if len(values) != len(names):
        raise ImportFailure(f"{where}: topic {topic}: message {i} has {len(names)} names but "
                            f"{len(values)} {what} values")
    pos = {n: k for k, n in enumerate(names)}
    missing = [n for n in wanted if n not in pos]
    if missing:
        raise ImportFailure(f"{where}: topic {topic}: message {i} has no joint "
                            f"{', '.join(repr(n) for n in missing)} of the mapping's joints.names"
                            f" (it has {', '.join(names) or 'none'})")
    return [values[pos[n]] for n in wanted]


def _joint_rows(msgs, msgtype: str, wanted: tuple, where: str, topic: str, velocity: bool):
    """(positions [n, 7] float64, velocities [n, 7] or None) of JointState-like messages."""
    pos, vel, has_vel = [], [], velocity
    for i, m in enumerate(msgs):
        if msgtype == JOINT_STATE:
            pos.append(_by_name(m.name, m.position, wanted, where, topic, i, "position"))
            if has_vel and len(m.velocity) == len(m.name) and len(m.name):
                vel.append(_by_name(m.name, m.velocity, wanted, where, topic, i, "velocity"))
            else:
                has_vel = False
        elif msgtype == TRAJECTORY:
            if not len(m.points):
                raise ImportFailure(f"{where}: topic {topic}: message {i} has no trajectory point")
            pos.append(_by_name(m.joint_names, m.points[0].positions, wanted, where, topic, i,
                                "position"))
        elif msgtype in ARRAYS:
            d = np.asarray(m.data, dtype=np.float64)
            if d.size != len(wanted):
                raise ImportFailure(f"{where}: topic {topic}: message {i} has {d.size} values, "
                                    f"expected {len(wanted)} (one per joints.names entry)")
            pos.append(d.tolist())
        else:
            raise ImportFailure(f"{where}: topic {topic}: type {msgtype} is not a joint state "
                                f"or command ({JOINT_STATE}, {TRAJECTORY}, {', '.join(ARRAYS)})")
    return np.asarray(pos, dtype=np.float64), (np.asarray(vel) if has_vel and vel else None)


def _read_topics(bag: Path, topics: set[str], where: str):
    """{topic: (msgtype, [log ns], [message])}, {} custom_data; ImportFailure on a bad bag."""
    from rosbags.highlevel import AnyReader

    out: dict[str, tuple[str, list, list]] = {}
    try:
        with AnyReader([bag]) as reader:
            have = {c.topic: c.msgtype for c in reader.connections}
            missing = sorted(t for t in topics if t not in have)
            if missing:
                raise ImportFailure(f"{where}: no topic {', '.join(missing)} in the bag (it has "
                                    f"{', '.join(sorted(have)) or 'none'})")
            conns = [c for c in reader.connections if c.topic in topics]
            for t in topics:
                out[t] = (have[t], [], [])
            for conn, ns, raw in reader.messages(connections=conns):
                msgtype, times, msgs = out[conn.topic]
                times.append(ns)
                msgs.append(reader.deserialize(raw, conn.msgtype))
            storage = getattr(reader.readers[0], "storage", None)
            custom = dict(getattr(getattr(storage, "metadata", None), "custom", None) or {})
    except ImportFailure:
        raise
    except Exception as e:  # rosbags raises many types for missing / corrupt / truncated bags
        raise ImportFailure(f"{where}: not a readable rosbag2 ({type(e).__name__}: {e})") from None
    return out, custom


def read_bag(bag: str | Path, mapping: Mapping, features
             ) -> Iterator[tuple[str, dict | ImportFailure]]:
    """Yield (key, episode dict or ImportFailure) for each segment of `bag` (key: the bag's name,
    plus `#k` for segment k when the mapping splits bags). A bag-wide failure yields one
    (name, ImportFailure)."""
    bag = Path(bag)
    where = str(bag)
    topics = {*mapping.cameras.values(), mapping.state}
    if mapping.action != NEXT_STATE:
        topics.add(mapping.action)
    if mapping.segment_topic:
        topics.add(mapping.segment_topic)
    try:
        streams, custom = _make_streams(bag, mapping, topics, where)
    except ImportFailure as e:
        yield bag.name, e
        return
    cams, state, action, marks = streams
    origin = {}
    if CUSTOM_META_KEY in custom:
        try:
            origin = json.loads(custom[CUSTOM_META_KEY])
        except ValueError:
            origin = {}
    gap = None if mapping.gap_s is None else int(mapping.gap_s * 1e9)
    wins = windows(state.times, gap, marks)
    for k, (a, b) in enumerate(wins):
        key = bag.name if len(wins) == 1 else f"{bag.name}#{k}"
        w = where if len(wins) == 1 else f"{where} (segment {k})"
        try:
            whole = [*cams.values(), state] + ([action] if action is not None else [])
            cut = [crop(s, a, b) for s in whole]
            empty = [s.name for s, c in zip(whole, cut) if c is None]
            if empty:
                raise ImportFailure(f"{w}: topic {', '.join(empty)}: no messages in this segment")
            cam_s = dict(zip(cams, cut[:len(cams)]))
            meta = {"source_file": bag.name, "segment": k}
            if origin:
                meta["origin"] = origin
            yield key, build_episode(cam_s, cut[len(cams)], cut[-1] if action is not None else None,
                                     mapping.period_ns, features, meta, w)
        except ImportFailure as e:
            yield key, e


def _make_streams(bag: Path, mapping: Mapping, topics: set[str], where: str):
    data, custom = _read_topics(bag, topics, where)
    header = mapping.time == "header"

    def times_of(topic: str) -> np.ndarray:
        _, logs, msgs = data[topic]
        return check_times([_stamp(m, ns, header) for m, ns in zip(msgs, logs)], where, topic)

    cams = {}
    for cam, topic in mapping.cameras.items():
        msgtype, _, msgs = data[topic]
        if msgtype not in (IMAGE, COMPRESSED):
            raise ImportFailure(f"{where}: topic {topic} (camera {cam}) has type {msgtype}, "
                                f"expected {IMAGE} or {COMPRESSED}")
        cams[cam] = Stream(topic, times_of(topic),
                           lambda idx, msgs=msgs, t=msgtype, topic=topic:
                           [_image(msgs[i], t, where, topic, int(i)) for i in idx])
    msgtype, _, msgs = data[mapping.state]
    if msgtype != JOINT_STATE:
        raise ImportFailure(f"{where}: topic {mapping.state} (joint state) has type {msgtype}, "
                            f"expected {JOINT_STATE}")
    pos, vel = _joint_rows(msgs, msgtype, mapping.joint_names, where, mapping.state, True)
    state = Stream(mapping.state, times_of(mapping.state),
                   lambda idx: (pos[idx], None if vel is None else vel[idx]))
    action = None
    if mapping.action != NEXT_STATE:
        msgtype, _, msgs = data[mapping.action]
        apos, _ = _joint_rows(msgs, msgtype, mapping.action_names or mapping.joint_names, where,
                              mapping.action, False)
        action = Stream(mapping.action, times_of(mapping.action), lambda idx: apos[idx])
    marks = times_of(mapping.segment_topic) if mapping.segment_topic else None
    return (cams, state, action, marks), custom
