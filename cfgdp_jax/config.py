"""Configuration: frozen dataclasses, presets (`tiny`, `cpu`, `paper`) and `key=value` overrides.

A config is a tree of frozen dataclasses. `get_config(name, overrides)` returns the preset with
overrides applied and validated. An override names a field by its dotted path
(`sim.image_height=96`) or, when the name is unique over all sections, by its bare name
(`image_height=96`). Values are parsed by the field's annotated type. Every problem raises
`ConfigError`, whose message names the field; the CLI turns it into exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Iterable, Mapping


class ConfigError(ValueError):
    """A bad setting. The message names the field (or file) at fault."""


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimConfig:
    """The simulated task (docs/sim.md): `task` names it (cfgdp_jax/tasks/), the rest are its
    settings (the screwing task's by default)."""

    task: str = "screw"  # the task (cfgdp_jax.tasks.names(); a name not registered fails at the first use)
    image_height: int = 64  # camera resolution; `paper` uses 240x320 like the real cameras
    image_width: int = 64
    cycles: int = 2  # K, required screwing cycles
    control_hz: int = 10
    substeps: int = 10  # physics steps per control step (physics dt = 1 / (control_hz * substeps))
    max_steps: int = 600  # timeout: 60 s at 10 Hz
    rest_steps: int = 10  # done after resting this many control steps in the end-zone (1 s)
    speed_spread: float = 0.1  # demo speed factor drawn from U[1 - s, 1 + s]
    max_pause_steps: int = 3  # longest random pause the demonstrator inserts between phases
    # Timing spread between cycles (docs/sim.md, "Timing spread"): each cycle's two strokes are
    # further scaled by its own factor g_k ~ U[1 - c, 1 + c], and the settle after each return
    # stroke but the last, and the settle before cycle 1, is lengthened by a pause drawn from
    # 0..cycle_pause_steps control steps (every cycle starts after a pause of its own).
    # 0 and 0 (the default): the demonstrator of before, bit for bit.
    cycle_speed_spread: float = 0.0
    cycle_pause_steps: int = 0
    # how far the bolt sinks per 60 deg of tightening (one cycle of the paper's stroke), in mm: the
    # scene's only visual trace of the count (0.4: invisible at the policy's image sizes; 2-3: a
    # weak visual count, docs/sim.md, "A visual count")
    bolt_sink_mm: float = 0.4
    workpiece_xy_range: float = 0.04  # m, workpiece x and y drawn from U[-r, r] around nominal
    workpiece_yaw_range_deg: float = 15.0
    solver_iterations: int = 2  # Newton iterations (MJX)
    ls_iterations: int = 4  # line-search iterations (MJX)
    # the scripted demonstrator's task (docs/sim.md, "Task variants"): paper (only the cycle
    # count is aliased) | aliased_start (the hover before the grasp also looks like the hover
    # after the release) | legacy (aliased_start before the strokes were made alike, bit for bit)
    task_variant: str = "paper"
    # the last cycle's return stroke: false ends the episode's strokes at the top of the last
    # tighten stroke and releases there (with cycles=1: the control with nothing to count)
    final_return: bool = True
    # Test-time perturbations of the clock (evaluation only; the demos refuse them, docs/sim.md,
    # "Clock perturbations"): the arm is held still for hold_steps control steps while S_t counts
    # on, once, from the step the grasp engages (hold_at=0, before cycle 1) or the step cycle
    # hold_at is counted (1..K); arm_speed < 1 makes the arm slower (its joint targets move that
    # fraction of the way to the commanded ones each control step).
    hold_steps: int = 0
    hold_at: int = 0
    arm_speed: float = 1.0

    def validate(self) -> None:
        if not (isinstance(self.task, str) and self.task.isidentifier()):
            raise ConfigError(f"sim.task={self.task!r}: must be a task's name (cfgdp_jax/tasks/)")
        _positive(self, "image_height", "image_width", "cycles", "control_hz", "substeps",
                  "max_steps", "rest_steps", "solver_iterations", "ls_iterations")
        if self.hold_steps < 0:
            raise ConfigError(f"sim.hold_steps={self.hold_steps}: must be >= 0")
        if not 0 <= self.hold_at <= self.cycles:
            raise ConfigError(f"sim.hold_at={self.hold_at}: must be in [0, sim.cycles={self.cycles}] "
                              "(0: at the grasp, k: once cycle k is counted)")
        if not 0.0 < self.arm_speed <= 1.0:
            raise ConfigError(f"sim.arm_speed={self.arm_speed}: must be in (0, 1]")
        if self.task_variant not in TASK_VARIANTS:
            raise ConfigError(f"sim.task_variant={self.task_variant!r}: must be one of "
                              f"{', '.join(TASK_VARIANTS)}")
        if not 0.0 <= self.speed_spread < 0.5:
            raise ConfigError(f"sim.speed_spread={self.speed_spread}: must be in [0, 0.5)")
        if self.max_pause_steps < 0:
            raise ConfigError(f"sim.max_pause_steps={self.max_pause_steps}: must be >= 0")
        if not 0.0 <= self.cycle_speed_spread < 0.5:
            raise ConfigError(f"sim.cycle_speed_spread={self.cycle_speed_spread}: must be in [0, 0.5)")
        if not 0.0 <= self.bolt_sink_mm <= 5.0:
            raise ConfigError(f"sim.bolt_sink_mm={self.bolt_sink_mm}: must be in [0, 5] (mm per 60 deg)")
        if self.cycle_pause_steps < 0:
            raise ConfigError(f"sim.cycle_pause_steps={self.cycle_pause_steps}: must be >= 0")
        if self.workpiece_xy_range < 0 or self.workpiece_yaw_range_deg < 0:
            raise ConfigError("sim.workpiece_xy_range / sim.workpiece_yaw_range_deg: must be >= 0")


TASK_VARIANTS = ("paper", "aliased_start", "legacy")  # tasks/screw/demonstrator.py VARIANTS


@dataclass(frozen=True)
class DataConfig:
    """The demonstration dataset (docs/data.md)."""

    num_episodes: int = 200
    val_fraction: float = 0.2  # 80/20 train/validation split by episode
    seed: int = 0  # episode i is simulated with the integer seed seed * 100000 + i
    split_seed: int = 0  # fixed seed of the train/validation permutation
    image_format: str = "jpeg"  # jpeg or png
    jpeg_quality: int = 90
    batch_envs: int = 100  # episodes simulated together (vmapped) when writing demos

    def validate(self) -> None:
        _positive(self, "num_episodes", "jpeg_quality", "batch_envs")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction={self.val_fraction}: must be in [0, 1)")
        if self.image_format not in ("jpeg", "png"):
            raise ConfigError(f"data.image_format={self.image_format!r}: must be 'jpeg' or 'png'")
        if self.jpeg_quality > 100:
            raise ConfigError(f"data.jpeg_quality={self.jpeg_quality}: must be in [1, 100]")


@dataclass(frozen=True)
class PolicyConfig:
    """The policy (docs/policies.md says what each default is and why).

    Image sizes are pixels, horizons are control steps (10 Hz), S_t values are control steps.
    """

    name: str = "cfgdp"  # dp | cfgdp | cfgdp-nocfg | cfgdp-nostep | act
    obs_horizon: int = 2  # T_o, observed frames
    horizon: int = 16  # predicted actions
    action_horizon: int = 8  # T_a, executed actions (starting at the current frame)
    encoder: str = "small_cnn"  # small_cnn | resnet18_gn (one encoder per camera)
    encoder_dim: int = 32  # small_cnn feature width (resnet18_gn gives 512)
    encoder_channels: tuple[int, ...] = (16, 32, 64)  # small_cnn conv widths (stride 2 each)
    encoder_pool: str = "spatial_softmax"  # spatial_softmax | avgpool (resnet18_gn: avgpool)
    crop_height: int = 56  # random crop (training) / centre crop (inference); 0 = no crop
    crop_width: int = 56
    # box-downsampling of the crop before the encoder (1 = none; 2: a 56x56 crop is seen as
    # 28x28, ~3x cheaper training on the CPU; docs/policies.md, "Training speed")
    image_downsample: int = 1
    down_dims: tuple[int, ...] = (32, 64, 128)  # conditional U-Net widths (paper 512/1024/2048)
    kernel_size: int = 3  # paper preset: 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 64  # sinusoidal embedding of the denoising step k (paper 128)
    cond_predict_scale: bool = True  # FiLM scale and bias (else bias only)
    step_embed_dim: int = 32  # width of the S_t embedding (cfgdp variants)
    p_uncond: float = 0.1  # condition dropout probability (cfgdp, cfgdp-nostep)
    lambda_max: float = 1.1
    lambda_mode: str = "sigmoid"  # sigmoid: lambda_max * sigmoid((S_t - S_t0) / tau); constant
    s_t0: typing.Optional[float] = None  # steps; None = s_t0_fraction * mean train episode length
    s_t0_fraction: float = 1.0
    tau: float = 1.0  # steps; the paper's formula has tau = 1
    num_train_timesteps: int = 100  # DDPM steps K
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10
    sampler: str = "ddim"  # ddim | ddpm
    sampler_unroll: int = 1  # denoising steps per loop iteration of the sampler (lax.scan unroll)
    clip_sample: bool = True
    # float32 | bfloat16: the dtype of matmuls and convolutions (parameters stay float32 masters;
    # norm statistics, softmaxes, the loss and the sampler's update are float32; docs/diffusion.md)
    compute_dtype: str = "float32"

    def validate(self) -> None:
        _positive(self, "obs_horizon", "horizon", "action_horizon", "encoder_dim", "kernel_size",
                  "n_groups", "diffusion_step_embed_dim", "step_embed_dim",
                  "num_train_timesteps", "num_inference_steps", "tau", "sampler_unroll",
                  "image_downsample")
        policy_entry(self.name)  # ConfigError for a name of no policy
        if self.action_horizon > self.horizon:
            raise ConfigError(f"policy.action_horizon={self.action_horizon}: must be <= "
                              f"policy.horizon={self.horizon}")
        if self.obs_horizon - 1 + self.action_horizon > self.horizon:
            raise ConfigError(f"policy.action_horizon={self.action_horizon}: obs_horizon - 1 + "
                              f"action_horizon must be <= policy.horizon={self.horizon}")
        if self.encoder not in ("small_cnn", "resnet18_gn"):
            raise ConfigError(f"policy.encoder={self.encoder!r}: must be small_cnn or resnet18_gn")
        if self.encoder_pool not in ("spatial_softmax", "avgpool"):
            raise ConfigError(f"policy.encoder_pool={self.encoder_pool!r}: must be spatial_softmax or avgpool")
        if not self.encoder_channels or any(c <= 0 for c in self.encoder_channels):
            raise ConfigError(f"policy.encoder_channels={self.encoder_channels}: need positive widths")
        if self.diffusion_step_embed_dim % 2 or self.diffusion_step_embed_dim < 4:
            raise ConfigError(f"policy.diffusion_step_embed_dim={self.diffusion_step_embed_dim}: "
                              "must be even and >= 4")
        if self.down_dims and self.down_dims[0] % 8:
            raise ConfigError(f"policy.down_dims={self.down_dims}: the first width must be a "
                              "multiple of 8 (the U-Net's final GroupNorm has 8 groups)")
        if self.crop_height < 0 or self.crop_width < 0:
            raise ConfigError("policy.crop_height / policy.crop_width: must be >= 0")
        if not self.down_dims or any(d <= 0 or d % self.n_groups for d in self.down_dims):
            raise ConfigError(f"policy.down_dims={self.down_dims}: need positive widths divisible "
                              f"by policy.n_groups={self.n_groups}")
        if self.kernel_size % 2 == 0:
            raise ConfigError(f"policy.kernel_size={self.kernel_size}: must be odd")
        if not 0.0 <= self.p_uncond < 1.0:
            raise ConfigError(f"policy.p_uncond={self.p_uncond}: must be in [0, 1)")
        if self.lambda_max < 0:
            raise ConfigError(f"policy.lambda_max={self.lambda_max}: must be >= 0")
        if self.lambda_mode not in ("sigmoid", "constant"):
            raise ConfigError(f"policy.lambda_mode={self.lambda_mode!r}: must be sigmoid or constant")
        if self.s_t0 is not None and self.s_t0 < 0:
            raise ConfigError(f"policy.s_t0={self.s_t0}: must be >= 0 (or None)")
        if self.s_t0_fraction <= 0:
            raise ConfigError(f"policy.s_t0_fraction={self.s_t0_fraction}: must be > 0")
        if self.beta_schedule not in ("squaredcos_cap_v2", "linear"):
            raise ConfigError(f"policy.beta_schedule={self.beta_schedule!r}: must be "
                              "squaredcos_cap_v2 or linear")
        if self.sampler not in ("ddim", "ddpm"):
            raise ConfigError(f"policy.sampler={self.sampler!r}: must be ddim or ddpm")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"policy.compute_dtype={self.compute_dtype!r}: must be float32 or bfloat16")
        if self.sampler == "ddim" and self.num_inference_steps > self.num_train_timesteps:
            raise ConfigError(f"policy.num_inference_steps={self.num_inference_steps}: must be <= "
                              f"policy.num_train_timesteps={self.num_train_timesteps}")


# ----------------------------------------------------------------------------------------------
# The policy registry: every policy's name, factory, config section, preset and inference settings
# ----------------------------------------------------------------------------------------------


class PolicyEntry(typing.NamedTuple):
    """One policy of POLICIES. Everything that depends on which policy a run is reads it here.

    factory: "module:function" of its `(cfg, spec) -> Policy` in cfgdp_jax.policies (imported
        by policies.make_policy, so that this module imports no policy code)
    section: the config section of its own settings besides policy.* (a field of Config), or None
    preset: preset(base Config) -> {path: value}, what policy.name=<it> changes in a preset
        before the user's overrides (get_config), or None
    inference_settings: the settings of its section that only inference reads (INFERENCE_SETTINGS)
    compute_dtype: whether it samples in policy.compute_dtype (inference casts its parameters once)
    variants: {name: key=value settings}: named recipes of it that are no policy.name of their own
        (the paper's act-step: ACT with the step token), for policy_settings
    """

    factory: str
    section: str | None = None
    preset: typing.Callable[..., dict] | None = None
    inference_settings: tuple[str, ...] = ()
    compute_dtype: bool = True
    variants: Mapping[str, tuple[str, ...]] = types.MappingProxyType({})


def _act_policy_preset(base) -> dict[str, Any]:
    """What `policy.name=act` changes in a preset (before the user's overrides; docs/act.md):
    ACT's own optimiser settings (paper: AdamW lr 1e-5, weight decay 1e-4; cpu and long: 8,000
    steps at batch 32, lr 2e-4). It keeps the preset's observation window (T_o = 2): with the
    original's single frame (`policy.obs_horizon=1`) it grasps in a third of the K = 1 control's
    rollouts, with two frames in 97-100 %."""
    out: dict[str, Any] = {"train.weight_decay": 1e-4}
    if base.name == "paper":
        out.update({"train.lr": 1e-5})
    elif base.name in ("cpu", "long"):
        out.update({"train.batch_size": 32, "train.num_steps": 8000, "train.lr": 2e-4,
                    "train.warmup_steps": 100})
    return out


_DIFFUSION = "cfgdp_jax.policies.diffusion:make_diffusion_policy"
POLICIES: dict[str, PolicyEntry] = {
    "dp": PolicyEntry(_DIFFUSION),
    "cfgdp": PolicyEntry(_DIFFUSION),
    "cfgdp-nocfg": PolicyEntry(_DIFFUSION),
    "cfgdp-nostep": PolicyEntry(_DIFFUSION),
    "act": PolicyEntry("cfgdp_jax.policies.act:make_act_policy", section="act", preset=_act_policy_preset,
                       inference_settings=("act.temporal_ensemble", "act.ensemble_k", "act.z_mode"),
                       compute_dtype=False, variants={"act-step": ("act.step_token=true",)}),
}
POLICY_NAMES = tuple(POLICIES)  # the one list of policies


def policy_entry(name: str) -> PolicyEntry:
    """The registry entry of policy `name` (ConfigError naming policy.name if there is none)."""
    if name not in POLICIES:
        raise ConfigError(f"policy.name={name!r}: unknown policy (choose from {', '.join(POLICY_NAMES)})")
    return POLICIES[name]


def policy_sections() -> tuple[str, ...]:
    """The config sections that belong to one policy each (PolicyEntry.section)."""
    return tuple(dict.fromkeys(e.section for e in POLICIES.values() if e.section))


def unused_sections(name: str) -> tuple[str, ...]:
    """The policy sections policy `name` does not read (another policy's)."""
    return tuple(sec for sec in policy_sections() if sec != policy_entry(name).section)


def policy_settings(name: str) -> tuple[str, ...]:
    """The key=value settings that make policy `name`: its policy.name, or for a variant
    (PolicyEntry.variants, e.g. act-step) its policy's name and the variant's settings."""
    if name in POLICIES:
        return (f"policy.name={name}",)
    for base, entry in POLICIES.items():
        if name in entry.variants:
            return (f"policy.name={base}", *entry.variants[name])
    variants = [v for e in POLICIES.values() for v in e.variants]
    raise ConfigError(f"policy {name!r}: unknown (choose from {', '.join(POLICY_NAMES + tuple(variants))})")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping of `cfgdp train` (steps are optimiser steps)."""

    batch_size: int = 64
    num_steps: int = 3000
    lr: float = 1e-4
    betas: tuple[float, ...] = (0.95, 0.999)
    adam_eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    lr_schedule: str = "cosine"  # cosine (warmup, then cosine to 0) | constant (after warmup)
    grad_clip: float = 1.0  # global-norm clip; 0 = off
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max: float = 0.9999
    seed: int = 0  # `cfgdp train --seed K` sets it
    log_every: int = 50  # metrics.jsonl rows
    val_every: int = 500  # validation loss (0 = only at the end)
    val_batches: int = 4  # fixed validation batches of batch_size windows
    checkpoint_every: int = 500
    keep_checkpoints: int = 3  # the newest N are kept
    devices: str = "all"  # data parallel over: all local devices, or the first N (training/sharding.py)
    # several processes (docs/distributed.md): auto (jax.distributed from the environment: SLURM,
    # Open MPI or CFGDP_COORDINATOR / CFGDP_NUM_PROCESSES / CFGDP_PROCESS_ID; one process when
    # none is set) | off; processes=N launches N local processes on 127.0.0.1; data_shards: the
    # train episodes in N blocks, each batch takes batch_size/N windows of each block and each
    # process holds only its blocks (0: one block per process)
    distributed: str = "auto"
    processes: int = 1
    data_shards: int = 0
    # experiment tracking (cfgdp_jax/tracking.py): none | tensorboard (RUN/tensorboard/) | wandb
    # (RUN/wandb/, offline unless WANDB_API_KEY or WANDB_MODE say otherwise); needs the
    # `tracking` extra
    tracker: str = "none"
    tracker_project: str = "cfgdp_jax"  # the wandb project

    def validate(self) -> None:
        _positive(self, "batch_size", "num_steps", "lr", "adam_eps", "log_every",
                  "val_batches", "checkpoint_every", "keep_checkpoints")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"train.betas={self.betas}: need two values in [0, 1)")
        if self.weight_decay < 0:
            raise ConfigError(f"train.weight_decay={self.weight_decay}: must be >= 0")
        if self.warmup_steps < 0:
            raise ConfigError(f"train.warmup_steps={self.warmup_steps}: must be >= 0")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ConfigError(f"train.lr_schedule={self.lr_schedule!r}: must be cosine or constant")
        if self.grad_clip < 0:
            raise ConfigError(f"train.grad_clip={self.grad_clip}: must be >= 0")
        if self.ema_power <= 0 or not 0.0 < self.ema_max < 1.0:
            raise ConfigError("train.ema_power / train.ema_max: need power > 0, 0 < max < 1")
        if self.val_every < 0:
            raise ConfigError(f"train.val_every={self.val_every}: must be >= 0")
        if self.tracker not in TRACKERS:
            raise ConfigError(f"train.tracker={self.tracker!r}: must be one of {', '.join(TRACKERS)}")
        if not self.tracker_project.strip():
            raise ConfigError("train.tracker_project: must not be empty")
        d = str(self.devices).strip().lower()
        if d != "all" and not (d.isdigit() and int(d) >= 1):
            raise ConfigError(f"train.devices={self.devices!r}: must be 'all' or a positive device count")
        if self.distributed not in ("auto", "off"):
            raise ConfigError(f"train.distributed={self.distributed!r}: must be auto or off")
        if self.processes < 1:
            raise ConfigError(f"train.processes={self.processes}: must be >= 1")
        if self.processes > 1 and self.distributed == "off":
            raise ConfigError(f"train.processes={self.processes} needs train.distributed=auto")
        if self.data_shards < 0:
            raise ConfigError(f"train.data_shards={self.data_shards}: must be >= 0 (0: one per process)")
        if self.data_shards and self.batch_size % self.data_shards:
            raise ConfigError(f"train.batch_size={self.batch_size}: must be divisible by "
                              f"train.data_shards={self.data_shards}")


TRACKERS = ("none", "tensorboard", "wandb")  # train.tracker (tracking.py)


@dataclass(frozen=True)
class ActConfig:
    """ACT, the Action Chunking Transformer baseline (policy.name=act; docs/act.md).

    ACT sees the last policy.obs_horizon frames (the preset's T_o = 2, the current frame and
    the previous one, as the diffusion policies; policy.obs_horizon=1 is the original's
    current frame only, which misses the grasp here: docs/act.md) and predicts a chunk
    of policy.horizon actions (10 Hz) from the first observed frame on. The image encoder is policy.encoder (shared by
    both cameras) read as a spatial feature map; widths are channels.
    """

    hidden_dim: int = 64  # transformer width (paper 512)
    num_heads: int = 4  # paper 8
    dim_feedforward: int = 256  # paper 3200
    enc_layers: int = 2  # transformer encoder over image/state/latent tokens (paper 4)
    dec_layers: int = 1  # decoder layers; the reference built 7 but read only the first
    cvae_layers: int = 2  # CVAE (posterior) encoder layers (paper 4)
    latent_dim: int = 32  # style variable z
    kl_weight: float = 10.0
    dropout: float = 0.1
    pre_norm: bool = False  # post-norm as DETR / ACT
    temporal_ensemble: bool = True  # query every step, exp(-k i) ensembling; else chunks of T_a
    # ensembling decay (the original's 0.01 at 50 Hz over 100 steps); 1 / policy.horizon = 0.0625
    # spans the 16-step chunk as the original's spans its 100 (ensembling.span_k, docs/act.md)
    ensemble_k: float = 0.01
    # S_t (the timestep count) as one more input token of the transformer encoder (a training
    # setting: its own parameters); the paper's `act-step` row (docs/act.md)
    step_token: bool = False
    # z at inference: zero (the prior's mean, the original: deterministic) | prior (drawn from
    # N(0, I) at every policy call: stochastic); an inference setting of the same trained run
    z_mode: str = "zero"

    def validate(self) -> None:
        _positive(self, "hidden_dim", "num_heads", "dim_feedforward", "enc_layers",
                  "dec_layers", "cvae_layers", "latent_dim")
        if self.z_mode not in ACT_Z_MODES:
            raise ConfigError(f"act.z_mode={self.z_mode!r}: must be one of {', '.join(ACT_Z_MODES)}")
        if self.hidden_dim % self.num_heads:
            raise ConfigError(f"act.hidden_dim={self.hidden_dim}: must be divisible by "
                              f"act.num_heads={self.num_heads}")
        if self.hidden_dim % 2:
            raise ConfigError(f"act.hidden_dim={self.hidden_dim}: must be even (2-D sine embedding)")
        if self.kl_weight < 0:
            raise ConfigError(f"act.kl_weight={self.kl_weight}: must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"act.dropout={self.dropout}: must be in [0, 1)")
        if self.ensemble_k < 0:
            raise ConfigError(f"act.ensemble_k={self.ensemble_k}: must be >= 0")


ACT_Z_MODES = ("zero", "prior")  # act.z_mode


@dataclass(frozen=True)
class ServeConfig:
    """The safety limits of `cfgdp serve` (docs/serving.md, "Safety"); joint units are rad."""

    # every action is clamped to the train split's action range widened by this much per side
    action_margin: float = 0.05
    # and moves at most this fast from the previous action (joint units per second, at the
    # training data's control rate; 0: no rate limit). The scripted demos peak at 1.65 rad/s.
    max_joint_speed: float = 3.0
    # an episode's first action further than this from the robot's qpos (any joint) is refused,
    # unless the client's reset allows the jump
    first_action_max_jump: float = 0.25
    # a connection that sends nothing for this long is closed (seconds; 0: never)
    idle_timeout_s: float = 30.0

    def validate(self) -> None:
        for n in ("action_margin", "max_joint_speed", "idle_timeout_s"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and v >= 0 and v == v and v != float("inf")):
                raise ConfigError(f"serve.{n}={v!r}: must be a finite number >= 0")
        v = self.first_action_max_jump
        if not (isinstance(v, (int, float)) and v > 0 and v == v):
            raise ConfigError(f"serve.first_action_max_jump={v!r}: must be a number > 0")


@dataclass(frozen=True)
class Config:
    name: str = "cpu"
    sim: SimConfig = field(default_factory=SimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    act: ActConfig = field(default_factory=ActConfig)
    serve: ServeConfig = field(default_factory=ServeConfig)  # runs saved before it: the defaults

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v) and hasattr(v, "validate"):
                v.validate()
        _validate_policy_vs_sim(self)


def _validate_policy_vs_sim(cfg: "Config") -> None:
    """Cross-section checks: the crop must fit the camera image."""
    p, sim = cfg.policy, cfg.sim
    if p.crop_height > sim.image_height or p.crop_width > sim.image_width:
        raise ConfigError(f"policy.crop_height x policy.crop_width = {p.crop_height}x{p.crop_width}: "
                          f"larger than the image sim.image_height x sim.image_width = "
                          f"{sim.image_height}x{sim.image_width}")
    f = p.image_downsample
    if (p.crop_height or sim.image_height) % f or (p.crop_width or sim.image_width) % f:
        raise ConfigError(f"policy.image_downsample={f}: must divide the crop "
                          f"policy.crop_height x policy.crop_width = {p.crop_height or sim.image_height}x"
                          f"{p.crop_width or sim.image_width}")
    if p.s_t0 is not None and p.s_t0 > sim.max_steps:
        raise ConfigError(f"policy.s_t0={p.s_t0}: beyond the episode timeout sim.max_steps={sim.max_steps}")


# ----------------------------------------------------------------------------------------------
# What each setting is for: declared once, read by a training resume (training/train.py) and by
# evaluation-time overrides (policies/api.with_overrides)
# ----------------------------------------------------------------------------------------------

# The guidance schedule (diffusion/guidance.Guidance): values passed to the sampler, so changing
# one neither rebuilds the policy nor compiles anything.
GUIDANCE_SETTINGS = ("policy.lambda_max", "policy.lambda_mode", "policy.s_t0", "policy.s_t0_fraction",
                     "policy.tau")
# Settings only inference reads (the trained parameters do not depend on them): a resumed
# training run and an evaluation both accept a change. The others rebuild the policy.
INFERENCE_SETTINGS = GUIDANCE_SETTINGS + ("policy.sampler", "policy.num_inference_steps",
                                          "policy.sampler_unroll", "policy.clip_sample") + tuple(
    f for e in POLICIES.values() for f in e.inference_settings)
# How long and how verbosely training runs, and where it is tracked: a resumed run accepts a change.
BOOKKEEPING_SETTINGS = ("train.num_steps", "train.log_every", "train.val_every",
                        "train.checkpoint_every", "train.keep_checkpoints", "train.devices",
                        "train.tracker", "train.tracker_project", "train.distributed",
                        "train.processes", "train.data_shards")
# The task and the camera size the policy was trained on: sim.* settings that evaluation cannot
# change (an evaluation runs the task of the run's data).
TRAINED_SIM_SETTINGS = ("sim.task", "sim.image_height", "sim.image_width")


def is_resumable_change(path: str) -> bool:
    """Whether a resumed training run accepts a change of the setting `path` (dotted); the
    serving limits (serve.*, or the whole section a run saved before it existed lacks) too."""
    return path in INFERENCE_SETTINGS or path in BOOKKEEPING_SETTINGS or path.split(".", 1)[0] == "serve"


def is_training_setting(path: str) -> bool:
    """Whether `path` shaped what a run learned, so evaluation cannot change it: every policy.*,
    train.* and policy section (act.*) setting except the inference and bookkeeping ones, the
    task and the camera size. The task's settings (other sim.* settings) and the data format may
    change at evaluation."""
    if path in TRAINED_SIM_SETTINGS:
        return True
    return path.split(".", 1)[0] in ("policy", "train", *policy_sections()) and not is_resumable_change(path)


def config_diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of the settings that differ between two `to_dict` configs (tuples and lists
    compare equal)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, (list, tuple)) else va) != \
                (list(vb) if isinstance(vb, (list, tuple)) else vb):
            out.append(f"{prefix}{k}")
    return out


def override_paths(cfg: "Config", overrides: Iterable[str] | Mapping[str, Any]) -> list[str]:
    """The dotted paths that `overrides` name (bare names resolved as apply_overrides does)."""
    leaves = _leaf_paths(cfg)
    return [_resolve_key(leaves, k) for k, _ in _override_items(overrides)]


# ----------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------


def _preset_cpu() -> Config:
    # The default: the 24,000-step recipe of `long` on images box-downsampled 2x before the
    # encoder (a 56x56 crop seen as 28x28), ~3x cheaper a step on a 2-core CPU, so that the
    # default `make paper` trains policies that succeed (docs/policies.md, "CPU preset").
    return Config(name="cpu", policy=PolicyConfig(image_downsample=2),
                  train=TrainConfig(batch_size=32, num_steps=24_000, lr=3e-4, warmup_steps=200,
                                    val_every=4000, checkpoint_every=2000))


def _preset_tiny() -> Config:
    # Same task and image size as `cpu`, so `tiny` trains on the default demos too; models and
    # training lengths shrink (in their sections: 100 steps, one validation), and for the smoke
    # test (`make paper CONFIG=tiny`, its own demos in data/screw-tiny): 20 demos, and a 20 s
    # timeout (the demos take 130-160 steps; barely trained policies run to the timeout).
    return Config(
        name="tiny",
        sim=SimConfig(max_steps=200),
        data=DataConfig(num_episodes=20, batch_envs=20),
        # one U-Net level: the smoke test is bound by XLA compiles, and a second level costs ~1/3
        # more compile time of every diffusion program (train step, validation, sampling)
        policy=PolicyConfig(encoder_dim=16, encoder_channels=(16, 16, 32), down_dims=(16,), n_groups=4,
                            diffusion_step_embed_dim=16, step_embed_dim=8),
        train=TrainConfig(batch_size=16, num_steps=100, lr=1e-3, warmup_steps=10, log_every=10,
                          val_every=100, val_batches=2, checkpoint_every=50),
        act=ActConfig(hidden_dim=32, num_heads=4, dim_feedforward=64, enc_layers=1, dec_layers=1,
                      cvae_layers=1, latent_dim=8),
    )


def _preset_paper() -> Config:
    return Config(
        name="paper",
        sim=SimConfig(image_height=240, image_width=320),
        policy=PolicyConfig(encoder="resnet18_gn", encoder_dim=512, encoder_pool="avgpool",
                            crop_height=216, crop_width=288,
                            down_dims=(512, 1024, 2048), kernel_size=5, n_groups=8,
                            diffusion_step_embed_dim=128, step_embed_dim=64),
        train=TrainConfig(batch_size=64, num_steps=100_000, lr=1e-4, warmup_steps=500,
                          val_every=5000, checkpoint_every=5000, log_every=100),
        act=ActConfig(hidden_dim=512, num_heads=8, dim_feedforward=3200, enc_layers=4, dec_layers=1,
                      cvae_layers=4, latent_dim=32),
    )


def _preset_long() -> Config:
    # The `cpu` recipe on full-resolution crops (56x56 into the encoder), ~3x slower a step: the
    # preset of the earlier full-resolution results (docs/evaluation.md). Same sim and data
    # sections as `cpu`, so it trains on the `cpu` demos.
    cpu = _preset_cpu()
    return replace(cpu, name="long", policy=replace(cpu.policy, image_downsample=1))


PRESETS = {"tiny": _preset_tiny, "cpu": _preset_cpu, "long": _preset_long, "paper": _preset_paper}


def get_config(name: str = "cpu", overrides: Iterable[str] | Mapping[str, Any] = ()) -> Config:
    """The preset `name` with `key=value` overrides applied, validated.

    If the (overridden) policy.name has a preset (PolicyEntry.preset), its adjustments of the
    preset (e.g. act: ACT's train settings) come first and the
    user's overrides are applied on top of them, so an explicit override always wins.
    """
    if name not in PRESETS:
        raise ConfigError(f"config {name!r}: unknown preset (choose from {', '.join(PRESETS)})")
    base = PRESETS[name]()
    if not isinstance(overrides, Mapping):
        overrides = list(overrides)
    cfg = apply_overrides(base, overrides)
    policy_preset = policy_entry(cfg.policy.name).preset
    if policy_preset is not None:  # per-policy settings, then the user's overrides on top
        cfg = apply_overrides(apply_overrides(base, policy_preset(base)), overrides)
    cfg.validate()
    return cfg


# ----------------------------------------------------------------------------------------------
# Overrides, (de)serialisation
# ----------------------------------------------------------------------------------------------


def _positive(obj: Any, *names: str) -> None:
    section = _SECTION_NAMES.get(type(obj).__name__, type(obj).__name__)
    for n in names:
        v = getattr(obj, n)
        if v <= 0:
            raise ConfigError(f"{section}.{n}={v}: must be > 0")


_SECTION_NAMES = {"SimConfig": "sim", "DataConfig": "data", "PolicyConfig": "policy",
                  "TrainConfig": "train", "ActConfig": "act", "ServeConfig": "serve"}


def _leaf_paths(cfg: Any, prefix: str = "") -> dict[str, tuple[Any, dataclasses.Field]]:
    out: dict[str, tuple[Any, dataclasses.Field]] = {}
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        path = f"{prefix}{f.name}"
        if is_dataclass(v):
            out.update(_leaf_paths(v, path + "."))
        else:
            out[path] = (hints[f.name], f)
    return out


def _parse(path: str, typ: Any, raw: Any) -> Any:
    if not isinstance(raw, str):
        return raw
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = raw.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        if typ is str:
            return raw
        if origin is typing.Union or origin is types.UnionType:
            args = [a for a in typing.get_args(typ) if a is not type(None)]
            if raw.strip().lower() in ("none", "null", ""):
                return None
            return _parse(path, args[0], raw)
        if origin is tuple:
            (elem, *_rest) = typing.get_args(typ)
            parts = [p for p in raw.replace("(", "").replace(")", "").split(",") if p.strip()]
            return tuple(_parse(path, elem, p.strip()) for p in parts)
    except ValueError:
        raise ConfigError(f"{path}={raw!r}: not a valid {getattr(typ, '__name__', typ)}") from None
    raise ConfigError(f"{path}: cannot parse a value of type {typ} from the command line")


def _override_items(overrides: Iterable[str] | Mapping[str, Any]) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return list(overrides.items())
    items: list[tuple[str, Any]] = []
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r}: expected key=value")
        k, v = ov.split("=", 1)
        items.append((k.strip(), v))
    return items


def _resolve_key(leaves: Mapping[str, Any], key: str) -> str:
    if key in leaves:
        return key
    matches = [p for p in leaves if p.rsplit(".", 1)[-1] == key]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise ConfigError(f"{key}: unknown config field")
    raise ConfigError(f"{key}: ambiguous config field, say one of {', '.join(matches)}")


def apply_overrides(cfg: Config, overrides: Iterable[str] | Mapping[str, Any]) -> Config:
    """Return `cfg` with overrides (`"a.b=v"` strings or a mapping) applied; unknown keys raise."""
    leaves = _leaf_paths(cfg)
    for key, raw in _override_items(overrides):
        path = _resolve_key(leaves, key)
        typ, _ = leaves[path]
        cfg = _replace_path(cfg, path.split("."), _parse(path, typ, raw))
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    if len(parts) == 1:
        return replace(obj, **{parts[0]: value})
    child = getattr(obj, parts[0])
    return replace(obj, **{parts[0]: _replace_path(child, parts[1:], value)})


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


# Settings added after runs and datasets were written, and the value a saved config (a run's
# config.json or checkpoint, a dataset summary's fingerprint) without them was made with: the
# task was the screwing task; before the variants it was `legacy`, and every cycle had its return
# stroke, the cycles had no timing spread of their own and the bolt sank 0.4 mm a cycle; no run
# was tracked; ACT had no step token and sampled with z = 0.
ADDED_LATER = {"sim": {"task": "screw", "task_variant": "legacy", "final_return": True,
                       "cycle_speed_spread": 0.0, "cycle_pause_steps": 0, "bolt_sink_mm": 0.4},
               "train": {"tracker": "none", "tracker_project": "cfgdp_jax"},
               "act": {"step_token": False, "z_mode": "zero"}}


def with_settings_added_later(saved: Mapping[str, Any]) -> dict:
    """A copy of a saved `to_dict` config (or of any dict of its sections) with each setting of
    ADDED_LATER that it lacks filled in with the value it was made with."""
    out = dict(saved)
    for section, values in ADDED_LATER.items():
        if isinstance(out.get(section), Mapping):
            out[section] = {**values, **out[section]}
    return out


def from_dict(d: Mapping[str, Any], cls: type = Config) -> Any:
    """Rebuild a config from `to_dict` output (e.g. a run's config.json). Unknown keys raise."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}")
    kwargs = {}
    for k, v in d.items():
        t = hints[k]
        if isinstance(t, type) and is_dataclass(t):
            kwargs[k] = from_dict(v, t)
        elif typing.get_origin(t) is tuple and isinstance(v, list):
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)
