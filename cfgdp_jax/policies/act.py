"""ACT: Action Chunking with Transformers (Zhao et al. 2023), the `act` policy, in pure JAX.

Architecture (matching tonyzhaozh/act `detr/models/detr_vae.py`; docs/act.md lists choices):

CVAE encoder (training only), tokens [CLS, joint state, action_1..action_K] (K = chunk length)
    = [cls_embed, dense(qpos), dense(a_k)] + fixed 1-D sinusoidal positions; a post-norm
    transformer encoder (`cvae_layers`); dense(CLS output) -> (mu, logvar) of a `latent_dim`-D z.
    Padded chunk steps (optional `action_is_pad`) are masked as keys. z = mu + exp(logvar/2) eps.
Observation: the last T_o = policy.obs_horizon frames (the presets' T_o = 2; the original:
    T_o = 1, the current frame only). Every frame of both cameras goes through ONE shared
    image encoder trunk (policy.encoder, read as a spatial feature map [h, w, C]), a 1x1 projection to the width D,
    2-D sine position embeddings (DETR, normalised; the same embedding for both cameras, as the
    reference concatenates the per-camera maps along width). With T_o > 1 a learned frame
    embedding [T_o, D] is added to the image tokens of each frame (their content), so the
    tokens of the previous frame are told apart from the current one's. The joint state token
    is dense(state_vector(qpos window)): the current qpos, then its changes between the frames.
Transformer encoder over [dense(z), dense(state), image tokens (frame-major: frame 0 head,
    frame 0 wrist, frame 1 head, ...)] with positions [learned, learned, sine 2-D, ...]
    (`enc_layers`). act.step_token (beyond the original; the paper's `act-step` row) adds one
    token after the state token: dense(S_t / s_scale) of the current frame (s_scale as the
    diffusion policies' step embedding), with a learned position of its own.
Decoder: K learned queries (query_embed, zero targets) attend the memory (`dec_layers`, final
    layer norm); dense -> K actions of 7 (normalised joint targets).
Chunk: K = policy.horizon actions from the first observed frame on (the windows' convention,
    base.py): action index T_o - 1 is the current frame's (index 0 for T_o = 1).
Loss: masked L1 between predicted and demonstrated chunk + kl_weight * KL(q(z|.) || N(0, I)),
    KL summed over latent dims, averaged over the batch (as the reference). Inference: z = 0
    (act.z_mode=zero, the original: deterministic), or z drawn from the prior N(0, I) at every
    call (act.z_mode=prior: stochastic, one draw per batch row).

All functions are pure; `make_act_policy(cfg, spec)` closes over the config and returns the
`Policy` (base.py) with obs_horizon T_o and execution "temporal_ensemble" (ensembling.py,
over chunk[T_o - 1:]) or "chunk" (chunk[T_o - 1 : T_o - 1 + T_a]) when act.temporal_ensemble is off.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from cfgdp_jax.config import ActConfig, Config, ConfigError, PolicyConfig
from cfgdp_jax.nn import encoders
from cfgdp_jax.nn import transformer
from cfgdp_jax.nn.layers import dense_apply
from cfgdp_jax.policies import observation
from cfgdp_jax.policies.base import DataSpec, Policy, spec_cameras

Array = jax.Array
Params = dict[str, Any]

# ----------------------------------------------------------------------------------------------
# The image trunk as a spatial feature map (the encoders' trunks without their pooling heads)
# ----------------------------------------------------------------------------------------------


def backbone_init(key: Array, pcfg: PolicyConfig) -> tuple[Params, int]:
    """Parameters of the shared image trunk and its output channels C.

    small_cnn: encoders.small_cnn_init's conv stack (channels = policy.encoder_channels);
    resnet18_gn: encoders.resnet18_gn_init (C = 512). Pooling heads are not created.
    """
    if pcfg.encoder == "resnet18_gn":
        return encoders.resnet18_gn_init(key, 3, feature="avgpool"), 512
    p = encoders.small_cnn_init(key, 3, channels=pcfg.encoder_channels, pool="avgpool", feature_dim=1)
    p = {k: v for k, v in p.items() if k.startswith("conv")}  # drop the dense head
    return p, int(pcfg.encoder_channels[-1])


def backbone_apply(p: Params, x: Array, fpg: int = 16) -> Array:
    """Images [N, H, W, 3] -> feature map [N, h, w, C] (the trunk of the pooled encoders)."""
    if "stem" in p:  # ResNet-18 with GroupNorm: layer4 output, stride 32
        return encoders.resnet18_gn_features(p, x, features_per_group=fpg)
    return encoders.small_cnn_features(p, x, features_per_group=fpg)


def feature_map_shape(pcfg: PolicyConfig, spec: DataSpec) -> tuple[int, int, int]:
    """(h, w, C) of one camera's feature map for the configured crop (computed by tracing)."""
    ch, cw = observation.encoder_image_shape(pcfg, spec)
    p, _ = jax.eval_shape(lambda k: backbone_init(k, pcfg), jax.random.PRNGKey(0))
    out = jax.eval_shape(backbone_apply, p, jax.ShapeDtypeStruct((1, ch, cw, 3), jnp.float32))
    return tuple(int(s) for s in out.shape[1:])  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------


def act_init(key: Array, acfg: ActConfig, pcfg: PolicyConfig, spec: DataSpec, chunk: int,
             obs_horizon: int = 1) -> Params:
    """All ACT parameters for chunk length `chunk` (control steps) and T_o = `obs_horizon`
    observed frames (T_o > 1 adds `frame_embed` [T_o, D]; the state projection reads T_o * 7)."""
    d, ff, lat = acfg.hidden_dim, acfg.dim_feedforward, acfg.latent_dim
    k = iter(jax.random.split(key, 16))
    backbone, c = backbone_init(next(k), pcfg)
    params = {
        "backbone": backbone,
        "input_proj": transformer.linear_init(next(k), c, d),  # 1x1 conv of the feature map
        "qpos_proj": transformer.linear_init(next(k), obs_horizon * spec.qpos_dim, d),
        "latent_out_proj": transformer.linear_init(next(k), lat, d),
        "additional_pos": transformer.learned_position_init(next(k), 2, d),  # latent, proprio tokens
        "query_embed": transformer.learned_position_init(next(k), chunk, d),
        "encoder": transformer.encoder_init(next(k), acfg.enc_layers, d, ff, final_norm=acfg.pre_norm),
        "decoder": transformer.decoder_init(next(k), acfg.dec_layers, d, ff),
        "action_head": transformer.linear_init(next(k), d, spec.action_dim),
        "cvae": {
            "cls": transformer.learned_position_init(next(k), 1, d),
            "action_proj": transformer.linear_init(next(k), spec.action_dim, d),
            "joint_proj": transformer.linear_init(next(k), spec.qpos_dim, d),
            "encoder": transformer.encoder_init(next(k), acfg.cvae_layers, d, ff, final_norm=acfg.pre_norm),
            "latent_proj": transformer.linear_init(next(k), d, 2 * lat),
        },
    }
    if obs_horizon > 1:  # drawn last: T_o = 1 keeps the parameters of the original layout
        params["frame_embed"] = transformer.learned_position_init(next(k), obs_horizon, d)
    if acfg.step_token:  # after those: a run without the token keeps its parameters
        k_proj, k_pos = jax.random.split(next(k))
        params["step_proj"] = transformer.linear_init(k_proj, 1, d)
        params["step_pos"] = transformer.learned_position_init(k_pos, 1, d)
    return params


def state_vector(qpos: Array) -> Array:
    """The joint-state input of the state token: qpos window [B, T, 7] -> [B, T * 7] =
    [q_T, q_T - q_{T-1}, ..., q_2 - q_1] (the current state, then its changes, newest first).
    T = 1: the current qpos, as the original."""
    q = qpos.astype(jnp.float32)
    diffs = [q[:, j] - q[:, j - 1] for j in range(q.shape[1] - 1, 0, -1)]
    return jnp.concatenate([q[:, -1]] + diffs, axis=-1)


def posterior(params: Params, qpos: Array, actions: Array, acfg: ActConfig,
              is_pad: Array | None = None, rng: Array | None = None) -> tuple[Array, Array]:
    """CVAE encoder q(z | qpos, chunk): qpos [B, 7], actions [B, K, 7] (normalised), optional
    is_pad bool [B, K] -> (mu, logvar), each [B, latent_dim]."""
    p = params["cvae"]
    b, kk, _ = actions.shape
    d = acfg.hidden_dim
    tokens = jnp.concatenate([
        jnp.broadcast_to(p["cls"]["embedding"][None], (b, 1, d)),
        dense_apply(p["joint_proj"], qpos)[:, None],
        dense_apply(p["action_proj"], actions),
    ], axis=1)  # [B, K + 2, D]
    pos = jnp.asarray(transformer.sinusoidal_position_1d(kk + 2, d))[None]
    mask = None
    if is_pad is not None:
        mask = jnp.concatenate([jnp.zeros((b, 2), bool), is_pad.astype(bool)], axis=1)
    h = transformer.encoder_apply(p["encoder"], tokens, pos, num_heads=acfg.num_heads,
                         pre_norm=acfg.pre_norm, key_padding_mask=mask,
                         dropout_rate=acfg.dropout, rng=rng)
    stats = dense_apply(p["latent_proj"], h[:, 0])
    return stats[:, :acfg.latent_dim], stats[:, acfg.latent_dim:]


def decode(params: Params, images: Array, state: Array, z: Array, acfg: ActConfig,
           rng: Array | None = None, step: Array | None = None) -> Array:
    """The CVAE decoder (the policy): images [B, T_o, n_cams, h, w, 3] (cropped, [-1, 1]),
    state [B, T_o * 7] (state_vector), z [B, latent_dim] -> normalised action chunk [B, K, 7].
    step [B]: S_t / s_scale of the current frame, read by the parameters of act.step_token
    (and required by them)."""
    b, t_o, n_cams = images.shape[:3]
    d = acfg.hidden_dim
    fmap = backbone_apply(params["backbone"], images.reshape((b * t_o * n_cams,) + images.shape[3:]))
    _, fh, fw, _ = fmap.shape
    feats = dense_apply(params["input_proj"], fmap).reshape(b, t_o, n_cams * fh * fw, d)
    n_frames = params["frame_embed"]["embedding"].shape[0] if "frame_embed" in params else 1
    if n_frames != t_o:
        raise ValueError(f"act decode: images hold {t_o} frames, the parameters were built for "
                         f"policy.obs_horizon={n_frames}")
    if t_o > 1:  # which frame each image token comes from (added to the content)
        feats = feats + params["frame_embed"]["embedding"][None, :, None, :]
    feats = feats.reshape(b, t_o * n_cams * fh * fw, d)
    img_pos = jnp.asarray(transformer.sine_position_2d(fh, fw, d)).reshape(fh * fw, d)
    extra_pos, extra = [], []
    if "step_proj" in params:  # the S_t token, after the state token
        if step is None:
            raise ValueError("act decode: the parameters have a step token (act.step_token); pass step")
        extra_pos = [params["step_pos"]["embedding"]]
        extra = [dense_apply(params["step_proj"], step.astype(jnp.float32)[:, None])[:, None]]
    pos = jnp.concatenate([params["additional_pos"]["embedding"]] + extra_pos
                          + [img_pos] * (t_o * n_cams), axis=0)[None]  # [1, 2 (+1) + T_o n_cams h w, D]
    src = jnp.concatenate([dense_apply(params["latent_out_proj"], z)[:, None],
                           dense_apply(params["qpos_proj"], state)[:, None], *extra, feats], axis=1)
    r_enc, r_dec = (None, None) if rng is None else tuple(jax.random.split(rng))
    memory = transformer.encoder_apply(params["encoder"], src, pos, num_heads=acfg.num_heads,
                              pre_norm=acfg.pre_norm, dropout_rate=acfg.dropout, rng=r_enc)
    queries = params["query_embed"]["embedding"][None]  # [1, K, D]
    tgt = jnp.zeros((b,) + queries.shape[1:], memory.dtype)
    hs = transformer.decoder_apply(params["decoder"], tgt, memory, query_pos=queries, memory_pos=pos,
                          num_heads=acfg.num_heads, pre_norm=acfg.pre_norm,
                          dropout_rate=acfg.dropout, rng=r_dec)
    return dense_apply(params["action_head"], hs)


def kl_divergence(mu: Array, logvar: Array) -> Array:
    """KL(N(mu, exp(logvar)) || N(0, I)) summed over the latent dims, averaged over the batch:
    mean_b sum_j -0.5 (1 + logvar - mu^2 - exp(logvar)). mu, logvar [B, L] -> scalar."""
    return jnp.mean(jnp.sum(-0.5 * (1.0 + logvar - mu ** 2 - jnp.exp(logvar)), axis=-1))


def masked_l1(pred: Array, target: Array, is_pad: Array | None = None) -> Array:
    """Mean |pred - target| over the non-padded chunk steps (all steps if is_pad is None).
    pred, target [B, K, A]; is_pad bool [B, K]."""
    err = jnp.abs(pred - target)
    if is_pad is None:
        return jnp.mean(err)
    w = (~is_pad.astype(bool)).astype(err.dtype)[..., None]
    return jnp.sum(err * w) / jnp.maximum(jnp.sum(w) * err.shape[-1], 1.0)


def window_images(obs: dict, pcfg: PolicyConfig, spec: DataSpec, key: Array | None) -> Array:
    """The last T_o = policy.obs_horizon frames of every camera, cropped:
    [B, T_o, n_cams, ch, cw, 3]. key given: random crop (one offset per sample and camera,
    shared by the frames, so the motion between them is kept); None: centre crop."""
    t_o = pcfg.obs_horizon
    cams = spec_cameras(spec)
    keys = [None] * len(cams) if key is None else list(jax.random.split(key, len(cams)))
    out = []
    for c, k in zip(cams, keys):
        cam = c.name
        if obs[cam].shape[1] < t_o:
            raise ValueError(f"act: {cam} window holds {obs[cam].shape[1]} frames, "
                             f"policy.obs_horizon={t_o} needs {t_o}")
        out.append(observation.prepare_images(obs[cam][:, -t_o:], pcfg, spec, k, f"act: {cam}", c))
    return jnp.stack(out, axis=2).astype(jnp.float32)  # [B, T_o, n_cams, h, w, 3]


def window_state(obs: dict, pcfg: PolicyConfig) -> Array:
    """state_vector of the last T_o qpos of the window: [B, T_o * 7]."""
    t_o = pcfg.obs_horizon
    if obs["qpos"].shape[1] < t_o:
        raise ValueError(f"act: qpos window holds {obs['qpos'].shape[1]} frames, "
                         f"policy.obs_horizon={t_o} needs {t_o}")
    return state_vector(obs["qpos"][:, -t_o:])


def window_step(obs: dict, acfg: ActConfig, spec: DataSpec) -> Array | None:
    """The step token's input, S_t / s_scale of the window's current frame [B] (act.step_token),
    else None."""
    if not acfg.step_token:
        return None
    return obs["timestep"][:, -1].astype(jnp.float32) / spec.s_scale


def act_loss(params: Params, batch: dict, key: Array, acfg: ActConfig, pcfg: PolicyConfig,
             spec: DataSpec, *, train: bool = True) -> tuple[Array, dict]:
    """L1 + kl_weight * KL on a normalised batch (base.py), chunk = batch['action'] [B, K, 7];
    optional batch['action_is_pad'] bool [B, K]. train=False: no crop noise, no dropout,
    z = mu (the loss then measures the reconstruction of the mean latent)."""
    k_crop, k_cvae, k_z, k_dec = jax.random.split(key, 4)
    actions = batch["action"].astype(jnp.float32)
    is_pad = batch.get("action_is_pad")
    qpos = batch["qpos"][:, -1].astype(jnp.float32)  # the posterior reads the current state
    images = window_images(batch, pcfg, spec, k_crop if train else None)
    mu, logvar = posterior(params, qpos, actions, acfg, is_pad, k_cvae if train else None)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(k_z, mu.shape) if train else mu
    pred = decode(params, images, window_state(batch, pcfg), z, acfg, k_dec if train else None,
                  step=window_step(batch, acfg, spec))
    l1 = masked_l1(pred, actions, is_pad)
    kl = kl_divergence(mu, logvar)
    loss = l1 + acfg.kl_weight * kl
    return loss, {"l1": l1, "kl": kl, "loss": loss}


def act_sample(params: Params, obs: dict, acfg: ActConfig, pcfg: PolicyConfig,
               spec: DataSpec, key: Array | None = None) -> Array:
    """Inference: centre crop, no dropout, z = 0 (the prior mean; act.z_mode=zero) or z ~ N(0, I)
    drawn from `key`, one draw per row (act.z_mode=prior) -> chunk [B, K, 7]."""
    state = window_state(obs, pcfg)
    images = window_images(obs, pcfg, spec, None)
    shape = (state.shape[0], acfg.latent_dim)
    if acfg.z_mode == "prior":
        if key is None:
            raise ValueError("act: act.z_mode=prior draws z from the sampling key; pass one")
        z = jax.random.normal(key, shape, jnp.float32)
    else:
        z = jnp.zeros(shape, jnp.float32)
    return decode(params, images, state, z, acfg, step=window_step(obs, acfg, spec))


# ----------------------------------------------------------------------------------------------
# Policy
# ----------------------------------------------------------------------------------------------


def init_key(key: Array) -> Array:
    """A typed RBG key derived (deterministically) from a threefry key [2] uint32.

    Initialisation makes ~50 independent draws; XLA compiles each threefry draw separately
    (~0.2-0.5 s apiece on a 2-core CPU), while RngBitGenerator draws compile almost for free.
    The parameters are a pure function of `key` on a given backend, as with threefry.
    """
    kd = jax.random.key_data(key).reshape(-1)[:2].astype(jnp.uint32)
    return jax.random.wrap_key_data(jnp.concatenate([kd, kd ^ jnp.uint32(0x9E3779B9)]), impl="rbg")


def make_act_policy(cfg: Config, spec: DataSpec) -> Policy:
    """The `act` Policy: obs_horizon policy.obs_horizon (the act preset: 1), horizon
    policy.horizon, execution temporal_ensemble (every step) or chunk (every
    policy.action_horizon steps)."""
    pc, ac = cfg.policy, cfg.act
    if pc.name != "act":
        raise ConfigError(f"policy.name={pc.name!r}: make_act_policy builds 'act' only")
    chunk = pc.horizon
    if pc.obs_horizon >= chunk:
        raise ConfigError(f"policy.obs_horizon={pc.obs_horizon}: act needs obs_horizon < "
                          f"policy.horizon={chunk} (the chunk must reach past the current frame)")
    if ac.hidden_dim % 2 or ac.hidden_dim % ac.num_heads:
        raise ConfigError(f"act.hidden_dim={ac.hidden_dim}: must be even and divisible by "
                          f"act.num_heads={ac.num_heads}")
    shapes = {c.name: observation.encoder_image_shape(pc, spec, c) for c in spec_cameras(spec)}
    if len(set(shapes.values())) > 1:  # one backbone over all cameras' images, stacked
        raise ConfigError(f"act: the cameras' encoder inputs differ ({shapes}); act shares one "
                          f"backbone, so give every camera the same policy crop / input size")

    # jitted, and drawn from an RBG key: ~50 threefry draws take ~20 s to compile on this CPU
    init = jax.jit(lambda key: act_init(init_key(key), ac, pc, spec, chunk, pc.obs_horizon))

    def loss(params: Params, batch: dict, key: Array) -> tuple[Array, dict]:
        # crop offsets, dropout masks and z noise from an RBG key: cheaper to compile and to run
        return act_loss(params, batch, init_key(key), ac, pc, spec, train=True)

    def eval_loss(params: Params, batch: dict) -> Array:
        """The loss without dropout, crop noise or latent noise (z = mu): a function of the
        parameters and the batch alone, so validation values compare across runs and code."""
        return act_loss(params, batch, jax.random.PRNGKey(0), ac, pc, spec, train=False)[0]

    def sample(params: Params, obs: dict, key: Array, guidance=None) -> tuple[Array, Array]:
        """(chunk [B, K, 7], lam [B] = 0: ACT has no guidance); deterministic with z = 0 (the
        key unused), drawn from `key` with act.z_mode=prior."""
        del guidance
        chunk = act_sample(params, obs, ac, pc, spec, key if ac.z_mode == "prior" else None)
        return chunk, jnp.zeros(chunk.shape[:1], jnp.float32)

    return Policy(name="act", init=init, loss=loss, sample=sample, eval_loss=eval_loss, obs_horizon=pc.obs_horizon,
                  horizon=chunk, action_horizon=pc.action_horizon,
                  execution="temporal_ensemble" if ac.temporal_ensemble else "chunk")


__all__: list[str] = ["make_act_policy", "act_init", "posterior", "decode", "kl_divergence",
                      "masked_l1", "act_loss", "act_sample", "backbone_init", "backbone_apply",
                      "feature_map_shape", "window_images", "window_state", "window_step", "state_vector",
                      "init_key"]
