"""The policy interface shared by diffusion policies and ACT (docs/CONTRACTS.md, "Policies").

Batch (all normalised, see normalizer.py), B = batch, T_o = obs_horizon:
    <camera>     float32 [B, T_o, H, W, 3] in [-1, 1], one key per camera of DataSpec.cameras
    qpos         float32 [B, T_o, J] in [-1, 1]
    timestep     float32 [B, T_o]  raw S_t (control steps since the episode start)
    action       float32 [B, horizon, A] in [-1, 1]  (training only; absent in `Obs`)
Action index T_o - 1 of a predicted chunk is the action at the current (last observed) frame;
the executed actions are chunk[T_o - 1 : T_o - 1 + T_a] (executor.executed_slice).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax

Params = Any
Batch = dict
Obs = dict
PRNGKey = jax.Array

class DataSpec(NamedTuple):
    """What a policy needs to know about the data (sizes in pixels, S_t in control steps).

    cameras: the data's cameras (data/features.CameraFeature: name, stored size, optional crop
    and input size), one image encoder each, in this order; () means the simulator's cameras
    at image_height x image_width (the defaults below are the simulator's joint counts).
    `spec_from_features` builds one from a dataset's features."""

    image_height: int
    image_width: int
    action_dim: int = 7
    qpos_dim: int = 7
    s_scale: float = 600.0  # S_t is fed to the step embedding as S_t / s_scale (sim.max_steps)
    cameras: tuple = ()


def spec_from_features(features, s_scale: float) -> DataSpec:
    """The DataSpec of a dataset's features (data/features.RobotFeatures)."""
    first = features.cameras[0]
    return DataSpec(image_height=first.height, image_width=first.width, action_dim=features.action_dim,
                    qpos_dim=features.qpos_dim, s_scale=float(s_scale), cameras=tuple(features.cameras))


def spec_cameras(spec: DataSpec) -> tuple:
    """The spec's cameras (CameraFeature), the simulator's when it names none."""
    if spec.cameras:
        return tuple(spec.cameras)
    from cfgdp_jax.data.features import simulator_features

    return simulator_features(spec.image_height, spec.image_width).cameras


def spec_json(spec: DataSpec) -> dict:
    """The spec as the checkpoint stores it (the cameras go into the features beside it)."""
    return {k: v for k, v in spec._asdict().items() if k != "cameras"}


class Policy(NamedTuple):
    """A policy as pure functions (all closing over config and DataSpec).

    init(key) -> params
    loss(params, batch, key) -> (scalar loss, dict of scalar metrics)
    sample(params, obs, key, guidance) -> (normalised action chunk [B, horizon, action_dim],
        lam [B]): guidance is a diffusion/guidance.Guidance (the run's, passed explicitly);
        lam is the guidance factor the sampler used (CFG variants: lambda(S_t) at the last
        observed frame; cfgdp-nocfg: 1; dp and ACT, unguided: 0)
    execution: how chunks become executed actions, one of executor.MODES: "chunk" (call every
        T_a steps, execute chunk[T_o-1 : T_o-1+T_a]) or "temporal_ensemble" (ACT: call every
        step, average the overlapping predictions; policies/ensembling.py)
    Optional extras (None when a policy has no such notion):
    sample_lambda(params, obs, key, lam [B]) -> chunk: CFG sampling with an explicit lambda
    sample_branch(params, obs, key, cond: bool) -> chunk: one branch only (tests, analysis)
    eval_loss(params, batch) -> scalar: the loss in evaluation mode (no dropout, no crop or
        latent noise), for a policy whose training loss draws more than its objective's noise
        (ACT: dropout masks); validation logs it beside the training-mode loss
    """

    name: str
    init: Callable[[PRNGKey], Params]
    loss: Callable[[Params, Batch, PRNGKey], tuple[jax.Array, dict]]
    sample: Callable[..., tuple[jax.Array, jax.Array]]
    obs_horizon: int = 2
    horizon: int = 16
    action_horizon: int = 8
    execution: str = "chunk"
    sample_lambda: Optional[Callable[..., jax.Array]] = None
    sample_branch: Optional[Callable[..., jax.Array]] = None
    eval_loss: Optional[Callable[..., jax.Array]] = None

