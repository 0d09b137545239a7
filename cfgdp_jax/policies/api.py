"""Running a trained policy: `load_policy(run_dir)` for one robot, `make_batched_act` for many.

    runner = load_policy("runs/cfgdp-cpu-seed0")
    runner.reset()
    actions = runner.act({"head": img, "wrist": img, "qpos": q, "timestep": t})   # [T_a, A]

Observations are raw: one uint8 [H, W, 3] image per camera of the run's features (the
simulator's: head, wrist); qpos float [J] (joint units); timestep int S_t. Actions [n, A] come
back in joint units. The runner keeps the last T_o observations; its window, the executed
slice of a chunk and the execution mode (n = T_a for chunk execution, 1 for ACT's temporal
ensembling) are policies/executor.py's, which the closed loop uses too.

The guidance schedule (diffusion/guidance.Guidance) is resolved once from the run's config
(`LoadedRun.guidance`) and passed to the jitted functions as an argument: `with_overrides`
changes it (and any other inference setting) without reloading the checkpoint, and a new
lambda_max, S_t0 or tau compiles nothing.
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import checkpoint
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import Config, ConfigError
from cfgdp_jax.diffusion.guidance import Guidance, guidance_from_config
from cfgdp_jax.policies import executor, make_policy
from cfgdp_jax.policies import normalizer as norm_lib
from cfgdp_jax.policies.observation import cast_params, compute_dtype
from cfgdp_jax.data.features import RobotFeatures, config_features, is_simulator
from cfgdp_jax.policies.base import DataSpec, Policy, spec_cameras


class LoadedRun(NamedTuple):
    """A trained policy: config, Policy functions, parameters (EMA or raw), normaliser, spec,
    the guidance schedule it samples with (resolved once from cfg.policy), and the mean train
    episode length S_t0 was resolved from and the training data's control rate (rows per second;
    None in checkpoints that predate them)."""

    cfg: Config
    policy: Policy
    params: Any
    normalizer: norm_lib.Normalizer
    spec: DataSpec
    step: int
    path: Path
    guidance: Guidance
    train_episode_length: float | None = None
    data_control_hz: float | None = None
    features: RobotFeatures | None = None  # the training data's (None: the simulator's, run_features)


def run_features(run: "LoadedRun") -> RobotFeatures:
    """The features of the data a run was trained on: the checkpoint's, or, for a checkpoint
    from before them, the simulator's at the run's config."""
    return run.features if run.features is not None else config_features(run.cfg)


def load_run(run_dir: str | Path, *, use_ema: bool = True, checkpoint_path: str | Path | None = None,
             overrides: Sequence[str] = ()) -> LoadedRun:
    """Read the newest (or the given) checkpoint of a run, then apply `overrides` (inference
    settings, with_overrides). Never unpickles."""
    run_dir = Path(run_dir)
    path = Path(checkpoint_path) if checkpoint_path else checkpoint.latest_checkpoint(run_dir / "checkpoints")
    if path is None:
        raise ConfigError(f"{run_dir}: no checkpoints (train it first: cfgdp train --run {run_dir})")
    arrays, meta = checkpoint.read_checkpoint(path)
    try:
        cfg = config_lib.from_dict(config_lib.with_settings_added_later(meta["config"]))
        cfg.validate()
        # checkpoints written before S_t0 moved to the config carry it in the spec too
        spec = DataSpec(**{k: v for k, v in meta["spec"].items() if k in DataSpec._fields and k != "cameras"})
        norm = norm_lib.from_dict(meta["normalizer"], where=f"{path}: normalizer")
        features = (RobotFeatures.from_json(meta["features"], where=f"{path}: features")
                    if meta.get("features") is not None else None)
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{path}: incomplete checkpoint metadata ({e!r})") from None
    if features is not None:
        spec = spec._replace(cameras=tuple(features.cameras))
    if features is None and (norm.image_height, norm.image_width) != (cfg.sim.image_height, cfg.sim.image_width):
        raise ConfigError(f"{path}: normaliser image size {norm.image_height}x{norm.image_width} "
                          f"differs from sim.image_height x sim.image_width in its config")
    policy = make_policy(cfg, spec)
    template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    prefix = "ema/" if use_ema and cfg.train.use_ema else "params/"
    params = checkpoint.unflatten_into(template, arrays, prefix=prefix, where=str(path))
    params = inference_params(cfg, jax.tree_util.tree_map(jnp.asarray, params))
    length, hz = meta.get("train_episode_length"), meta.get("data_control_hz")
    run = LoadedRun(cfg, policy, params, norm, spec, int(meta["step"]), path,
                    guidance_from_config(cfg.policy), None if length is None else float(length),
                    None if hz is None else float(hz), features)
    return with_overrides(run, overrides)


def with_overrides(run: LoadedRun, overrides: Sequence[str] = ()) -> LoadedRun:
    """`run` with `key=value` overrides applied to its config, in memory (no reload).

    Only settings that do not shape what the run learned may change (config.is_training_setting
    refuses the others, naming the field). Guidance settings (config.GUIDANCE_SETTINGS) give a
    new `guidance` and keep the Policy, so its compiled functions are reused; other inference
    settings rebuild the Policy (its parameters must still fit). policy.s_t0_fraction alone
    sets S_t0 = s_t0_fraction x the run's mean train episode length."""
    overrides = list(overrides or [])
    if not overrides:
        return run
    named = config_lib.override_paths(run.cfg, overrides)
    cfg = config_lib.apply_overrides(run.cfg, overrides)
    if "policy.s_t0_fraction" in named and "policy.s_t0" not in named:
        if run.train_episode_length is None:
            raise ConfigError(f"policy.s_t0_fraction: {run.path} does not record the mean train episode "
                              f"length S_t0 was resolved from; give policy.s_t0 (steps) instead")
        cfg = config_lib.apply_overrides(
            cfg, {"policy.s_t0": cfg.policy.s_t0_fraction * run.train_episode_length})
    cfg.validate()
    old, new = config_lib.to_dict(run.cfg), config_lib.to_dict(cfg)
    changed = config_lib.config_diff(old, new)
    for f in changed:
        if config_lib.is_training_setting(f):
            sec, name = f.split(".")
            raise ConfigError(f"{f}: a training setting, cannot be changed at evaluation time (the run "
                              f"was trained with {old[sec][name]!r}); evaluation takes inference "
                              f"settings ({', '.join(config_lib.INFERENCE_SETTINGS)}) and the task's sim.*")
    policy = run.policy
    if any(f.split(".")[0] in ("policy", *config_lib.policy_sections()) and f not in config_lib.GUIDANCE_SETTINGS
           for f in changed):
        policy = make_policy(cfg, run.spec)
        template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
        same = jax.tree_util.tree_structure(template) == jax.tree_util.tree_structure(run.params) and all(
            a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(template),
                                               jax.tree_util.tree_leaves(run.params)))
        if not same:
            raise ConfigError(f"overrides {' '.join(overrides)}: change the model's shapes; only inference "
                              f"settings can be overridden at evaluation time")
    return run._replace(cfg=cfg, policy=policy, guidance=guidance_from_config(cfg.policy))


def inference_params(cfg, params):
    """Parameters as the sampler uses them: cast once to policy.compute_dtype for the policies
    that sample in it (PolicyEntry.compute_dtype: the diffusion policies; bf16 halves the weight
    traffic of every denoising step); unchanged otherwise."""
    if not config_lib.policy_entry(cfg.policy.name).compute_dtype or cfg.policy.compute_dtype == "float32":
        return params
    return cast_params(params, compute_dtype(cfg.policy))


def check_obs_window(run: LoadedRun, obs: dict, where: str = "observation") -> None:
    """Raise ConfigError naming the field when an observation (window) does not fit the run:
    one image per camera of the run's features at its stored size, qpos of its joints."""
    for c in spec_cameras(run.spec):
        if c.name not in obs:
            raise ConfigError(f"{where}: missing field {c.name} (the run's cameras: "
                              f"{', '.join(x.name for x in spec_cameras(run.spec))})")
        shape = np.shape(obs[c.name])
        if tuple(shape[-3:-1]) != (c.height, c.width) or shape[-1:] != (3,):
            sim = " (sim.image_height x sim.image_width)" if is_simulator(run_features(run)) else ""
            raise ConfigError(f"{where}.{c.name}: image is {'x'.join(map(str, shape[-3:]))} but the "
                              f"policy was trained on {c.height}x{c.width}x3 (RGB) images of camera {c.name}{sim}")
    for k in ("qpos", "timestep"):
        if k not in obs:
            raise ConfigError(f"{where}: missing field {k}")
    if np.shape(obs["qpos"])[-1] != run.spec.qpos_dim:
        raise ConfigError(f"{where}.qpos: has {np.shape(obs['qpos'])[-1]} values, expected {run.spec.qpos_dim}")


def make_batched_act(run: LoadedRun) -> Callable:
    """fn(params, obs_window_batch, key, guidance) -> (actions [B, T_a, 7] joint units, lam [B]
    the guidance factor used), one jitted program of its own (batched_act shares it).

    obs_window_batch (raw): head, wrist uint8 [B, T_o, H, W, 3]; qpos float [B, T_o, 7];
    timestep int or float [B, T_o]. guidance: a Guidance (run.guidance, or any other values:
    traced, so they compile nothing new).
    """
    return executor.chunk_act(run)


def program_key(run: LoadedRun) -> str:
    """What a run's compiled inference programs depend on: the policy's architecture and
    sampler (policy.* but the guidance values, the policy sections such as act.*) and its
    DataSpec. Runs with equal keys (the same recipe on other demos, other seeds, other guidance
    values) run the same programs with their own parameters and normalisers."""
    d = config_lib.to_dict(run.cfg)
    policy = {k: v for k, v in d["policy"].items() if f"policy.{k}" not in config_lib.GUIDANCE_SETTINGS}
    sections = [d.get(sec) for sec in config_lib.policy_sections()]
    return json.dumps([policy, *sections, run.spec._asdict()], sort_keys=True, default=str)


_SHARED: dict = {}


def shared_fn(run: LoadedRun, name: str, make: Callable[[], Any]) -> Any:
    """make() once per program_key and name: the runners of one run (e.g. one per connection
    of `cfgdp serve`), the same run with other guidance values (with_overrides) and runs of
    one recipe (seeds, the control's demos) share their jitted functions, so they compile
    nothing new. What make() returns must take the parameters, normaliser and guidance as
    arguments: the first run's Policy serves the others (equal keys, equal functions)."""
    key = (program_key(run), name)
    if key not in _SHARED:
        _SHARED[key] = make()
    return _SHARED[key]


def batched_act(run: LoadedRun) -> Callable:
    """make_batched_act(run), its jitted program shared (shared_fn)."""
    return executor.chunk_act(run, shared_fn)


def batched_ensemble_step(run: LoadedRun) -> tuple[Callable, Callable]:
    """executor.ensemble_program(run), its program shared (shared_fn), the run's normaliser
    bound: (init_fn(B), step_fn(params, obs_window_batch, ens, key, guidance))."""
    return executor.ensemble_step(run, shared_fn)


def batched_step(run: LoadedRun) -> executor.Step:
    """executor.make_step(run), its programs shared (shared_fn): the run's execution over B
    environments, whatever its mode."""
    return executor.make_step(run, shared_fn)


class PolicyRunner:
    """Stateful wrapper for closed-loop control of ONE robot (evaluation, demos, ROS later).

    act(observation) returns the actions to execute now, [n, 7] joint units (n = T_a for
    chunk execution, 1 for temporal ensembling: executor.exec_steps). `info` holds the last
    call's latency (ms) and the guidance lambda the sampler used. Call c samples with
    fold_in(key, c).
    """

    def __init__(self, run: LoadedRun, key: jax.Array | None = None):
        self.run = run
        self.step = batched_step(run)  # ConfigError for an execution mode of no executor
        self._key = key if key is not None else jax.random.PRNGKey(0)
        self.history: deque = deque(maxlen=run.policy.obs_horizon)
        self.reset()

    def reset(self) -> None:
        self.history.clear()
        self._state = self.step.init(1)
        self._calls = 0
        self.info: dict = {}

    def observe(self, observation: dict) -> None:
        """Add an observation to the history without acting: the frames a chunk's open-loop steps
        produce, so that the next act's window holds the last T_o consecutive frames (as the
        training windows and evaluation's closed loop) rather than the last T_o act calls'."""
        check_obs_window(self.run, observation)
        obs = {c.name: np.asarray(observation[c.name], np.uint8) for c in spec_cameras(self.run.spec)}
        obs.update(qpos=np.asarray(observation["qpos"], np.float32).reshape(-1),
                   timestep=np.float32(observation["timestep"]))
        self.history.append(obs)

    def window(self) -> dict:
        """The observation window of the last observation (executor.stack_window: the first
        observation repeated in front while there are fewer than T_o)."""
        return executor.stack_window(list(self.history), self.run.policy.obs_horizon)

    def act(self, observation: dict) -> np.ndarray:
        self.observe(observation)
        batch = {k: v[None] for k, v in self.window().items()}
        key = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        t = time.perf_counter()
        self._state, out, lam = self.step.act(self.run.params, batch, self._state, key, self.run.guidance)
        out = np.asarray(out)[0]
        self.info = {"latency_ms": (time.perf_counter() - t) * 1e3, "lambda": float(lam[0])}
        return out


def load_policy(run_dir: str | Path, *, use_ema: bool = True, key: jax.Array | None = None) -> PolicyRunner:
    """A PolicyRunner for the newest checkpoint of `run_dir` (EMA parameters by default)."""
    return PolicyRunner(load_run(run_dir, use_ema=use_ema), key)


def check_dataset(run: LoadedRun, dataset, where: str = "dataset") -> None:
    """ConfigError naming the field when `dataset`'s features (joints, cameras, image sizes) do
    not match the run's training data (e.g. evaluating a 64x64 run on a 96x96 dataset)."""
    if dataset.features is not None and run.features is not None:
        diff = dataset.features.differences(run.features)
        diff = [d for d in diff if not d.startswith("control_hz")]
        if diff:
            raise ConfigError(f"{where}: its features differ from those {run.path} was trained on "
                              f"({'; '.join(diff)}; 'here' the dataset, 'there' the run)")
        return
    h, w = dataset.image_shape
    if (h, w) != (run.normalizer.image_height, run.normalizer.image_width):
        raise ConfigError(f"{where}: images are {h}x{w} but {run.path} was trained on "
                          f"sim.image_height x sim.image_width = {run.normalizer.image_height}x"
                          f"{run.normalizer.image_width}")
