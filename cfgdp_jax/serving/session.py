"""One episode session of a served policy: a policies/api.PolicyRunner with its own observation
history and sampling key, behind the interface the client has (reset(seed), observe, act).

The server keeps one Session per connection; the closed loop (loop.py) uses Sessions in
process as the reference the wire must reproduce (same seeds -> the same actions, bit for bit).

Safety (config.ServeConfig, docs/serving.md "Safety"): every action leaves the Session clamped
to the train split's action range plus serve.action_margin, and to serve.max_joint_speed from
the action before it (the robot's qpos before an episode's first); an episode's first action
further than serve.first_action_max_jump from the qpos is refused (JumpRefused) unless the
reset allowed it.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import jax
import numpy as np

from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.policies import api, executor
from cfgdp_jax.policies.base import spec_cameras
from cfgdp_jax.policies.normalizer import action_range


def obs_keys(run: api.LoadedRun) -> tuple[str, ...]:
    """The keys of an observation: the run's cameras, qpos, timestep."""
    return (*api.run_features(run).camera_names, "qpos", "timestep")


def control_hz(run: api.LoadedRun) -> tuple[float, str]:
    """(rate, source): the control rate of the data the run was trained on ("data": the
    checkpoint's data_control_hz, else its features'), or, for a run whose checkpoint predates
    recording either, the simulator's config ("sim.control_hz")."""
    if run.data_control_hz is not None:
        return float(run.data_control_hz), "data"
    if run.features is not None:
        return float(run.features.control_hz), "data"
    return float(run.cfg.sim.control_hz), "sim.control_hz"


class Limits:
    """The clamps of a run's served actions (config.ServeConfig): lower / upper [7] (the train
    split's action range +- serve.action_margin), max_delta [7] per control step (inf: off),
    first_max_jump."""

    def __init__(self, run: api.LoadedRun):
        sc = run.cfg.serve
        lo, hi = action_range(run.normalizer)
        self.lower = (lo - sc.action_margin).astype(np.float32)
        self.upper = (hi + sc.action_margin).astype(np.float32)
        hz, _ = control_hz(run)
        step = sc.max_joint_speed / hz if sc.max_joint_speed > 0 else np.inf
        self.max_delta = np.full(run.spec.action_dim, step, np.float32)
        self.first_max_jump = float(sc.first_action_max_jump)

    def clamp(self, actions: np.ndarray, before: np.ndarray) -> tuple[np.ndarray, int]:
        """(actions [n, 7] clamped to [lower, upper] and to max_delta from the action before
        each (before: the one before the first), the number of values changed)."""
        out = np.empty_like(actions, dtype=np.float32)
        prev = np.asarray(before, np.float32)
        for i, a in enumerate(np.asarray(actions, np.float32)):
            c = np.clip(a, self.lower, self.upper)
            c = np.clip(c, prev - self.max_delta, prev + self.max_delta)
            out[i] = c
            prev = c
        return out, int(np.sum(out != actions))


def run_info(run: api.LoadedRun, protocol: str) -> dict:
    """What a client needs to drive the robot: the `info` reply (docs/serving.md). `features`:
    the training data's (data/features.py JSON: joints, actions, cameras with their sizes,
    fps); image_height / image_width / image_preprocessing: the first camera's (`cameras_info`:
    each camera's)."""
    from cfgdp_jax.policies import observation

    cfg = run.cfg
    hz, hz_source = control_hz(run)
    lim = Limits(run)
    feats = api.run_features(run)
    cams = {}
    for c in spec_cameras(run.spec):
        ch, cw = observation.crop_shape(cfg.policy, run.spec, c)
        cams[c.name] = {"size": [int(c.height), int(c.width)], "color": "RGB", "dtype": "uint8",
                        "resize": "area_or_linear",
                        "server_crop": {"height": int(ch), "width": int(cw), "where": "centre"},
                        "encoder_input": list(observation.encoder_image_shape(cfg.policy, run.spec, c))}
    first = next(iter(cams.values()))
    return {"protocol": protocol, "policy": run.policy.name, "checkpoint": run.path.name,
            "step": int(run.step), "joint_names": list(feats.joint_names), "action_names": list(feats.action_names),
            "cameras": list(cams), "features": feats.to_json(),
            "image_height": first["size"][0], "image_width": first["size"][1],
            "image_preprocessing": {k: v for k, v in first.items() if k != "encoder_input"},
            "cameras_info": cams,
            "obs_horizon": int(run.policy.obs_horizon), "action_horizon": executor.exec_steps(run.policy),
            "prediction_horizon": int(run.policy.horizon), "execution": run.policy.execution,
            "control_hz": hz, "control_hz_source": hz_source, "qpos_dim": int(run.spec.qpos_dim),
            "action_dim": int(run.spec.action_dim),
            "joint_limits": {"lower": lim.lower.tolist(), "upper": lim.upper.tolist()},
            "safety": {**config_lib.to_dict(cfg.serve),
                       "max_delta_per_step": float(lim.max_delta[0]) if np.isfinite(lim.max_delta[0]) else None},
            "config": config_lib.to_dict(cfg)}


class JumpRefused(ValueError):
    """An episode's first action jumps further from the robot's qpos than
    serve.first_action_max_jump (the message names the joint)."""


def check_observation(run: api.LoadedRun, obs, where: str = "obs") -> dict:
    """The observation of a message, checked strictly (no silent casts): a map of exactly
    the run's cameras (each uint8 [H, W, 3] at its stored size), qpos (one finite number per
    joint) and timestep (a finite number >= 0). Raises ConfigError naming the field."""
    keys = obs_keys(run)
    joint_names = api.run_features(run).joint_names
    if not isinstance(obs, dict):
        raise ConfigError(f"{where}: expected a map with keys {', '.join(keys)}, got {type(obs).__name__}")
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ConfigError(f"{where}: missing key {', '.join(missing)}")
    extra = sorted(str(k) for k in obs if k not in keys)
    if extra:
        raise ConfigError(f"{where}: unknown key {', '.join(extra)} (expected {', '.join(keys)})")
    for c in spec_cameras(run.spec):
        cam, H, W = c.name, c.height, c.width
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
        bad = [joint_names[i] if i < len(joint_names) else str(i) for i in np.flatnonzero(~np.isfinite(q))]
        raise ConfigError(f"{where}.qpos: non-finite value for joint {', '.join(bad)}")
    t = obs["timestep"]
    if isinstance(t, np.ndarray) and t.shape == ():
        t = t.item()
    if isinstance(t, bool) or not isinstance(t, (Integral, Real)) or not math.isfinite(t) or t < 0:
        raise ConfigError(f"{where}.timestep: expected S_t, a finite number >= 0, got {t!r}")
    out = {**{c: obs[c] for c in keys[:-2]}, "qpos": q, "timestep": t}
    api.check_obs_window(run, out, where)  # the image sizes against the run's cameras
    return out


class Session:
    """reset(seed, allow_jump) starts an episode (empty history, sampling key PRNGKey(seed));
    observe(obs) adds a frame; act(obs) adds it and returns the actions [n, 7] (joint units),
    clamped (module doc). `last` holds the last act's S_t, lambda (the sampler's: 0 for dp and ACT),
    policy latency (ms) and how many action values the clamps changed."""

    def __init__(self, run: api.LoadedRun, seed: int = 0):
        self.run = run
        self.limits = Limits(run)
        self.reset(seed)

    def reset(self, seed: int = 0, allow_jump: bool = False) -> None:
        self.runner = api.PolicyRunner(self.run, jax.random.PRNGKey(int(seed)))
        self.seed = int(seed)
        self.allow_jump = bool(allow_jump)
        self.last: dict = {}
        self.sent: tuple[float, np.ndarray] | None = None  # the last act's S_t and clamped actions

    def observe(self, obs) -> None:
        self.runner.observe(check_observation(self.run, obs))

    def act(self, obs) -> np.ndarray:
        o = check_observation(self.run, obs)
        a = np.asarray(self.runner.act(o), np.float32)
        qpos = np.asarray(o["qpos"], np.float32)
        names = api.run_features(self.run).action_names
        if self.sent is None and a.shape[-1] != qpos.shape[-1]:  # actions of other joints than qpos
            before = a[0]
        elif self.sent is None:  # the episode's first actions: from where the robot is
            jump = np.abs(a[0] - qpos)
            if not self.allow_jump and jump.max() > self.limits.first_max_jump:
                j = int(np.argmax(jump))
                raise JumpRefused(f"the episode's first action moves joint {names[j]} by {jump[j]:.3f} "
                                  f"from qpos (serve.first_action_max_jump={self.limits.first_max_jump:g}); "
                                  f"bring the robot near the start pose or reset with allow_jump")
            before = qpos
        else:  # from the previous chunk's action for the step before this chunk's first
            t0, prev = self.sent
            k = int(round(o["timestep"] - t0)) - 1
            before = prev[k] if 0 <= k < len(prev) else prev[-1]
        out, n_clamped = self.limits.clamp(a, before)
        self.sent = (float(o["timestep"]), out)
        lam = self.runner.info.get("lambda")
        self.last = {"timestep": o["timestep"], "lambda": None if lam is None else float(lam),
                     "policy_ms": float(self.runner.info["latency_ms"]), "clamped": n_clamped}
        return out
