"""Running a trained policy: `load_policy(run_dir)` for one robot, `make_batched_act` for many.

    runner = load_policy("runs/cfgdp-cpu-seed0")
    runner.reset()
    actions = runner.act({"head": img, "wrist": img, "qpos": q, "timestep": t})   # [T_a, 7]

Observations are raw: head, wrist uint8 [H, W, 3]; qpos float [7] (joint units); timestep int
S_t. Actions come back in joint units. The runner keeps the last T_o observations (at reset
the first observation is repeated, matching the training windows' padding).

Execution modes (base.Policy.execution) pick an executor from EXECUTORS:
  "chunk"  (diffusion policies): every `act` call samples a chunk and returns the T_a actions
           chunk[T_o-1 : T_o-1+T_a] to execute open loop before the next call.
  others   (e.g. ACT's "temporal_ensemble"): registered with `register_executor(mode, factory)`;
           factory(run, key) -> an object with reset() and act(obs_window) -> [n, 7] actions
           (n = 1 for temporal ensembling: call act every step).
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import config as C
from cfgdp_jax.config import Config, ConfigError
from cfgdp_jax.policies import make_policy
from cfgdp_jax.policies import normalizer as nz
from cfgdp_jax.policies import observation as ob
from cfgdp_jax.policies.base import DataSpec, Policy
from cfgdp_jax.training import checkpoint as ck


class LoadedRun(NamedTuple):
    """A trained policy: config, Policy functions, parameters (EMA or raw), normaliser, spec."""

    cfg: Config
    policy: Policy
    params: Any
    normalizer: nz.Normalizer
    spec: DataSpec
    step: int
    path: Path


def load_run(run_dir: str | Path, *, use_ema: bool = True, checkpoint: str | Path | None = None) -> LoadedRun:
    """Read the newest (or the given) checkpoint of a run. Never unpickles."""
    run_dir = Path(run_dir)
    path = Path(checkpoint) if checkpoint else ck.latest_checkpoint(run_dir / "checkpoints")
    if path is None:
        raise ConfigError(f"{run_dir}: no checkpoints (train it first: cfgdp train --run {run_dir})")
    arrays, meta = ck.read_checkpoint(path)
    try:
        cfg = C.from_dict(meta["config"])
        cfg.validate()
        spec = DataSpec(**meta["spec"])
        norm = nz.from_dict(meta["normalizer"], where=f"{path}: normalizer")
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{path}: incomplete checkpoint metadata ({e!r})") from None
    if (norm.image_height, norm.image_width) != (cfg.sim.image_height, cfg.sim.image_width):
        raise ConfigError(f"{path}: normaliser image size {norm.image_height}x{norm.image_width} "
                          f"differs from sim.image_height x sim.image_width in its config")
    policy = make_policy(cfg, spec)
    template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    prefix = "ema/" if use_ema and cfg.train.use_ema else "params/"
    params = ck.unflatten_into(template, arrays, prefix=prefix, where=str(path))
    params = inference_params(cfg, jax.tree_util.tree_map(jnp.asarray, params))
    return LoadedRun(cfg, policy, params, norm, spec, int(meta["step"]), path)


def inference_params(cfg, params):
    """Parameters as the sampler uses them: cast once to policy.compute_dtype for the diffusion
    policies (bf16 halves the weight traffic of every denoising step); unchanged otherwise."""
    if cfg.policy.name == "act" or cfg.policy.compute_dtype == "float32":
        return params
    return ob.cast_params(params, ob.compute_dtype(cfg.policy))


def check_obs_window(run: LoadedRun, obs: dict, where: str = "observation") -> None:
    """Raise ConfigError naming the field when an observation (window) does not fit the run."""
    for cam in ("head", "wrist"):
        if cam not in obs:
            raise ConfigError(f"{where}: missing field {cam}")
        nz.check_image_size(run.normalizer, np.shape(obs[cam]), f"{where}.{cam}")
    for k in ("qpos", "timestep"):
        if k not in obs:
            raise ConfigError(f"{where}: missing field {k}")
    if np.shape(obs["qpos"])[-1] != run.spec.qpos_dim:
        raise ConfigError(f"{where}.qpos: has {np.shape(obs['qpos'])[-1]} values, expected {run.spec.qpos_dim}")


def _normalize_obs(run: LoadedRun, w: dict) -> dict:
    return {"head": nz.normalize_image(w["head"]), "wrist": nz.normalize_image(w["wrist"]),
            "qpos": nz.normalize_qpos(run.normalizer, jnp.asarray(w["qpos"], jnp.float32)),
            "timestep": jnp.asarray(w["timestep"], jnp.float32)}


def make_batched_act(run: LoadedRun, *, lam: bool = False) -> Callable:
    """Jitted fn(params, obs_window_batch, key) -> actions [B, T_a, 7] in joint units.

    obs_window_batch (raw): head, wrist uint8 [B, T_o, H, W, 3]; qpos float [B, T_o, 7];
    timestep int or float [B, T_o]. With lam=True the function takes a 4th argument, lambda [B]
    (or a scalar), for CFG policies (e.g. the lambda_max ablation); else the configured lambda.
    """
    pol = run.policy
    t0 = pol.obs_horizon - 1
    ta = pol.action_horizon

    def post(chunk):
        return nz.unnormalize_action(run.normalizer, chunk[:, t0:t0 + ta])

    if lam:
        if pol.sample_lambda is None:
            raise ConfigError(f"policy.name={pol.name!r}: has no guidance factor to set")

        def act_lam(params, w, key, lam_value):
            return post(pol.sample_lambda(params, _normalize_obs(run, w), key, lam_value))

        return jax.jit(act_lam)

    def act(params, w, key):
        return post(pol.sample(params, _normalize_obs(run, w), key))

    return jax.jit(act)


_SHARED: dict = {}


def shared_fn(run: LoadedRun, name: str, make: Callable[[], Any]) -> Any:
    """make() once per LoadedRun and name: the runners of one run (e.g. one per connection of
    `cfgdp serve`) share their jitted functions, so a new runner compiles nothing."""
    hit = _SHARED.get((id(run), name))
    if hit is not None and hit[0] is run:
        return hit[1]
    fn = make()
    _SHARED[(id(run), name)] = (run, fn)  # keeps run alive so its id is not reused
    return fn


class ChunkExecutor:
    """Diffusion-policy execution: one sampled chunk per call, T_a actions returned."""

    def __init__(self, run: LoadedRun, key: jax.Array):
        self.run = run
        self._act = shared_fn(run, "batched_act", lambda: make_batched_act(run))
        self._key = key
        self._calls = 0
        self.last_lambda: float | None = None

    def reset(self) -> None:
        self._calls = 0

    def act(self, window: dict) -> np.ndarray:
        k = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        batch = {n: np.asarray(v)[None] for n, v in window.items()}
        out = np.asarray(self._act(self.run.params, batch, k))[0]
        if self.run.policy.guidance is not None:
            obs = {"timestep": jnp.asarray(batch["timestep"], jnp.float32)}
            self.last_lambda = float(self.run.policy.guidance(obs)[0])
        return out


EXECUTORS: dict[str, Callable[[LoadedRun, jax.Array], Any]] = {"chunk": ChunkExecutor}


def register_executor(mode: str, factory: Callable[[LoadedRun, jax.Array], Any]) -> None:
    """Make execution mode `mode` available to PolicyRunner (ACT registers "temporal_ensemble")."""
    EXECUTORS[mode] = factory


class PolicyRunner:
    """Stateful wrapper for closed-loop control of ONE robot (evaluation, demos, ROS later).

    act(observation) returns the actions to execute now, [n, 7] joint units (n = T_a for
    chunk execution). `info` holds the last call's latency (ms) and guidance lambda.
    """

    def __init__(self, run: LoadedRun, key: jax.Array | None = None):
        self.run = run
        mode = run.policy.execution
        if mode not in EXECUTORS:
            if mode == "temporal_ensemble":  # lives with ACT; importing it registers the executor
                import importlib
                importlib.import_module("cfgdp_jax.policies.ensembling")
            if mode not in EXECUTORS:
                raise ConfigError(f"policy {run.policy.name!r}: execution mode {mode!r} has no executor")
        self.executor = EXECUTORS[mode](run, key if key is not None else jax.random.PRNGKey(0))
        self.history: deque = deque(maxlen=run.policy.obs_horizon)
        self.info: dict = {}

    def reset(self) -> None:
        self.history.clear()
        self.executor.reset()
        self.info = {}

    def observe(self, observation: dict) -> None:
        """Add an observation to the history without acting: the frames a chunk's open-loop steps
        produce, so that the next act's window holds the last T_o consecutive frames (as the
        training windows and evaluation's closed loop) rather than the last T_o act calls'."""
        check_obs_window(self.run, observation)
        obs = {"head": np.asarray(observation["head"], np.uint8),
               "wrist": np.asarray(observation["wrist"], np.uint8),
               "qpos": np.asarray(observation["qpos"], np.float32).reshape(-1),
               "timestep": np.float32(observation["timestep"])}
        if not self.history:
            for _ in range(self.history.maxlen):  # pad by repeating the first observation
                self.history.append(obs)
        else:
            self.history.append(obs)

    def act(self, observation: dict) -> np.ndarray:
        self.observe(observation)
        obs = self.history[-1]
        window = {k: np.stack([o[k] for o in self.history]) for k in obs}
        t = time.perf_counter()
        out = self.executor.act(window)
        self.info = {"latency_ms": (time.perf_counter() - t) * 1e3,
                     "lambda": getattr(self.executor, "last_lambda", None)}
        return out


def load_policy(run_dir: str | Path, *, use_ema: bool = True, key: jax.Array | None = None) -> PolicyRunner:
    """A PolicyRunner for the newest checkpoint of `run_dir` (EMA parameters by default)."""
    return PolicyRunner(load_run(run_dir, use_ema=use_ema), key)


def check_dataset(run: LoadedRun, dataset, where: str = "dataset") -> None:
    """ConfigError naming the field when `dataset`'s images do not match the run's training size
    (e.g. evaluating a 64x64 run on a 96x96 dataset)."""
    h, w = dataset.image_shape
    if (h, w) != (run.normalizer.image_height, run.normalizer.image_width):
        raise ConfigError(f"{where}: images are {h}x{w} but {run.path} was trained on "
                          f"sim.image_height x sim.image_width = {run.normalizer.image_height}x"
                          f"{run.normalizer.image_width}")
