"""The robot a served run expects, from the server's `info` reply: its cameras (names and
image sizes), joints and action, and the control rate; and a local check of an observation
against them (the server checks again and answers bad_request, but a local ValueError names
the field before anything is sent).

    info = client.info()
    robot_features(info)        # {"cameras": {"front": (96, 128)}, "joint_names": [...], ...}
    check_observation(info, obs)
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import numpy as np

_IMAGE_PREFIX = "observation.images."


def camera_sizes(info: dict) -> Dict[str, Tuple[int, int]]:
    """{camera: (height, width)} of the images the served run takes (a server from before the
    features: its two cameras at image_height x image_width)."""
    feats = info.get("features")
    if isinstance(feats, dict):
        return {k[len(_IMAGE_PREFIX):]: (int(v["shape"][0]), int(v["shape"][1]))
                for k, v in feats.items() if k.startswith(_IMAGE_PREFIX)}
    return {c: (int(info["image_height"]), int(info["image_width"])) for c in info["cameras"]}


def robot_features(info: dict) -> dict:
    """cameras {name: (h, w)}, joint_names, action_names, action_dim, control_hz of a served run."""
    feats = info.get("features") or {}
    action = feats.get("action", {})
    return {"cameras": camera_sizes(info), "joint_names": list(info["joint_names"]),
            "action_names": list(info.get("action_names") or action.get("names") or info["joint_names"]),
            "action_dim": int(info["action_dim"]), "control_hz": float(info["control_hz"]),
            "action_meaning": action.get("meaning", "absolute joint position targets")}


def blank_observation(info: dict, timestep: int = 0, rng: Optional[np.random.Generator] = None) -> dict:
    """An observation of the served run's shape: black (or, with rng, random) images, zero qpos."""
    obs = {}
    for cam, (h, w) in camera_sizes(info).items():
        obs[cam] = (np.zeros((h, w, 3), np.uint8) if rng is None
                    else rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    obs["qpos"] = np.zeros(int(info["qpos_dim"]), np.float32)
    obs["timestep"] = timestep
    return obs


def check_observation(info: dict, obs: dict) -> None:
    """ValueError naming the field when `obs` does not fit the served run: exactly its cameras
    (uint8 [h, w, 3] each at its size), qpos of its joints, a timestep >= 0."""
    if not isinstance(obs, dict):
        raise ValueError(f"obs: expected a dict, got {type(obs).__name__}")
    sizes = camera_sizes(info)
    keys = [*sizes, "qpos", "timestep"]
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"obs: missing key {', '.join(missing)} (the served run takes {', '.join(keys)})")
    extra = sorted(str(k) for k in obs if k not in keys)
    if extra:
        raise ValueError(f"obs: unknown key {', '.join(extra)} (the served run takes {', '.join(keys)})")
    for cam, (h, w) in sizes.items():
        img = np.asarray(obs[cam])
        if img.dtype != np.uint8 or img.shape != (h, w, 3):
            raise ValueError(f"obs.{cam}: {img.dtype} {list(img.shape)}, the served run takes uint8 "
                             f"[{h}, {w}, 3] (preprocess_image(img, info, camera={cam!r}))")
    q = np.asarray(obs["qpos"])
    n = int(info["qpos_dim"])
    if q.shape != (n,):
        raise ValueError(f"obs.qpos: shape {list(q.shape)}, the served run takes [{n}] "
                         f"({', '.join(info['joint_names'])})")
    t = obs["timestep"]
    if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(t)) or t < 0:
        raise ValueError(f"obs.timestep: expected S_t, a finite number >= 0, got {t!r}")


__all__ = ["camera_sizes", "robot_features", "blank_observation", "check_observation"]
