"""The in-memory episode: the one structure the simulator, the MCAP files, training and
evaluation exchange.

An episode is a plain dict of numpy arrays, one row per control step (10 Hz), plus a `meta`
dict. Frame t holds the observation at step t (images, joint positions and velocities, S_t,
task state) and the action commanded at step t (the 7 absolute joint targets sent after
observing frame t). `timestep[t] == t` always: S_t counts control steps from the episode start.

    <camera>      uint8  [T, H, W, 3]   RGB images, one key per camera of the features
                                       (the simulator's: head, wrist)
    qpos          float32 [T, J]       joint positions (the features' joint order)
    qvel          float32 [T, J]       joint velocities
    action        float32 [T, A]       commanded joint targets
    timestep      int32  [T]           S_t = 0, 1, 2, ...
    cycles        int32  [T]           screwing cycles counted so far
    bolt_angle    float32 [T]          bolt rotation (rad, tightening positive)
    grasped       bool   [T]
    in_end_zone   bool   [T]
    phase         int32  [T]           index into spec.PHASES
    meta          dict: seed, workpiece_pose {x, y, yaw}, required_cycles, length, success,
                        split ("train" / "val"), source ("scripted", "rollout:<policy>", "rosbag2", "lerobot")
                        (extra JSON-serialisable keys are allowed and kept by the MCAP files)
    policy        optional dict, rollouts only (the `/policy` topic):
                        lambda      float32 [T]  CFG guidance factor used at step t
                        latency_ms  float32 [T]  policy inference latency at step t (ms)
    scene         optional dict (the `/scene` topic): what the scene needs beyond qpos, the
                  workpiece pose (meta) and bolt_angle to be rebuilt exactly (sim/present.py)
                        wrench_angle float32 [T] wrench angle (rad, tightening positive)
    features      optional data/features.RobotFeatures (or its JSON): the robot's joints, cameras
                  and control rate; absent: the simulator's (7 joints, head and wrist, 10 Hz)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cfgdp_jax.data.errors import EpisodeError
from cfgdp_jax.data.features import episode_features
from cfgdp_jax.sim.spec import CAMERA_NAMES

# the per-frame arrays besides the camera images
FRAME_FIELDS: dict[str, Any] = {
    "qpos": np.float32,
    "qvel": np.float32,
    "action": np.float32,
    "timestep": np.int32,
    "cycles": np.int32,
    "bolt_angle": np.float32,
    "grasped": np.bool_,
    "in_end_zone": np.bool_,
    "phase": np.int32,
}
# the simulator's episode: its cameras, then the frame arrays
ARRAY_FIELDS: dict[str, Any] = {**{c: np.uint8 for c in CAMERA_NAMES}, **FRAME_FIELDS}
TASK_FIELDS = ("cycles", "bolt_angle", "grasped", "in_end_zone", "phase")
POLICY_FIELDS = ("lambda", "latency_ms")  # optional ep["policy"] arrays, float32 [T]
SCENE_FIELDS = ("wrench_angle",)  # optional ep["scene"] arrays, float32 [T]
META_FIELDS = ("seed", "workpiece_pose", "required_cycles", "length", "success", "split", "source")




def validate_episode(ep: dict, where: str = "episode") -> dict:
    """Check shapes, dtypes and S_t against the episode's features (data/features.py;
    the simulator's when it has none); return `ep` with arrays cast to the contract's dtypes
    and `features` a RobotFeatures."""
    feats = episode_features(ep, where)
    cams = feats.camera_names
    missing = [k for k in (*cams, *FRAME_FIELDS) if k not in ep]
    if missing:
        raise EpisodeError(f"{where}: missing field(s) {', '.join(missing)}")
    if "meta" not in ep:
        raise EpisodeError(f"{where}: missing field meta")
    out = dict(ep)
    out["features"] = feats
    T = len(ep["timestep"])
    if T == 0:
        raise EpisodeError(f"{where}: empty episode")
    for k, dtype in {**{c: np.uint8 for c in cams}, **FRAME_FIELDS}.items():
        a = np.asarray(ep[k])
        if a.shape[:1] != (T,):
            raise EpisodeError(f"{where}: field {k} has {a.shape[:1]} rows, expected {T}")
        out[k] = a.astype(dtype, copy=False)
    for c in feats.cameras:
        k = c.name
        if out[k].ndim != 4 or out[k].shape[-1] != 3:
            raise EpisodeError(f"{where}: field {k} has shape {out[k].shape}, expected [T, H, W, 3]")
        if out[k].shape[1:3] != (c.height, c.width) and ep.get("features") is not None:
            raise EpisodeError(f"{where}: camera {k} images are {out[k].shape[1]}x{out[k].shape[2]}, "
                               f"its features say {c.height}x{c.width}")
    for k, n in (("qpos", feats.qpos_dim), ("qvel", feats.qpos_dim), ("action", feats.action_dim)):
        if out[k].shape != (T, n):
            raise EpisodeError(f"{where}: field {k} has shape {out[k].shape}, expected [{T}, {n}]")
    if not np.array_equal(out["timestep"], np.arange(T, dtype=np.int32)):
        raise EpisodeError(f"{where}: timestep must count 0, 1, ..., {T - 1} without gaps")
    for name, fields in (("policy", POLICY_FIELDS), ("scene", SCENE_FIELDS)):
        if ep.get(name) is None:
            continue
        sub = ep[name]
        missing_sub = [k for k in fields if k not in sub]
        if missing_sub:
            raise EpisodeError(f"{where}: {name} lacks {', '.join(missing_sub)}")
        out[name] = {}
        for k in fields:
            a = np.asarray(sub[k], dtype=np.float32)
            if a.shape != (T,):
                raise EpisodeError(f"{where}: {name}.{k} has shape {a.shape}, expected [{T}]")
            out[name][k] = a
    missing_meta = [k for k in META_FIELDS if k not in ep["meta"]]
    if missing_meta:
        raise EpisodeError(f"{where}: meta lacks {', '.join(missing_meta)}")
    return out


def episode_length(ep: dict) -> int:
    return int(len(ep["timestep"]))
