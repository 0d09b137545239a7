"""The mapping file of `cfgdp import`: which stream of a recording is which part of an episode.

A TOML (or JSON) file; the complete example and every key are in docs/data.md ("Bringing your
own robot's data"):

    format = "rosbag2"            # or "lerobot"
    control_hz = 10               # rows of the imported episodes per second (S_t counts them)
    time = "header"               # rosbag2: "header" (header.stamp) or "log" (bag receive time)
    [cameras]                     # any cameras (>= 1, any names) -> topic (rosbag2) / feature (lerobot)
    head = "/camera/head/image"
    wrist = "/camera/wrist/image/compressed"
    # or, with the stored size and the policy's crop / input size of a camera:
    # [cameras.front]
    # topic = "/front/image_raw"  # (lerobot: feature = "observation.images.front")
    # height = 96                 # stored size (default: the preset's sim.image_height x width)
    # width = 128
    # crop = [88, 120]            # optional: the policy's crop (default: policy.crop_*)
    # input = [44, 60]            # optional: what the encoder sees (crop / an integer factor)
    [joints]
    state = "/joint_states"       # sensor_msgs/msg/JointState, or a feature (observation.state)
    action = "/arm/command"       # a JointState / Float64MultiArray topic, a feature, or
                                  # "next_state" (the next row's joint state) when none was recorded
    names = ["j1", ..., "gripper"]  # the joints (any number), in the order the policy sees them
    units = ["rad", ..., "m"]     # optional: one per joint (default "rad")
    action_names = [...]          # optional: the commanded joints (default: names)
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
from cfgdp_jax.data.features import CameraFeature, FeaturesError, RobotFeatures
from cfgdp_jax.fileio import to_jsonable

FORMATS = ("rosbag2", "lerobot")
NEXT_STATE = "next_state"
TIME_SOURCES = ("header", "log")
_TOP_KEYS = {"format", "control_hz", "time", "cameras", "joints", "segments", "split", "meta"}
_CAMERA_KEYS = {"topic", "feature", "height", "width", "crop", "input"}
_JOINT_KEYS = {"state", "action", "names", "units", "action_names", "action_units"}


class MappingError(EpisodeError):
    """A mapping file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Mapping:
    format: str
    cameras: dict  # camera name -> topic / feature, in the mapping's order
    state: str
    action: str  # topic / feature, or NEXT_STATE
    joint_names: tuple  # the source's joint names, in the order of the imported qpos
    action_names: tuple = ()  # the commanded joints, in the order of the imported action (): joint_names
    joint_units: tuple = ()
    action_units: tuple = ()
    camera_shapes: dict = field(default_factory=dict)  # camera -> {height, width, crop, input} given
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

    def features(self, cfg=None) -> RobotFeatures:
        """The imported dataset's features: these joints and cameras, at control_hz; a camera's
        stored size defaults to the preset's sim.image_height x sim.image_width (cfg None: to the
        smallest the mapping's own crop / input allow, to check what the file gives)."""
        cams = []
        for cam in self.cameras:
            g = self.camera_shapes.get(cam, {})
            least = g.get("crop") or g.get("input") or (1, 1)
            h, w = (cfg.sim.image_height, cfg.sim.image_width) if cfg is not None else least
            cams.append(CameraFeature(cam, g.get("height", h), g.get("width", w),
                                      None if g.get("crop") is None else tuple(g["crop"]),
                                      None if g.get("input") is None else tuple(g["input"])))
        try:
            return RobotFeatures(self.joint_names, self.action_names or self.joint_names, tuple(cams),
                                 self.control_hz, self.joint_units, self.action_units).validate(self.path)
        except FeaturesError as e:
            raise MappingError(str(e)) from None

    def to_dict(self) -> dict:
        """The mapping as recorded in dataset.json (the file's own layout)."""
        cams = {c: ({"topic" if self.format == "rosbag2" else "feature": t, **self.camera_shapes[c]}
                    if self.camera_shapes.get(c) else t) for c, t in self.cameras.items()}
        joints = {"state": self.state, "action": self.action, "names": list(self.joint_names)}
        for k in ("units", "action_names", "action_units"):
            v = getattr(self, "joint_units" if k == "units" else k)
            if v:
                joints[k] = list(v)
        d: dict[str, Any] = {"format": self.format, "control_hz": self.control_hz,
                             "time": self.time, "cameras": cams, "joints": joints,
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
    cams_raw = raw.get("cameras")
    if not isinstance(cams_raw, dict) or not cams_raw:
        raise err(f"[cameras] must name at least one camera and its topic / feature (got {cams_raw!r})")
    cams, shapes = {}, {}
    for k, v in cams_raw.items():
        if isinstance(v, dict):
            bad = sorted(set(v) - _CAMERA_KEYS)
            if bad:
                raise err(f"cameras.{k}: unknown key(s) {', '.join(bad)} (known: {', '.join(sorted(_CAMERA_KEYS))})")
            src = v.get("topic", v.get("feature"))
            for g in ("height", "width"):
                if g in v and (isinstance(v[g], bool) or not isinstance(v[g], int) or v[g] < 1):
                    raise err(f"cameras.{k}.{g}={v[g]!r}: must be a positive number of pixels")
            for g in ("crop", "input"):
                if g in v and (not isinstance(v[g], list) or len(v[g]) != 2
                               or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v[g])):
                    raise err(f"cameras.{k}.{g}={v[g]!r}: must be [height, width] in pixels")
            shapes[k] = {g: v[g] for g in ("height", "width", "crop", "input") if g in v}
            v = src
        if not isinstance(v, str) or not v:
            raise err(f"cameras.{k}={v!r}: must be a topic / feature name")
        cams[k] = v
    joints = raw.get("joints")
    if not isinstance(joints, dict):
        raise err("[joints] missing (state, action, names)")
    bad = sorted(set(joints) - _JOINT_KEYS)
    if bad:
        raise err(f"joints: unknown key(s) {', '.join(bad)} (known: {', '.join(sorted(_JOINT_KEYS))})")
    for k in ("state", "action"):
        if not isinstance(joints.get(k), str) or not joints[k]:
            raise err(f"joints.{k}={joints.get(k)!r}: must be a topic / feature name"
                      + (f" or {NEXT_STATE!r}" if k == "action" else ""))
    lists = {}
    for k in ("names", "units", "action_names", "action_units"):
        v = joints.get(k)
        if v is None and k != "names":
            lists[k] = ()
            continue
        if not isinstance(v, list) or not v or not all(isinstance(n, str) and n for n in v):
            raise err(f"joints.{k} must list the recording's joint "
                      f"{'names' if 'names' in k else 'units'} (at least one; got {v!r})")
        if "names" in k and len(set(v)) != len(v):
            raise err(f"joints.{k} lists a joint twice ({v})")
        lists[k] = tuple(v)
    names = list(lists["names"])
    for k, ref in (("units", "names"), ("action_units", "action_names")):
        n_ref = len(lists[ref] or lists["names"])
        if lists[k] and len(lists[k]) != n_ref:
            raise err(f"joints.{k} gives {len(lists[k])} units for {n_ref} joints")
    if joints["action"] == NEXT_STATE and lists["action_names"] and list(lists["action_names"]) != names:
        raise err(f"joints.action_names: with action = {NEXT_STATE!r} the action is the next joint "
                  f"state, so action_names must be names (or left out)")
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
    m = Mapping(format=fmt, cameras=cams, state=joints["state"],
                   action=joints["action"], joint_names=tuple(names), action_names=lists["action_names"],
                   joint_units=lists["units"], action_units=lists["action_units"], camera_shapes=shapes,
                   control_hz=float(hz),
                   time=time_src, gap_s=None if gap is None else float(gap),
                   segment_topic=seg.get("topic") or None, val_fraction=float(vf),
                   split_seed=int(split.get("seed", 0)), meta=dict(meta), path=where)
    m.features()  # camera names, the sizes and crops given, units: refused here, naming the file
    return m


def mapping_toml(fmt: str, features: RobotFeatures, sources: dict, state: str, action: str,
                 header: str, time: str | None = None) -> str:
    """The text of a mapping file that imports data of `features` back: each camera from
    sources[camera] (a topic / feature) at its stored size (and its policy crop / input size),
    the joints and actions by name with their units, at the features' control rate."""
    q = lambda xs: ", ".join(json.dumps(str(x)) for x in xs)  # noqa: E731
    key = "topic" if fmt == "rosbag2" else "feature"
    lines = [f"# {header}", f'format = "{fmt}"', f"control_hz = {features.control_hz:g}"]
    if time:
        lines.append(f'time = "{time}"')
    lines += ["", "[joints]", f'state = "{state}"', f'action = "{action}"',
              f"names = [{q(features.joint_names)}]", f"units = [{q(features.joint_units)}]"]
    if features.action_names != features.joint_names:
        lines += [f"action_names = [{q(features.action_names)}]", f"action_units = [{q(features.action_units)}]"]
    for c in features.cameras:
        lines += ["", f"[cameras.{c.name}]", f'{key} = "{sources[c.name]}"', f"height = {c.height}",
                  f"width = {c.width}"]
        if c.crop is not None:
            lines.append(f"crop = [{c.crop[0]}, {c.crop[1]}]")
        if c.input is not None:
            lines.append(f"input = [{c.input[0]}, {c.input[1]}]")
    return "\n".join(lines) + "\n"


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
