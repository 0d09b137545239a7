"""Training: `make_train(cfg, dataset)` (pure, jitted) and the `cfgdp train` command.

    cfgdp train --policy cfgdp --config cpu --data data/screw --run runs/NAME --seed 0 [key=value ...]

A run directory holds:
    config.json        the resolved config (S_t0 filled in from the train split)
    normalizer.json    the fitted normaliser (also inside every checkpoint)
    data.json          the data it was trained on (data/dataset.py data_fingerprint): a resume or
                       a reuse on other data is refused
    checkpoints/       ckpt_<step>.npz: params, EMA params, optimiser state, PRNG key + JSON meta
    metrics.jsonl      one row per log / validation: step, loss, lr, grad_norm, val_loss,
                       val_action_mse (and ACT's val_loss_eval: the loss without dropout), time
    loss_curve.png     training and validation loss against step
    tensorboard/, wandb/   train.tracker's copy of the rows and, at each validation, of the
                       loss curve (cfgdp_jax/tracking.py)
Running the same command again resumes from the newest checkpoint. The data order and every
random draw are pure functions of (seed, step): step s uses fold_in(PRNGKey(seed), s), so an
interrupted and resumed run ends with the same parameters as an uninterrupted one.

Several processes (train.distributed, train.processes, train.data_shards; docs/distributed.md):
each process holds the episodes of its data shards (load_training_data, data_share), gathers
its part of every batch (make_train_sharded) and process 0 alone writes the run directory.

Exit codes: 0 done; 2 bad setting or data (ConfigError / EpisodeError, raised to the CLI);
3 non-finite loss or parameters (training stops, the last good checkpoint is kept).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import checkpoint, distributed, fileio, tracking
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import Config, ConfigError
from cfgdp_jax.data.dataset import episode_files, load_dataset, shard_blocks
from cfgdp_jax.data.features import RobotFeatures, config_features, is_simulator
from cfgdp_jax.data.windows import build_window_index, gather_windows, sample_rows
from cfgdp_jax.diffusion.guidance import Guidance, guidance_from_config
from cfgdp_jax.optim.adamw import adamw
from cfgdp_jax.optim.ema import ema_decay, ema_init, ema_update
from cfgdp_jax.optim.schedules import linear_warmup, warmup_cosine
from cfgdp_jax.policies import make_policy
from cfgdp_jax.policies import normalizer as norm_lib
from cfgdp_jax.policies.base import DataSpec, Policy, spec_from_features, spec_json
from cfgdp_jax.policies.executor import executed_slice
from cfgdp_jax.training.plots import plot_loss_curve
from cfgdp_jax.training.sharding import Placement, make_placement

_log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_NONFINITE = 3

# Test hooks (environment variables, read once): slow every step down (so a test can kill a run
# between checkpoints) / pretend the loss became NaN from the given step on.
_HOOK_DELAY_S = float(os.environ.get("CFGDP_TEST_STEP_DELAY_S", "0") or 0)
_HOOK_NAN_AT = int(os.environ.get("CFGDP_TEST_NAN_AT_STEP", "0") or 0)

# XLA options of the training computations (the step and the validation): the new fusion
# emitters, which the MJX physics runs without (XLA_FLAGS, cfgdp_jax/cli.py), are ~6 % faster
# here on the CPU (docs/policies.md, "Training speed"). CPU only: other backends get none.
_CPU_TRAIN_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": True}


def train_compiler_options() -> dict | None:
    return _CPU_TRAIN_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None


class TrainFns(NamedTuple):
    """What make_train returns.

    init_state() -> state {'params', 'ema', 'opt', 'step' int32, 'key' uint32[2]}
    train_step(state, data) -> (state, metrics {'loss', 'lr', 'grad_norm'}); jitted, donates state
    eval_fn(params, data) -> {'val_loss', 'val_action_mse'} on fixed validation windows; jitted;
        for a policy with an eval_loss (ACT) also 'val_loss_eval', the loss in evaluation mode
    data: device-resident arrays (frames, normalised qpos / action, window index tables),
        replicated on every device of `placement`
    placement: the device mesh (training/sharding.py): state and data replicated, the batch
        split over the devices inside train_step
    guidance: the run's guidance schedule (eval_fn samples with it)
    train_episode_length: the mean train episode length S_t0 is resolved from (steps)
    data_control_hz: the control rate of the data (rows per second; data_control_hz())
    """

    init_state: Callable[[], dict]
    train_step: Callable[[dict, dict], tuple[dict, dict]]
    eval_fn: Callable[[Any, dict], dict] | None
    data: dict
    policy: Policy
    spec: DataSpec
    normalizer: norm_lib.Normalizer
    cfg: Config
    placement: Placement
    guidance: Guidance
    train_episode_length: float
    data_control_hz: float | None = None
    features: RobotFeatures | None = None  # the data's (data/features.py); the checkpoint stores them
    # data shards (make_train_sharded): local_batch(data, step) -> the global batch of the step,
    # which train_step(state, batch) then takes in place of the data
    local_batch: Callable[[dict, int], dict] | None = None


# ----------------------------------------------------------------------------------------------
# Resolving a config against a dataset
# ----------------------------------------------------------------------------------------------


def check_image_size(cfg: Config, dataset, where: str = "dataset") -> None:
    """The simulator's data must have the config's image size (sim.image_height x width: the
    closed loop renders at it); another robot's cameras have the sizes its features declare."""
    if dataset.features is not None and not is_simulator(dataset.features):
        return
    h, w = dataset.image_shape
    if (h, w) != (cfg.sim.image_height, cfg.sim.image_width):
        raise ConfigError(f"sim.image_height x sim.image_width = {cfg.sim.image_height}x"
                          f"{cfg.sim.image_width}, but {where} has {h}x{w} images (set "
                          f"image_height={h} image_width={w}, or use matching data)")


def check_task(cfg: Config, dataset, where: str = "dataset") -> None:
    """The data must be of the config's task (sim.task: the closed loop runs it)."""
    if dataset.task != cfg.sim.task:
        raise ConfigError(f"sim.task={cfg.sim.task!r}, but {where} holds episodes of task {dataset.task!r} "
                          f"(set sim.task={dataset.task}, or use matching data)")


def check_cycles(cfg: Config, dataset, where: str = "dataset") -> None:
    """The data's K (its episodes' meta required_cycles, as `cfgdp demos` wrote them with
    sim.cycles) must be sim.cycles: the closed loop scores against it. Episodes without it (an
    import) pass."""
    ks = sorted({int(m["required_cycles"]) for m in dataset.meta
                 if isinstance(m, dict) and m.get("required_cycles") is not None})
    if ks and ks != [int(cfg.sim.cycles)]:
        d = (getattr(dataset, "fingerprint", None) or {}).get("directory")
        if d and (Path(d) / "dataset.json").exists():
            where = str(Path(d) / "dataset.json")
        raise ConfigError(f"sim.cycles={cfg.sim.cycles}, but {where} holds episodes of K = "
                          f"{', '.join(map(str, ks))} (required_cycles) (set sim.cycles={ks[0]}, or use matching data)")


def data_control_hz(cfg: Config, dataset) -> float:
    """Rows per second of the dataset's episodes: an import's resampling rate (each episode's
    meta.resample.control_hz, data/importers), else the simulator's (cfg.sim.control_hz: the
    scripted demos are written at it). ConfigError when the episodes disagree."""
    rates = {float(m["resample"]["control_hz"]) for m in dataset.meta
             if isinstance(m.get("resample"), dict) and "control_hz" in m["resample"]}
    if len(rates) > 1:
        raise ConfigError(f"dataset: episodes resampled at different control rates ({sorted(rates)} Hz); "
                          f"import them again with one control_hz")
    if rates and dataset.features is not None and abs(dataset.features.control_hz - min(rates)) < 1e-6 * min(rates):
        return dataset.features.control_hz  # the rate as declared (30, not 1e9 / 33_333_333 ns)
    return rates.pop() if rates else float(cfg.sim.control_hz)


def train_episode_length(dataset) -> float:
    """The mean length (steps) of the dataset's train episodes: what S_t0 is a fraction of."""
    tr = dataset.train_episodes()
    if len(tr) == 0:
        raise ConfigError("dataset has no train episodes (data.val_fraction too large?)")
    return float(np.mean(dataset.episode_lengths[tr]))


def resolve_config(cfg: Config, dataset, *, mean_length: float | None = None) -> Config:
    """Fill policy.s_t0 from the train split (s_t0_fraction x mean train episode length;
    mean_length: that length, when `dataset` is one process's share of the data)."""
    check_image_size(cfg, dataset)
    check_task(cfg, dataset)
    check_cycles(cfg, dataset)
    if cfg.policy.s_t0 is None:
        length = train_episode_length(dataset) if mean_length is None else mean_length
        cfg = config_lib.apply_overrides(cfg, {"policy.s_t0": cfg.policy.s_t0_fraction * length})
    cfg.validate()
    return cfg


def data_spec(cfg: Config, features: RobotFeatures | None = None) -> DataSpec:
    """DataSpec of a config and the data's features (None: the simulator's at the config's size)."""
    return spec_from_features(features or config_features(cfg), float(cfg.sim.max_steps))


def fit_dataset_normalizer(dataset) -> norm_lib.Normalizer:
    rows = np.concatenate([np.arange(dataset.episode_slice(e).start, dataset.episode_slice(e).stop)
                           for e in dataset.train_episodes()])
    return norm_lib.fit_normalizer(dataset.qpos[rows], dataset.action[rows], dataset.image_shape,
                                   cameras=dataset.camera_names)


# ----------------------------------------------------------------------------------------------
# The pure training functions
# ----------------------------------------------------------------------------------------------


def make_train(cfg: Config, dataset, *, policy: Policy | None = None,
               normalizer: norm_lib.Normalizer | None = None) -> TrainFns:
    """Build the jitted training functions for a resolved config (resolve_config) and a Dataset."""
    check_image_size(cfg, dataset)
    pc, tc = cfg.policy, cfg.train
    features = dataset.features or config_features(cfg)
    spec = data_spec(cfg, features)
    guidance = guidance_from_config(pc)
    mean_length = train_episode_length(dataset)
    if policy is None:
        # one Policy (and so one set of compiled functions) per config, reused by later calls
        if len(_POLICIES) > 2 * _CACHE_SIZE:
            _POLICIES.clear()
        pkey = json.dumps([config_lib.to_json(cfg), features.to_json()])
        policy = _POLICIES.get(pkey) or make_policy(cfg, spec)
        _POLICIES[pkey] = policy
    norm = normalizer or fit_dataset_normalizer(dataset)
    hz = data_control_hz(cfg, dataset)
    pad_before, pad_after = pc.obs_horizon - 1, pc.action_horizon - 1
    idx = {s: build_window_index(dataset.episode_ends, dataset.split == s, horizon=pc.horizon,
                                 pad_before=pad_before, pad_after=pad_after) for s in ("train", "val")}
    if len(idx["train"]) == 0:
        raise ConfigError(f"policy.horizon={pc.horizon}: no training windows (episodes too short?)")
    place = make_placement(tc.devices, tc.batch_size)
    data = {
        **dataset.arrays(), "train_index": idx["train"],
    }
    n_val = len(idx["val"])
    if n_val:
        # fixed validation windows: spread over the whole val split, same every evaluation
        m = min(n_val, tc.val_batches * tc.batch_size)
        pick = np.linspace(0, n_val - 1, m).round().astype(np.int64)
        data["val_rows"] = idx["val"][pick]
    data = place.replicate({k: np.asarray(v) for k, v in data.items()})

    cache_key = json.dumps([config_lib.to_dict(cfg), norm_lib.to_dict(norm), n_val and int(data["val_rows"].shape[0]),
                            policy.name, [str(d) for d in place.mesh.devices.flat]], sort_keys=True)
    if cache_key in _COMPILED and policy is _COMPILED[cache_key][0]:
        _, init_j, step_j, eval_j = _COMPILED[cache_key]
        return TrainFns(init_j, step_j, eval_j, data, policy, spec, norm, cfg, place, guidance, mean_length, hz,
                        features)

    opt = _optimizer(tc)
    gather = lambda d, rows: norm_lib.normalize_batch(  # noqa: E731
        norm, gather_windows(d, rows, obs_horizon=pc.obs_horizon, horizon=pc.horizon))

    init_state = _initializer(policy, opt, tc)
    apply_batch = _batch_update(policy, opt, tc)

    def train_step(state: dict, d: dict) -> tuple[dict, dict]:
        step = state["step"]
        k_batch, k_loss = jax.random.split(jax.random.fold_in(state["key"], step))
        # the batch is split over the devices (a no-op on one); XLA all-reduces the gradients
        batch = place.constrain_batch(gather(d, sample_rows(d["train_index"], k_batch, tc.batch_size)))
        return apply_batch(state, batch, k_loss)

    eval_fn = None
    if n_val:
        eval_fn = jax.jit(_validation(policy, gather, guidance, pc, int(data["val_rows"].shape[0]),
                                      tc.batch_size, "val_rows"),
                          compiler_options=train_compiler_options())

    rep = place.replicated
    init_j = jax.jit(init_state, out_shardings=rep)
    step_j = jax.jit(train_step, donate_argnums=0, in_shardings=(rep, rep), out_shardings=(rep, rep),
                     compiler_options=train_compiler_options())
    while len(_COMPILED) >= _CACHE_SIZE:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[cache_key] = (policy, init_j, step_j, eval_fn)
    return TrainFns(init_state=init_j, train_step=step_j, eval_fn=eval_fn, data=data, policy=policy,
                    spec=spec, normalizer=norm, cfg=cfg, placement=place, guidance=guidance,
                    train_episode_length=mean_length, data_control_hz=hz, features=features)


def _optimizer(tc):
    schedule = (warmup_cosine(tc.lr, min(tc.warmup_steps, tc.num_steps), tc.num_steps)
                if tc.lr_schedule == "cosine" else linear_warmup(tc.lr, tc.warmup_steps))
    return adamw(schedule, b1=tc.betas[0], b2=tc.betas[1], eps=tc.adam_eps,
                 weight_decay=tc.weight_decay, clip_norm=tc.grad_clip or None)


def _state_key(seed: int):
    """The PRNG key of a training state: step s draws from fold_in(key, s)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), 0x7EA1)


def _initializer(policy: Policy, opt, tc) -> Callable[[], dict]:
    def init_state() -> dict:
        root = jax.random.PRNGKey(tc.seed)
        params = policy.init(jax.random.fold_in(root, 0x1A17))
        return {"params": params, "ema": ema_init(params), "opt": opt.init(params),
                "step": jnp.zeros((), jnp.int32), "key": _state_key(tc.seed)}

    return init_state


def _batch_update(policy: Policy, opt, tc) -> Callable:
    """(state, batch, loss key) -> (state, metrics): one optimiser step on a gathered batch."""

    def apply_batch(state: dict, batch: dict, k_loss) -> tuple[dict, dict]:
        step = state["step"]
        (loss, aux), grads = jax.value_and_grad(policy.loss, has_aux=True)(state["params"], batch, k_loss)
        params, opt_state, stats = opt.update(grads, state["opt"], state["params"])
        ema = (ema_update(state["ema"], params, ema_decay(step, power=tc.ema_power, max_value=tc.ema_max))
               if tc.use_ema else params)
        new = {"params": params, "ema": ema, "opt": opt_state, "step": step + 1, "key": state["key"]}
        return new, {"loss": loss, "lr": stats["lr"], "grad_norm": stats["grad_norm"]}

    return apply_batch


def _validation(policy: Policy, gather, guidance, pc, n_rows: int, batch_size: int, rows_name: str):
    """(params, data) -> {'val_loss', ['val_loss_eval'], 'val_action_mse'} over the n_rows fixed
    validation windows data[rows_name], in batches of about batch_size."""
    nb = max(1, n_rows // batch_size)
    bsz = n_rows // nb

    def eval_fn(params, d: dict) -> dict:
        rows = d[rows_name][: nb * bsz].reshape(nb, bsz, 3)
        ekey = jax.random.PRNGKey(0xE7A1)

        def one(i):
            b = gather(d, rows[i])
            out = {"val_loss": policy.loss(params, b, jax.random.fold_in(ekey, i))[0]}
            if policy.eval_loss is not None:
                out["val_loss_eval"] = policy.eval_loss(params, b)
            return out

        losses = jax.lax.map(one, jnp.arange(nb))  # {name: [nb]}
        b0 = gather(d, rows[0])
        obs = {k: v for k, v in b0.items() if k != "action"}
        pred, _ = policy.sample(params, obs, jax.random.fold_in(ekey, 0x5A), guidance)
        sl = executed_slice(pc.obs_horizon, pc.action_horizon)
        mse = jnp.mean(jnp.square(pred[:, sl] - b0["action"][:, sl]))
        return {**{k: jnp.mean(v) for k, v in losses.items()}, "val_action_mse": mse}

    eval_fn.windows = (nb * bsz, bsz)  # what the loss and the action MSE average over
    return eval_fn


# Compiled training functions of recent (config, normaliser) pairs: a resumed or repeated run in
# the same process (tests, sweeps) does not compile again. Data arrays are arguments, not
# constants, so only their shapes matter (part of the key).
_CACHE_SIZE = 12  # `cfgdp paper` warms up every config it trains first (nine in the whole paper)
_COMPILED: dict[str, tuple] = {}
_POLICIES: dict[str, Policy] = {}


# ----------------------------------------------------------------------------------------------
# Data shards: several processes, each holding only its share of the episodes
# ----------------------------------------------------------------------------------------------
#
# With S data shards (train.data_shards, or one per process), the episode files (sorted by name)
# are cut into S contiguous blocks (data/dataset.shard_blocks), each batch of B windows is S
# parts of B / S, part s drawn from block s's train windows with fold_in(k_batch, s), and the
# validation windows are picked per block and averaged over the blocks by window count. Process p
# of P holds blocks [p S / P, (p + 1) S / P) and gathers rows [p B / P, (p + 1) B / P) of the
# batch. The draws depend on S alone, so one process with train.data_shards=S trains exactly
# what P processes with S shards train (to float rounding of the all-reduce). S = 1 on one
# process is make_train above.


class DataShare(NamedTuple):
    """This process's part of the data (its shards' episodes) and what is needed of all of it."""

    dataset: Any  # Dataset of the episodes of this process's shards
    num_shards: int
    shard_ids: tuple[int, ...]  # this process's shards
    shard_episodes: tuple[np.ndarray, ...]  # per own shard: its episodes' indices in `dataset`
    train_episode_length: float  # the mean train episode length over all shards
    qpos_range: np.ndarray  # [2, D] min and max of qpos over every train frame of all shards
    action_range: np.ndarray  # [2, D] the same of the actions
    control_hz: float


def num_data_shards(tc) -> int:
    """S of train.data_shards (0: one per process); ConfigError when it does not fit."""
    n_proc = distributed.process_count()
    s = tc.data_shards or n_proc
    if s % n_proc:
        raise ConfigError(f"train.data_shards={tc.data_shards}: must be a multiple of the {n_proc} processes")
    if tc.batch_size % s:
        raise ConfigError(f"train.batch_size={tc.batch_size}: must be divisible by the {s} data shards")
    return s


def uses_data_shards(tc) -> bool:
    return distributed.process_count() > 1 or num_data_shards(tc) > 1


def own_shards(num_shards: int) -> range:
    per = num_shards // distributed.process_count()
    return range(distributed.process_index() * per, (distributed.process_index() + 1) * per)


def load_training_data(directory: str | os.PathLike, tc):
    """The Dataset `cfgdp train` trains on: the whole directory, or with data shards only the
    episode files of this process's shards (the others are never read)."""
    if not uses_data_shards(tc):
        return load_dataset(directory)
    s = num_data_shards(tc)
    blocks = shard_blocks(len(episode_files(directory)), s)
    mine = np.concatenate([blocks[i] for i in own_shards(s)])
    if len(mine) == 0:
        raise ConfigError(f"{directory}: {len(episode_files(directory))} episode files for "
                          f"{s} data shards; use fewer (train.data_shards, train.processes)")
    return load_dataset(directory, files=mine)


def data_share(cfg: Config, dataset) -> DataShare:
    """This process's shards of `dataset` (the whole data, or the share load_training_data
    read) and the statistics of all shards (gathered from every process)."""
    s = num_data_shards(cfg.train)
    fp = getattr(dataset, "fingerprint", None)
    if fp is not None and dataset.files and all(dataset.files):
        where = {name: i for i, name in enumerate(fp["files"])}
        pos = np.array([where[f] for f in dataset.files], np.int64)
        total = len(fp["files"])
    else:  # in memory: episode e is file e
        pos, total = np.arange(dataset.num_episodes, dtype=np.int64), dataset.num_episodes
    first = np.array([b[0] if len(b) else total for b in shard_blocks(total, s)])
    shard_of = np.searchsorted(first, pos, side="right") - 1
    mine = tuple(own_shards(s))
    keep = np.flatnonzero(np.isin(shard_of, mine))
    local = dataset if len(keep) == dataset.num_episodes else (dataset.select(keep) if len(keep) else None)
    shard_of = shard_of[keep]
    # what every process knows of its shards, gathered (JSON: floats exact); all raise alike below
    mine_stats = {"length_sum": 0, "train_episodes": 0, "rates": [], "ranges": None,
                  "train_per_shard": [0] * len(mine)}
    if local is not None:
        tr = local.train_episodes()
        mine_stats["length_sum"] = int(np.sum(local.episode_lengths[tr]))
        mine_stats["train_episodes"] = int(len(tr))
        mine_stats["rates"] = sorted({float(m["resample"]["control_hz"]) for m in local.meta
                                      if isinstance(m.get("resample"), dict) and "control_hz" in m["resample"]})
        if len(tr):
            rows = np.concatenate([np.arange(local.episode_slice(e).start, local.episode_slice(e).stop) for e in tr])
            q, a = local.qpos[rows], local.action[rows]
            mine_stats["ranges"] = [x.tolist() for x in (q.min(0), q.max(0), a.min(0), a.max(0))]
        mine_stats["train_per_shard"] = [int(np.sum(local.split[shard_of == sid] == "train")) for sid in mine]
    every = distributed.allgather_json(mine_stats)
    empty = [sid for sid, n in enumerate(n for g in every for n in g["train_per_shard"]) if n == 0]
    if empty:
        raise ConfigError(f"train.data_shards: {s} shards of {total} episode files leave shard(s) "
                          f"{', '.join(map(str, empty))} without train episodes; use fewer shards")
    rates = sorted({r for g in every for r in g["rates"]})
    if len(rates) > 1:
        raise ConfigError(f"dataset: episodes resampled at different control rates ({rates} Hz); "
                          f"import them again with one control_hz")
    ranges = [np.asarray(g["ranges"], np.float64) for g in every if g["ranges"] is not None]
    lo_q, hi_q = np.min([r[0] for r in ranges], 0), np.max([r[1] for r in ranges], 0)
    lo_a, hi_a = np.min([r[2] for r in ranges], 0), np.max([r[3] for r in ranges], 0)
    return DataShare(dataset=local, num_shards=s, shard_ids=mine,
                     shard_episodes=tuple(np.flatnonzero(shard_of == sid) for sid in mine),
                     train_episode_length=float(sum(g["length_sum"] for g in every)
                                                / sum(g["train_episodes"] for g in every)),
                     qpos_range=np.stack([lo_q, hi_q]).astype(dataset.qpos.dtype),
                     action_range=np.stack([lo_a, hi_a]).astype(dataset.action.dtype),
                     control_hz=_declared_rate(dataset, rates[0]) if rates else float(cfg.sim.control_hz))


def _declared_rate(dataset, rate: float) -> float:
    """The features' control rate where it is the resampling rate (data_control_hz)."""
    f = dataset.features
    return f.control_hz if f is not None and abs(f.control_hz - rate) < 1e-6 * rate else rate


def make_train_sharded(cfg: Config, share: DataShare, *, normalizer: norm_lib.Normalizer | None = None) -> TrainFns:
    """make_train over data shards (the section's comment): the same TrainFns, with
    local_batch(data, step) gathering this process's part of the step's batch."""
    ds = share.dataset
    check_image_size(cfg, ds)
    pc, tc = cfg.policy, cfg.train
    features = ds.features or config_features(cfg)
    spec = data_spec(cfg, features)
    guidance = guidance_from_config(pc)
    policy = make_policy(cfg, spec)
    norm = normalizer or norm_lib.fit_normalizer(share.qpos_range, share.action_range, ds.image_shape,
                                                 cameras=ds.camera_names)
    place = make_placement(tc.devices, tc.batch_size)
    part = tc.batch_size // share.num_shards
    pad_before, pad_after = pc.obs_horizon - 1, pc.action_horizon - 1
    data = dict(ds.arrays())
    n_val = []
    for k, eps in enumerate(share.shard_episodes):
        in_shard = np.isin(np.arange(ds.num_episodes), eps)
        idx = {x: build_window_index(ds.episode_ends, in_shard & (ds.split == x), horizon=pc.horizon,
                                     pad_before=pad_before, pad_after=pad_after) for x in ("train", "val")}
        if len(idx["train"]) == 0:
            raise ConfigError(f"policy.horizon={pc.horizon}: no training windows in data shard "
                              f"{share.shard_ids[k]} (episodes too short?)")
        data[f"train_index_{k}"] = idx["train"]
        m = min(len(idx["val"]), tc.val_batches * part)
        if m:
            data[f"val_rows_{k}"] = idx["val"][np.linspace(0, len(idx["val"]) - 1, m).round().astype(np.int64)]
        n_val.append(m)
    any_val = bool(distributed.allgather(np.array([sum(n_val)]))[:, 0].sum())
    data = jax.device_put({k: np.asarray(v) for k, v in data.items()}, place.local_replicated)

    opt = _optimizer(tc)
    gather = lambda d, rows: norm_lib.normalize_batch(  # noqa: E731
        norm, gather_windows(d, rows, obs_horizon=pc.obs_horizon, horizon=pc.horizon))
    apply_batch = _batch_update(policy, opt, tc)
    init_state = _initializer(policy, opt, tc)

    def local_batch(d: dict, step) -> dict:
        k_batch, _ = jax.random.split(jax.random.fold_in(_state_key(tc.seed), step))
        rows = jnp.concatenate([sample_rows(d[f"train_index_{k}"], jax.random.fold_in(k_batch, sid), part)
                                for k, sid in enumerate(share.shard_ids)])
        return gather(d, rows)

    def train_step(state: dict, batch: dict) -> tuple[dict, dict]:
        _, k_loss = jax.random.split(jax.random.fold_in(state["key"], state["step"]))
        return apply_batch(state, place.constrain_batch(batch), k_loss)

    rep = place.replicated
    local_j = jax.jit(local_batch, out_shardings=place.local_batch)
    init_j = jax.jit(init_state, out_shardings=rep)
    step_j = jax.jit(train_step, donate_argnums=0, in_shardings=(rep, place.batch), out_shardings=(rep, rep),
                     compiler_options=train_compiler_options())

    eval_fn = None
    if any_val:
        evals = {k: _validation(policy, gather, guidance, pc, m, part, f"val_rows_{k}")
                 for k, m in enumerate(n_val) if m}
        windows = {k: f.windows for k, f in evals.items()}
        evals = {k: jax.jit(f, compiler_options=train_compiler_options()) for k, f in evals.items()}
        names = ["val_loss"] + (["val_loss_eval"] if policy.eval_loss is not None else []) + ["val_action_mse"]

        def eval_fn(params, d: dict) -> dict:
            """Every process evaluates its shards on its own devices; the shards' results are
            averaged (weights: windows evaluated) over all processes."""
            local = jax.device_put(jax.tree_util.tree_map(lambda x: x.addressable_data(0), params),
                                   place.local_replicated)
            out = np.zeros((len(n_val), 2 * len(names)))
            for k, f in evals.items():
                v = jax.device_get(f(local, d))
                n_loss, n_mse = windows[k]
                out[k] = [float(v[x]) for x in names] + [n_mse if x == "val_action_mse" else n_loss for x in names]
            g = distributed.allgather(out).reshape(-1, 2 * len(names))
            vals, w = g[:, :len(names)], g[:, len(names):]
            return {x: float((vals[:, i] * w[:, i]).sum() / w[:, i].sum()) for i, x in enumerate(names)}

    def local_batch_of(d: dict, step: int) -> dict:
        return place.assemble_batch(local_j(d, np.int32(step)))

    return TrainFns(init_state=init_j, train_step=step_j, eval_fn=eval_fn, data=data, policy=policy,
                    spec=spec, normalizer=norm, cfg=cfg, placement=place, guidance=guidance,
                    train_episode_length=share.train_episode_length, data_control_hz=share.control_hz,
                    features=features, local_batch=local_batch_of)


def all_finite(tree) -> bool:
    """Whether every floating-point leaf of `tree` is finite, checked on the host: one transfer
    and numpy, where per-leaf `jnp` calls compiled a small kernel for each leaf shape the first
    time (~4 s at a run's first checkpoint on the 2-core CPU)."""
    for x in jax.tree_util.tree_leaves(jax.device_get(tree)):
        x = np.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating) and not np.isfinite(x).all():
            return False
    return True


# ----------------------------------------------------------------------------------------------
# Run directories
# ----------------------------------------------------------------------------------------------


def state_template(fns: TrainFns):
    """ShapeDtypeStructs of the training state (no computation)."""
    return jax.eval_shape(fns.init_state)


def checkpoint_meta(fns: TrainFns, elapsed: float) -> dict:
    return {"config": config_lib.to_dict(fns.cfg), "normalizer": norm_lib.to_dict(fns.normalizer),
            "spec": spec_json(fns.spec), "features": (fns.features or config_features(fns.cfg)).to_json(),
            "policy": fns.cfg.policy.name, "elapsed_s": float(elapsed),
            "train_episode_length": fns.train_episode_length, "data_control_hz": fns.data_control_hz}


def restore_state(fns: TrainFns, path: Path) -> tuple[dict, dict]:
    arrays, meta = checkpoint.read_checkpoint(path)
    state = checkpoint.unflatten_into(state_template(fns), arrays, prefix="", where=str(path))
    # may_alias=False: fresh device-owned buffers. The step donates the state, and a buffer that
    # aliases numpy memory (CPU zero-copy) must never be handed to XLA for reuse.
    return fns.placement.replicate(state, may_alias=False), meta


def _read_metrics(path: Path, max_step: int) -> list[dict]:
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a kill
            if r.get("step", 0) <= max_step:
                rows.append(r)
    return rows


def _rewrite_metrics(path: Path, rows: list[dict]) -> None:
    fileio.write_lines_atomic(path, (json.dumps(r) for r in rows))


def check_run_settings(cfg: Config, run_dir: str | os.PathLike, dataset=None) -> None:
    """Refuse (ConfigError naming the fields) a run directory whose saved config.json differs
    from `cfg` (resolved) in a setting that shaped the training; changes of the inference and
    bookkeeping settings (config.INFERENCE_SETTINGS, config.BOOKKEEPING_SETTINGS) are accepted;
    a setting added after the run was started counts as the value it was made with
    (config.ADDED_LATER). A run without config.json passes. With `dataset`, a run trained on
    other data is refused too (check_run_data)."""
    run_dir = Path(run_dir)
    if dataset is not None:
        check_run_data(run_dir, getattr(dataset, "fingerprint", None))
    saved_cfg_path = run_dir / "config.json"
    if not saved_cfg_path.exists():
        return
    saved = config_lib.with_settings_added_later(json.loads(saved_cfg_path.read_text()))
    ignore = ("data.", *(f"{sec}." for sec in config_lib.unused_sections(cfg.policy.name)))  # not used here
    diff = [d for d in config_lib.config_diff(saved, config_lib.to_dict(cfg))
            if not config_lib.is_resumable_change(d) and not d.startswith(ignore)]
    if diff:
        raise ConfigError(f"{run_dir}: the run was started with different settings "
                          f"({', '.join(diff)}); resume with the same settings or use a new --run "
                          f"(a resume accepts changes of the inference and bookkeeping settings, "
                          f"config.INFERENCE_SETTINGS and config.BOOKKEEPING_SETTINGS)")


DATA_NAME = "data.json"


def check_run_data(run_dir: str | os.PathLike, fingerprint: dict | None) -> None:
    """Refuse (ConfigError naming both) a run directory whose data.json records other data than
    `fingerprint` (data/dataset.py data_fingerprint; None: a dataset built in memory, not
    checked). A run without data.json (from before runs recorded it) passes."""
    path = Path(run_dir) / DATA_NAME
    if fingerprint is None or not path.exists():
        return
    try:
        have = json.loads(path.read_text())
        same = have["sha256"] == fingerprint["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{path}: unreadable record of the run's data ({e})") from None
    if not same:
        def what(fp):
            return (f"{fp.get('directory')} (data fingerprint {str(fp.get('sha256'))[:12]}, "
                    f"{len(fp.get('files', []))} episode files)")
        raise ConfigError(f"{run_dir}: the run was trained on {what(have)}, not on "
                          f"{what(fingerprint)}: resume it on the data it was trained on, or train "
                          f"into another run directory (cfgdp train --run, cfgdp paper --runs-root)")


def train_run(cfg: Config, dataset, run_dir: str | os.PathLike, *, progress: bool = True,
              log=_log.info) -> int:
    """Train `cfg` on `dataset` into `run_dir` (resuming). Returns an exit code (module doc)."""
    run_dir = Path(run_dir)
    share = data_share(cfg, dataset) if uses_data_shards(cfg.train) else None
    writer = distributed.is_writer()  # process 0 writes the run's files; the others only compute
    if share is not None:
        names = [Path(f).name for f in share.dataset.files if f] or [f"{share.dataset.num_episodes} episodes"]
        _log.info(f"process {distributed.process_index()} of {distributed.process_count()}: data shards "
                  f"{', '.join(map(str, share.shard_ids))} of {share.num_shards}, {share.dataset.num_episodes} "
                  f"episodes ({', '.join(names)})")
    if not writer:
        progress, log = False, (lambda *a, **k: None)
    cfg = resolve_config(cfg, dataset, mean_length=share and share.train_episode_length)
    tracking.require(cfg.train.tracker)  # a missing package: before any work
    ckpt_dir = run_dir / "checkpoints"
    latest = checkpoint.latest_checkpoint(ckpt_dir)
    norm = None
    fingerprint = getattr(dataset, "fingerprint", None)
    if latest is not None:
        check_run_settings(cfg, run_dir, dataset=dataset)
        if fingerprint is not None and not (run_dir / DATA_NAME).exists():
            _log.warning(f"{run_dir}: no record of the data it was trained on (a run from before "
                         f"runs recorded it); resuming on {fingerprint['directory']} and recording it")
        _, meta0 = checkpoint.read_checkpoint(latest)
        if meta0.get("inference_only"):
            if int(meta0.get("step", 0)) >= cfg.train.num_steps:
                log(f"{run_dir}: already trained ({latest.name}, an inference-only export)")
                return EXIT_OK
            raise ConfigError(f"{latest}: an inference-only export (EMA parameters, no optimiser "
                              f"state); training cannot resume from it: use a new --run")
        norm = norm_lib.from_dict(meta0["normalizer"], where=f"{latest}: normalizer")
    fns = (make_train(cfg, dataset, normalizer=norm) if share is None
           else make_train_sharded(cfg, share, normalizer=norm))
    tc = cfg.train
    metrics_path = run_dir / "metrics.jsonl"
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
        fileio.write_json_atomic(run_dir / "config.json", config_lib.to_dict(cfg))
        fileio.write_json_atomic(run_dir / "normalizer.json", norm_lib.to_dict(fns.normalizer))
        if fingerprint is not None:
            fileio.write_json_atomic(run_dir / DATA_NAME, fingerprint)
        for stale in ckpt_dir.glob(".ckpt_*") if ckpt_dir.is_dir() else []:
            stale.unlink()  # temp files (fileio.atomic_path) of a run killed while writing a checkpoint
    elapsed0 = 0.0
    if latest is not None:
        state, meta = restore_state(fns, latest)
        elapsed0 = float(meta.get("elapsed_s", 0.0))
        log(f"resuming {run_dir} from {latest.name} (step {int(state['step'])})")
    else:
        state = fns.init_state()
    step = int(distributed.fetch(state["step"]))
    if writer:
        _rewrite_metrics(metrics_path, _read_metrics(metrics_path, step))

    tracker = tracking.open_tracker(tc.tracker if writer else "none", run_dir, config_lib.to_dict(cfg), resume=latest is not None,
                                    step=step)
    t_start = time.time()
    elapsed = lambda: elapsed0 + time.time() - t_start  # noqa: E731
    bar = None
    if progress:
        from cfgdp_jax.progress import Progress
        bar = Progress(total=tc.num_steps, initial=step, desc=run_dir.name, file=sys.stderr,
                   dynamic_ncols=True, mininterval=1.0)
    window: list[tuple[float, float, float]] = []
    last_good = latest
    code = EXIT_OK
    try:
        with open(metrics_path if writer else os.devnull, "a") as mf:
            def emit(row: dict) -> None:
                mf.write(json.dumps(row) + "\n")
                mf.flush()
                tracker.log_scalars(row["step"], {k: v for k, v in row.items() if k not in ("step", "time")})

            def save() -> bool:
                nonlocal last_good
                host = distributed.fetch(state)  # one transfer for the check and the file
                if not all_finite(host["params"]):
                    return False
                if writer:
                    last_good = checkpoint.save_checkpoint(ckpt_dir, step, host, checkpoint_meta(fns, elapsed()),
                                                           keep=tc.keep_checkpoints)
                return True

            pending: list[tuple[int, dict]] = []  # device metrics not yet read back

            def flush() -> bool:
                """Read the pending steps' metrics back (one host sync per log interval, so
                the device runs ahead of the host); False at the first non-finite loss."""
                nonlocal window
                rows = distributed.fetch(pending)
                pending.clear()
                if bar is not None:  # finished steps only: the rate and ETA are the device's
                    bar.update(len(rows))
                for s_i, m_i in rows:
                    loss = float(m_i["loss"])
                    if _HOOK_NAN_AT and s_i >= _HOOK_NAN_AT:
                        loss = float("nan")
                    if not math.isfinite(loss):
                        emit({"step": s_i, "error": "non-finite loss", "time": elapsed()})
                        _log.error(f"non-finite loss ({loss}) at step {s_i}; training "
                                   f"stopped, last good checkpoint kept: {last_good or 'none'} "
                                   f"(lower train.lr, or check the data)")
                        return False
                    window.append((loss, float(m_i["lr"]), float(m_i["grad_norm"])))
                return True

            while step < tc.num_steps:
                if fns.local_batch is None:
                    state, m = fns.train_step(state, fns.data)
                else:
                    state, m = fns.train_step(state, fns.local_batch(fns.data, step))
                step += 1
                pending.append((step, m))
                if _HOOK_DELAY_S:
                    time.sleep(_HOOK_DELAY_S)
                do_log = step % tc.log_every == 0 or step == tc.num_steps
                do_val = fns.eval_fn is not None and (
                    (tc.val_every and step % tc.val_every == 0) or step == tc.num_steps)
                do_save = step % tc.checkpoint_every == 0 or step == tc.num_steps
                if (do_log or do_val or do_save or _HOOK_NAN_AT) and not flush():
                    code = EXIT_NONFINITE
                    break
                if do_log and window:
                    w = np.asarray(window)
                    emit({"step": step, "loss": float(w[:, 0].mean()), "lr": float(w[-1, 1]),
                          "grad_norm": float(w[:, 2].mean()), "time": round(elapsed(), 3)})
                    if bar is not None:
                        bar.set_postfix(loss=f"{w[:, 0].mean():.4f}")
                    window = []
                if do_val:
                    v = fns.eval_fn(state["ema"], fns.data)
                    row = {"step": step, **{k: float(x) for k, x in v.items()}, "time": round(elapsed(), 3)}
                    emit(row)
                    if writer and tracker.kind != "none":  # the loss curve so far, as drawn into the run
                        _plot(run_dir)
                        if (run_dir / "loss_curve.png").exists():
                            tracker.log_image(step, "loss_curve", (run_dir / "loss_curve.png").read_bytes())
                    log(f"step {step}: val_loss {row['val_loss']:.4f} "
                        + (f"val_loss_eval {row['val_loss_eval']:.4f} " if "val_loss_eval" in row else "")
                        + f"val_action_mse {row['val_action_mse']:.4f}")
                if do_save:
                    if not save():
                        emit({"step": step, "error": "non-finite parameters", "time": elapsed()})
                        _log.error(f"non-finite parameters at step {step}; training "
                                   f"stopped, last good checkpoint kept: {last_good or 'none'}")
                        code = EXIT_NONFINITE
                        break
                    if writer:
                        _plot(run_dir)
    finally:
        if bar is not None:
            bar.close()
        tracker.close()
    if writer:
        _plot(run_dir)
    if code == EXIT_OK:
        log(f"trained {run_dir} to step {step} in {elapsed():.1f} s")
    return code


def _plot(run_dir: Path) -> None:
    try:
        plot_loss_curve(run_dir / "metrics.jsonl", run_dir / "loss_curve.png")
    except Exception as e:  # a figure must never kill a training run
        _log.warning(f"loss curve not drawn ({e})")
