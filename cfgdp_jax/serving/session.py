"""One episode session of a served policy: a policies/api.PolicyRunner with its own observation
history and sampling key, behind the interface the client has (reset(seed), observe, act).

The server keeps one Session per connection; the closed loop (loop.py) uses Sessions in
process as the reference the wire must reproduce (same seeds -> the same actions, bit for bit).
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import jax
import numpy as np

from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.policies import api
from cfgdp_jax.sim.spec import CAMERA_NAMES, JOINT_NAMES

OBS_KEYS = ("head", "wrist", "qpos", "timestep")


def exec_steps(run: api.LoadedRun) -> int:
    """Actions one act call returns: T_a for chunk execution, 1 for temporal ensembling."""
    return int(run.policy.action_horizon) if run.policy.execution == "chunk" else 1


def run_info(run: api.LoadedRun, protocol: str) -> dict:
    """What a client needs to drive the robot: the `info` reply (docs/serving.md)."""
    cfg = run.cfg
    return {"protocol": protocol, "policy": run.policy.name, "checkpoint": run.path.name,
            "step": int(run.step), "joint_names": list(JOINT_NAMES), "cameras": list(CAMERA_NAMES),
            "image_height": int(run.normalizer.image_height), "image_width": int(run.normalizer.image_width),
            "obs_horizon": int(run.policy.obs_horizon), "action_horizon": exec_steps(run),
            "prediction_horizon": int(run.policy.horizon), "execution": run.policy.execution,
            "control_hz": float(cfg.sim.control_hz), "qpos_dim": int(run.spec.qpos_dim),
            "action_dim": int(run.spec.action_dim), "config": config_lib.to_dict(cfg)}


def check_observation(run: api.LoadedRun, obs, where: str = "obs") -> dict:
    """The observation of a message, checked strictly (no silent casts): a map of exactly
    head, wrist (uint8 [H, W, 3] at the run's image size), qpos (7 finite numbers) and
    timestep (a finite number >= 0). Raises ConfigError naming the field."""
    if not isinstance(obs, dict):
        raise ConfigError(f"{where}: expected a map with keys {', '.join(OBS_KEYS)}, got {type(obs).__name__}")
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise ConfigError(f"{where}: missing key {', '.join(missing)}")
    extra = sorted(str(k) for k in obs if k not in OBS_KEYS)
    if extra:
        raise ConfigError(f"{where}: unknown key {', '.join(extra)} (expected {', '.join(OBS_KEYS)})")
    H, W = run.normalizer.image_height, run.normalizer.image_width
    for cam in CAMERA_NAMES:
        img = obs[cam]
        if not isinstance(img, np.ndarray):
            raise ConfigError(f"{where}.{cam}: expected a uint8 array [{H}, {W}, 3], got {type(img).__name__}")
        if img.dtype != np.uint8:
            raise ConfigError(f"{where}.{cam}: dtype {img.dtype}, expected uint8 [{H}, {W}, 3]")
        if img.ndim != 3 or img.shape[-1] != 3:
            raise ConfigError(f"{where}.{cam}: shape {list(img.shape)}, expected [{H}, {W}, 3]")
    q = obs["qpos"]
    if isinstance(q, list) and all(isinstance(v, Real) and not isinstance(v, bool) for v in q):
        q = np.asarray(q, np.float64)
    if not isinstance(q, np.ndarray) or q.dtype.kind not in "fiu":
        raise ConfigError(f"{where}.qpos: expected {run.spec.qpos_dim} numbers (a float array), "
                          f"got {type(obs['qpos']).__name__}")
    if q.shape != (run.spec.qpos_dim,):
        raise ConfigError(f"{where}.qpos: shape {list(q.shape)}, expected [{run.spec.qpos_dim}]")
    if not np.all(np.isfinite(q)):
        bad = [JOINT_NAMES[i] if i < len(JOINT_NAMES) else str(i) for i in np.flatnonzero(~np.isfinite(q))]
        raise ConfigError(f"{where}.qpos: non-finite value for joint {', '.join(bad)}")
    t = obs["timestep"]
    if isinstance(t, np.ndarray) and t.shape == ():
        t = t.item()
    if isinstance(t, bool) or not isinstance(t, (Integral, Real)) or not math.isfinite(t) or t < 0:
        raise ConfigError(f"{where}.timestep: expected S_t, a finite number >= 0, got {t!r}")
    out = {"head": obs["head"], "wrist": obs["wrist"], "qpos": q, "timestep": t}
    api.check_obs_window(run, out, where)  # the image size against the run's normaliser
    return out


class Session:
    """reset(seed) starts an episode (empty history, sampling key PRNGKey(seed)); observe(obs)
    adds a frame; act(obs) adds it and returns the actions [n, 7] (joint units). `last` holds
    the last act's S_t, lambda (None without guidance) and policy latency (ms)."""

    def __init__(self, run: api.LoadedRun, seed: int = 0):
        self.run = run
        self.reset(seed)

    def reset(self, seed: int = 0) -> None:
        self.runner = api.PolicyRunner(self.run, jax.random.PRNGKey(int(seed)))
        self.seed = int(seed)
        self.last: dict = {}

    def observe(self, obs) -> None:
        self.runner.observe(check_observation(self.run, obs))

    def act(self, obs) -> np.ndarray:
        o = check_observation(self.run, obs)
        a = np.asarray(self.runner.act(o), np.float32)
        lam = self.runner.info.get("lambda")
        self.last = {"timestep": o["timestep"], "lambda": None if lam is None else float(lam),
                     "policy_ms": float(self.runner.info["latency_ms"])}
        return a
