"""The mapping file of `cfgdp import`: which stream of a recording is which part of an episode.

A TOML (or JSON) file; the complete example and every key are in docs/data.md ("Bringing your
own robot's data"):

    format = "rosbag2"            # or "lerobot"
    control_hz = 10               # rows of the imported episodes per second (S_t counts them)
    time = "header"               # rosbag2: "header" (header.stamp) or "log" (bag receive time)
    [cameras]                     # the project's camera -> topic (rosbag2) / feature (lerobot)
    head = "/camera/head/image"
    wrist = "/camera/wrist/image/compressed"
    [joints]
    state = "/joint_states"       # sensor_msgs/msg/JointState, or a feature (observation.state)
    action = "/arm/command"       # a JointState / Float64MultiArray topic, a feature, or
                                  # "next_state" (the next row's joint state) when none was recorded
    names = ["j1", ..., "gripper"]  # the source's names, in the project's joint order
    [segments]                    # optional, rosbag2: several episodes in one bag
    gap_s = 0.5                   # a new episode where the joint states pause longer than this
    topic = "/episode_start"      # a new episode at each message on this topic
    [split]                       # optional
    val_fraction = 0.2
    seed = 0

Errors name the mapping file and the key (MappingError, an EpisodeError: exit code 2).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.fileio import to_jsonable
from cfgdp_jax.sim.spec import CAMERA_NAMES, JOINT_NAMES, NUM_JOINTS

FORMATS = ("rosbag2", "lerobot")
NEXT_STATE = "next_state"
TIME_SOURCES = ("header", "log")
_TOP_KEYS = {"format", "control_hz", "time", "cameras", "joints", "segments", "split", "meta"}


class MappingError(EpisodeError):
    """A mapping file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Mapping:
    format: str
    cameras: dict  # project camera name -> topic / feature
    state: str
    action: str  # topic / feature, or NEXT_STATE
    joint_names: tuple  # the source's joint names, in the project's JOINT_NAMES order
    control_hz: float = 10.0
    time: str = "header"
    gap_s: float | None = None
    segment_topic: str | None = None
    val_fraction: float = 0.2
    split_seed: int = 0
    meta: dict = field(default_factory=dict)  # extra keys for every episode's metadata
    path: str = ""

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.control_hz))

    def to_dict(self) -> dict:
        """The mapping as recorded in dataset.json (the file's own layout)."""
        d: dict[str, Any] = {"format": self.format, "control_hz": self.control_hz,
                             "time": self.time, "cameras": dict(self.cameras),
                             "joints": {"state": self.state, "action": self.action,
                                        "names": list(self.joint_names)},
                             "split": {"val_fraction": self.val_fraction, "seed": self.split_seed}}
        seg = {k: v for k, v in (("gap_s", self.gap_s), ("topic", self.segment_topic)) if v}
        if seg:
            d["segments"] = seg
        if self.meta:
            d["meta"] = dict(self.meta)
        return to_jsonable(d)


def parse_mapping(raw: dict, where: str = "mapping") -> Mapping:
    """Mapping from the decoded TOML / JSON table `raw`; MappingError names `where` and the key."""

    def err(msg: str) -> MappingError:
        return MappingError(f"{where}: {msg}")

    if not isinstance(raw, dict):
        raise err("must be a table of keys")
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise err(f"unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(_TOP_KEYS))})")
    fmt = raw.get("format")
    if fmt not in FORMATS:
        raise err(f"format={fmt!r}: must be one of {', '.join(FORMATS)}")
    cams = raw.get("cameras")
    if not isinstance(cams, dict) or sorted(cams) != sorted(CAMERA_NAMES):
        raise err(f"[cameras] must name a topic / feature for each of {', '.join(CAMERA_NAMES)}"
                  f" (got {sorted(cams) if isinstance(cams, dict) else cams!r})")
    for k, v in cams.items():
        if not isinstance(v, str) or not v:
            raise err(f"cameras.{k}={v!r}: must be a topic / feature name")
    joints = raw.get("joints")
    if not isinstance(joints, dict):
        raise err("[joints] missing (state, action, names)")
    for k in ("state", "action"):
        if not isinstance(joints.get(k), str) or not joints[k]:
            raise err(f"joints.{k}={joints.get(k)!r}: must be a topic / feature name"
                      + (f" or {NEXT_STATE!r}" if k == "action" else ""))
    names = joints.get("names")
    if (not isinstance(names, list) or len(names) != NUM_JOINTS
            or not all(isinstance(n, str) and n for n in names)):
        raise err(f"joints.names must list {NUM_JOINTS} joint names of the recording, in the "
                  f"order {', '.join(JOINT_NAMES)}")
    if len(set(names)) != len(names):
        raise err(f"joints.names lists a joint twice ({names})")
    hz = raw.get("control_hz", 10)
    if not isinstance(hz, (int, float)) or isinstance(hz, bool) or not 0 < hz <= 1000:
        raise err(f"control_hz={hz!r}: must be a number in (0, 1000]")
    time_src = raw.get("time", "header")
    if time_src not in TIME_SOURCES:
        raise err(f"time={time_src!r}: must be one of {', '.join(TIME_SOURCES)}")
    seg = raw.get("segments", {}) or {}
    if not isinstance(seg, dict) or set(seg) - {"gap_s", "topic"}:
        raise err("[segments] takes only gap_s and topic")
    gap = seg.get("gap_s")
    if gap is not None and (not isinstance(gap, (int, float)) or gap <= 0):
        raise err(f"segments.gap_s={gap!r}: must be a positive number of seconds")
    if gap is not None and gap < 1.0 / hz:
        raise err(f"segments.gap_s={gap}: shorter than one control period (1/{hz} s)")
    split = raw.get("split", {}) or {}
    if not isinstance(split, dict) or set(split) - {"val_fraction", "seed"}:
        raise err("[split] takes only val_fraction and seed")
    vf = split.get("val_fraction", 0.2)
    if not isinstance(vf, (int, float)) or not 0 <= vf < 1:
        raise err(f"split.val_fraction={vf!r}: must be in [0, 1)")
    meta = raw.get("meta", {}) or {}
    if not isinstance(meta, dict):
        raise err("[meta] must be a table")
    if fmt == "lerobot" and seg:
        raise err("[segments] is for rosbag2; a LeRobot dataset has its own episodes")
    return Mapping(format=fmt, cameras={k: cams[k] for k in CAMERA_NAMES}, state=joints["state"],
                   action=joints["action"], joint_names=tuple(names), control_hz=float(hz),
                   time=time_src, gap_s=None if gap is None else float(gap),
                   segment_topic=seg.get("topic") or None, val_fraction=float(vf),
                   split_seed=int(split.get("seed", 0)), meta=dict(meta), path=where)


def load_mapping(path: str | Path) -> Mapping:
    """Read a `.toml` or `.json` mapping file."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise MappingError(f"{path}: cannot read the mapping file ({e.strerror})") from None
    try:
        raw = json.loads(text) if path.suffix == ".json" else tomllib.loads(text.decode())
    except (ValueError, UnicodeDecodeError) as e:
        raise MappingError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'}"
                           f" ({e})") from None
    return parse_mapping(raw, where=str(path))
