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
    <trace field> [T]                  the task's per-step fields (tasks/base.Task.trace_fields;
                                       the screwing task's: cycles int32, bolt_angle float32 rad,
                                       grasped bool, in_end_zone bool, phase int32)
    meta          dict: seed, length, success, split ("train" / "val"), source ("scripted",
                        "rollout:<policy>", "rosbag2", "lerobot"), task (the task's name; absent:
                        tasks.DEFAULT) and the task's meta_fields (screwing: workpiece_pose
                        {x, y, yaw}, required_cycles)
                        (extra JSON-serialisable keys are allowed and kept by the MCAP files)
    policy        optional dict, rollouts only (the `/policy` topic):
                        lambda      float32 [T]  CFG guidance factor used at step t
                        latency_ms  float32 [T]  policy inference latency at step t (ms)
    scene         optional dict (the `/scene` topic): what the scene needs beyond qpos, the
                  meta and the trace to be rebuilt exactly (the task's scene_fields, float32 [T];
                  screwing: wrench_angle, rad, tightening positive)
    features      optional data/features.RobotFeatures (or its JSON): the robot's joints, cameras
                  and control rate; absent: the simulator's (7 joints, head and wrist, 10 Hz)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cfgdp_jax import tasks
from cfgdp_jax.data.errors import EpisodeError
from cfgdp_jax.data.features import episode_features
from cfgdp_jax.sim.spec import CAMERA_NAMES

# the per-frame arrays of every task, besides the camera images and the task's trace fields
BASE_FIELDS: dict[str, Any] = {
    "qpos": np.float32,
    "qvel": np.float32,
    "action": np.float32,
    "timestep": np.int32,
}
POLICY_FIELDS = ("lambda", "latency_ms")  # optional ep["policy"] arrays, float32 [T]
BASE_META_FIELDS = ("seed", "length", "success", "split", "source")


def frame_fields(task) -> dict[str, Any]:
    """{name: dtype} of the per-frame arrays of an episode of `task` (tasks/base.Task)."""
    return {**BASE_FIELDS, **task.field_dtypes}


def meta_fields(task) -> tuple[str, ...]:
    """The meta keys every episode of `task` has."""
    return BASE_META_FIELDS[:1] + tuple(task.meta_fields) + BASE_META_FIELDS[1:]


def task_of(ep: dict):
    """The Task of an episode dict (meta["task"], else tasks.DEFAULT)."""
    return tasks.of_episode(ep)


# the default task's (the screwing task's) episode layout
FRAME_FIELDS: dict[str, Any] = frame_fields(tasks.get(tasks.DEFAULT))
# the simulator's episode: its cameras, then the frame arrays
ARRAY_FIELDS: dict[str, Any] = {**{c: np.uint8 for c in CAMERA_NAMES}, **FRAME_FIELDS}
META_FIELDS = meta_fields(tasks.get(tasks.DEFAULT))




def validate_episode(ep: dict, where: str = "episode") -> dict:
    """Check shapes, dtypes and S_t against the episode's features (data/features.py;
    the simulator's when it has none); return `ep` with arrays cast to the contract's dtypes
    and `features` a RobotFeatures."""
    feats = episode_features(ep, where)
    cams = feats.camera_names
    if "meta" in ep and not isinstance(ep["meta"], dict):
        raise EpisodeError(f"{where}: meta must be a dict")
    try:
        task = task_of(ep)
    except Exception as e:  # an unknown task name
        raise EpisodeError(f"{where}: meta.task: {e}") from None
    fields = frame_fields(task)
    missing = [k for k in (*cams, *fields) if k not in ep]
    if missing:
        raise EpisodeError(f"{where}: missing field(s) {', '.join(missing)}")
    if "meta" not in ep:
        raise EpisodeError(f"{where}: missing field meta")
    out = dict(ep)
    out["features"] = feats
    T = len(ep["timestep"])
    if T == 0:
        raise EpisodeError(f"{where}: empty episode")
    for k, dtype in {**{c: np.uint8 for c in cams}, **fields}.items():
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
    for name, sub_fields in (("policy", POLICY_FIELDS), ("scene", task.scene_names)):
        if ep.get(name) is None:
            continue
        sub = ep[name]
        missing_sub = [k for k in sub_fields if k not in sub]
        if missing_sub:
            raise EpisodeError(f"{where}: {name} lacks {', '.join(missing_sub)}")
        out[name] = {}
        for k in sub_fields:
            a = np.asarray(sub[k], dtype=np.float32)
            if a.shape != (T,):
                raise EpisodeError(f"{where}: {name}.{k} has shape {a.shape}, expected [{T}]")
            out[name][k] = a
    missing_meta = [k for k in meta_fields(task) if k not in ep["meta"]]
    if missing_meta:
        raise EpisodeError(f"{where}: meta lacks {', '.join(missing_meta)}")
    return out


def episode_length(ep: dict) -> int:
    return int(len(ep["timestep"]))
