"""The robot's shape as data: what a dataset's frames hold (LeRobot's `features`).

    feats = RobotFeatures(joint_names=("j1", ..., "gripper"), action_names=(...),
                          cameras=(CameraFeature("front", 96, 128),), control_hz=30.0)
    d = feats.to_json(); RobotFeatures.from_json(d, where="data/robot/dataset.json")

A dataset declares its joints (any number; names and units, in the order of the `qpos`
vector), its action (names, units, meaning: absolute joint position targets sent at each
control step), its cameras (any number >= 1, any names; each with its stored height x width
and optionally the policy's crop and input size) and its control rate (rows per second). The
episodes' MCAP files (`cfgdp` metadata record) and `dataset.json` hold them; training builds
its policy from them (one image encoder per camera, state and action sizes from the joint
lists), the checkpoint stores them, and `cfgdp serve` reports and checks them.

Data written before the features existed read as the simulator's (`simulator_features`:
the 7 joints of sim/spec.py, the cameras `head` and `wrist`, 10 Hz).

JSON layout (`to_json`):

    {"fps": 10.0,
     "observation.state": {"dtype": "float32", "shape": [7], "names": [...], "units": [...]},
     "action": {"dtype": "float32", "shape": [7], "names": [...], "units": [...],
                "meaning": "absolute joint position targets"},
     "observation.images.head": {"dtype": "image", "shape": [64, 64, 3],
                                 "names": ["height", "width", "channels"],
                                 "policy_crop": null, "policy_input": null},
     ...}

`policy_crop` [h, w]: the policy's crop of this camera (random in training, centre at
inference), None: policy.crop_height x policy.crop_width (0: the whole image).
`policy_input` [h, w]: what the encoder sees, the crop divided by an integer factor; None:
the crop downsampled by policy.image_downsample.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Mapping

from cfgdp_jax.data.errors import EpisodeError
from cfgdp_jax.sim import spec as sim_spec

FEATURES_VERSION = 1
ACTION_MEANING = "absolute joint position targets"
STATE_KEY, ACTION_KEY, IMAGE_PREFIX = "observation.state", "action", "observation.images."
# a camera name becomes a topic (/camera/<name>/image), a LeRobot feature and a key of the
# observation and of the parameter tree: a plain identifier, none of the other keys
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
RESERVED_CAMERA_NAMES = frozenset({
    "qpos", "qvel", "action", "timestep", "cycles", "bolt_angle", "grasped", "in_end_zone", "phase",
    "meta", "policy", "scene", "features", "action_is_pad", "step", "null", "token", "obs", "unet",
    "images", "episode_ends", "split"})


class FeaturesError(EpisodeError):
    """Features that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class CameraFeature:
    """One camera: its name, the stored image size, and optionally the policy's crop and input
    size (module doc; None: the policy config's)."""

    name: str
    height: int
    width: int
    crop: tuple[int, int] | None = None
    input: tuple[int, int] | None = None


@dataclass(frozen=True)
class RobotFeatures:
    """The shape of a robot's data (module doc). Frozen; `validate(where)` checks it."""

    joint_names: tuple[str, ...]
    action_names: tuple[str, ...]
    cameras: tuple[CameraFeature, ...]
    control_hz: float
    joint_units: tuple[str, ...] = ()   # () : "rad" for every joint
    action_units: tuple[str, ...] = ()  # () : the joint units of the same names, else "rad"
    action_meaning: str = ACTION_MEANING

    def __post_init__(self):
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "action_names", tuple(self.action_names))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "control_hz", float(self.control_hz))
        units = tuple(self.joint_units) or ("rad",) * len(self.joint_names)
        object.__setattr__(self, "joint_units", units)
        by_name = dict(zip(self.joint_names, units))
        object.__setattr__(self, "action_units", tuple(self.action_units) or
                           tuple(by_name.get(n, "rad") for n in self.action_names))

    # -- sizes -------------------------------------------------------------------------------
    @property
    def qpos_dim(self) -> int:
        return len(self.joint_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraFeature:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    # -- checks ------------------------------------------------------------------------------
    def validate(self, where: str = "features") -> "RobotFeatures":
        def err(field: str, msg: str) -> FeaturesError:
            return FeaturesError(f"{where}: {field}: {msg}")

        for key, names, units in (("observation.state", self.joint_names, self.joint_units),
                                  ("action", self.action_names, self.action_units)):
            if not names:
                raise err(f"{key}.names", "must list at least one joint")
            if not all(isinstance(n, str) and n for n in names):
                raise err(f"{key}.names", f"must be non-empty strings (got {list(names)!r})")
            if len(set(names)) != len(names):
                raise err(f"{key}.names", f"lists a joint twice ({list(names)})")
            if len(units) != len(names) or not all(isinstance(u, str) and u for u in units):
                raise err(f"{key}.units", f"must give one unit per joint ({len(names)}; got {list(units)!r})")
        if not self.cameras:
            raise err("cameras", "must declare at least one camera")
        seen = set()
        for i, c in enumerate(self.cameras):
            f = f"{IMAGE_PREFIX}{c.name}" if isinstance(c.name, str) else f"cameras[{i}]"
            if not isinstance(c.name, str) or not _NAME.match(c.name):
                raise err(f, f"camera name {c.name!r} must be an identifier (letters, digits, _)")
            if c.name in RESERVED_CAMERA_NAMES:
                raise err(f, f"camera name {c.name!r} is reserved (a field of the episode or the policy)")
            if c.name in seen:
                raise err(f, "a camera is declared twice")
            seen.add(c.name)
            for k in ("height", "width"):
                v = getattr(c, k)
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise err(f"{f}.shape", f"{k}={v!r} must be a positive integer")
            if c.crop is not None:
                if (len(c.crop) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                                 for v in c.crop)
                        or c.crop[0] > c.height or c.crop[1] > c.width):
                    raise err(f"{f}.policy_crop", f"{list(c.crop)} must be [h, w] within the stored "
                                                  f"{c.height}x{c.width}")
            if c.input is not None:
                ch, cw = c.crop or (c.height, c.width)
                if (len(c.input) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                                  for v in c.input)):
                    raise err(f"{f}.policy_input", f"{list(c.input)} must be [h, w] of positive integers")
                fh, fw = ch // c.input[0], cw // c.input[1]
                if fh != fw or fh < 1 or (ch, cw) != (c.input[0] * fh, c.input[1] * fw):
                    raise err(f"{f}.policy_input", f"{list(c.input)}: the crop {ch}x{cw} must be an "
                                                   f"integer multiple (the same for h and w) of it")
        if isinstance(self.control_hz, bool) or not 0 < self.control_hz <= 1000:
            raise err("fps", f"{self.control_hz!r} must be in (0, 1000]")
        if not isinstance(self.action_meaning, str) or not self.action_meaning:
            raise err("action.meaning", "must be a non-empty string")
        return self

    def differences(self, other: "RobotFeatures") -> list[str]:
        """What differs from `other`, one phrase a field ("cameras ['front'] here, ['head', 'wrist'] there")."""
        out = []
        for label, a, b in (("joints", list(self.joint_names), list(other.joint_names)),
                            ("actions", list(self.action_names), list(other.action_names)),
                            ("cameras", list(self.camera_names), list(other.camera_names)),
                            ("control_hz", self.control_hz, other.control_hz)):
            if a != b:
                out.append(f"{label} {a} here, {b} there")
        if not out:
            for c, d in zip(self.cameras, other.cameras):
                if c != d:
                    out.append(f"camera {c.name}: {_camera_text(c)} here, {_camera_text(d)} there")
        return out

    # -- JSON --------------------------------------------------------------------------------
    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "version": FEATURES_VERSION, "fps": self.control_hz,
            STATE_KEY: {"dtype": "float32", "shape": [self.qpos_dim], "names": list(self.joint_names),
                        "units": list(self.joint_units)},
            ACTION_KEY: {"dtype": "float32", "shape": [self.action_dim], "names": list(self.action_names),
                         "units": list(self.action_units), "meaning": self.action_meaning}}
        for c in self.cameras:
            out[IMAGE_PREFIX + c.name] = {
                "dtype": "image", "shape": [c.height, c.width, 3], "names": ["height", "width", "channels"],
                "policy_crop": None if c.crop is None else list(c.crop),
                "policy_input": None if c.input is None else list(c.input)}
        return out

    @classmethod
    def from_json(cls, d: Mapping, where: str = "features") -> "RobotFeatures":
        """Parse `to_json`'s layout; FeaturesError names `where` and the field."""
        def err(field: str, msg: str) -> FeaturesError:
            return FeaturesError(f"{where}: {field}: {msg}")

        if not isinstance(d, Mapping):
            raise FeaturesError(f"{where}: features must be a JSON object, got {type(d).__name__}")
        known = {"version", "fps", STATE_KEY, ACTION_KEY}
        unknown = [k for k in d if k not in known and not str(k).startswith(IMAGE_PREFIX)]
        if unknown:
            raise err(", ".join(map(str, unknown)), f"unknown key (known: fps, {STATE_KEY}, {ACTION_KEY}, "
                                                    f"{IMAGE_PREFIX}<camera>)")
        if d.get("version", FEATURES_VERSION) != FEATURES_VERSION:
            raise err("version", f"{d.get('version')!r}; this code reads version {FEATURES_VERSION}")

        def vector(key: str) -> tuple[list, list, Mapping]:
            v = d.get(key)
            if not isinstance(v, Mapping):
                raise err(key, "missing (an object with names, units)")
            names = v.get("names")
            if not isinstance(names, list):
                raise err(f"{key}.names", f"must be a list of joint names (got {names!r})")
            shape = v.get("shape", [len(names)])
            if list(shape) != [len(names)]:
                raise err(f"{key}.shape", f"{shape} does not match its {len(names)} names")
            units = v.get("units", [])
            if not isinstance(units, list):
                raise err(f"{key}.units", f"must be a list (got {units!r})")
            return names, units, v

        jn, ju, _ = vector(STATE_KEY)
        an, au, av = vector(ACTION_KEY)
        cams = []
        for k, v in d.items():
            if not str(k).startswith(IMAGE_PREFIX):
                continue
            if not isinstance(v, Mapping) or not isinstance(v.get("shape"), list) or len(v["shape"]) != 3 \
                    or v["shape"][2] != 3:
                raise err(f"{k}.shape", "must be [height, width, 3]")

            def pair(field):
                p = v.get(field)
                if p is None:
                    return None
                if not isinstance(p, list) or len(p) != 2:
                    raise err(f"{k}.{field}", f"must be [h, w] or null (got {p!r})")
                return tuple(p)

            cams.append(CameraFeature(str(k)[len(IMAGE_PREFIX):], v["shape"][0], v["shape"][1],
                                      pair("policy_crop"), pair("policy_input")))
        hz = d.get("fps")
        if isinstance(hz, bool) or not isinstance(hz, (int, float)):
            raise err("fps", f"must be the control rate in Hz (got {hz!r})")
        return cls(tuple(jn), tuple(an), tuple(cams), float(hz), tuple(ju), tuple(au),
                   av.get("meaning", ACTION_MEANING)).validate(where)


def _camera_text(c: CameraFeature) -> str:
    s = f"{c.height}x{c.width}"
    if c.crop is not None:
        s += f" crop {c.crop[0]}x{c.crop[1]}"
    if c.input is not None:
        s += f" input {c.input[0]}x{c.input[1]}"
    return s


def simulator_features(height: int, width: int, control_hz: float = 10.0) -> RobotFeatures:
    """The simulated humanoid's features (sim/spec.py): its 7 joints, commanded as absolute
    targets, and its cameras at `height` x `width` (sim.image_height x sim.image_width)."""
    return RobotFeatures(sim_spec.JOINT_NAMES, sim_spec.JOINT_NAMES,
                         tuple(CameraFeature(c, int(height), int(width)) for c in sim_spec.CAMERA_NAMES),
                         float(control_hz), sim_spec.JOINT_UNITS)


def config_features(cfg) -> RobotFeatures:
    """The simulator's features at a config's image size and control rate (cfg.sim)."""
    return simulator_features(cfg.sim.image_height, cfg.sim.image_width, cfg.sim.control_hz)


def is_simulator(features: RobotFeatures) -> bool:
    """Whether `features` have the simulated robot's joints, actions and cameras (any size, rate)."""
    return (features.joint_names == tuple(sim_spec.JOINT_NAMES)
            and features.action_names == tuple(sim_spec.JOINT_NAMES)
            and features.camera_names == tuple(sim_spec.CAMERA_NAMES))


def episode_features(ep: Mapping, where: str = "episode") -> RobotFeatures:
    """An episode dict's features: `ep["features"]` if it has them, else the simulator's at the
    size of its cameras' images (episodes from before the features existed)."""
    f = ep.get("features")
    if isinstance(f, RobotFeatures):
        return f
    if f is not None:
        return RobotFeatures.from_json(f, where)
    sizes = []
    for c in sim_spec.CAMERA_NAMES:
        shape = getattr(ep.get(c), "shape", None)
        sizes.append((int(shape[1]), int(shape[2])) if shape is not None and len(shape) == 4 else (1, 1))
    sim = simulator_features(*sizes[0])
    return RobotFeatures(sim.joint_names, sim.action_names,
                         tuple(CameraFeature(c, h, w) for c, (h, w) in zip(sim_spec.CAMERA_NAMES, sizes)),
                         sim.control_hz, sim.joint_units)

def image_sizes(features: RobotFeatures) -> dict[str, tuple[int, int]]:
    return {c.name: (c.height, c.width) for c in features.cameras}


__all__ = ["RobotFeatures", "CameraFeature", "FeaturesError", "simulator_features", "config_features",
           "is_simulator", "episode_features", "image_sizes", "ACTION_MEANING"]

