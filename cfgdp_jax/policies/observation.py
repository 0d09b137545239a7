"""The shared observation pipeline (DP, CFG-DP variants and ACT see the same inputs).

Per frame: each camera image is cropped (random crop while training, centre crop at inference;
one crop offset per sample and camera, shared by the T_o frames of the window so the motion
between them is preserved), encoded by that camera's own encoder (separate parameters per
camera, like the reference's per-key obs encoders), and the features of all cameras (the
data's, DataSpec.cameras) are concatenated with the normalised joint state:
F = n_cameras * D + J per frame (the simulator: 2 * D + 7).

S_t (cfgdp variants) is embedded separately, `step_features`, by one linear layer applied to
S_t / s_scale (s_scale = sim.max_steps, so the input lies in [0, 1]) into `step_embed_dim`
values per frame. The unconditional branch replaces the embedding by a learned null embedding
`null` [E]; cfgdp-nostep's conditional branch uses a learned constant `token` [E] instead of
the S_t embedding. The global condition of the U-Net is the per-frame concatenation flattened
over the T_o frames: [B, T_o * (F + E)].
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from cfgdp_jax.config import PolicyConfig
from cfgdp_jax.nn.encoders import resnet18_gn_apply, resnet18_gn_init, small_cnn_apply, small_cnn_init
from cfgdp_jax.nn.layers import dense_apply, dense_init
from cfgdp_jax.policies.base import DataSpec, Params, spec_cameras

STEP_MODES = ("embed", "token", "null")


def encoder_out_dim(pcfg: PolicyConfig) -> int:
    """D, the feature width of one camera image."""
    if pcfg.encoder == "resnet18_gn":
        return 512 if pcfg.encoder_pool == "avgpool" else 64  # 2 * 32 keypoints
    return pcfg.encoder_dim


def frame_dim(pcfg: PolicyConfig, spec: DataSpec) -> int:
    """F, the per-frame width without the step embedding: cameras + joint state."""
    return len(spec_cameras(spec)) * encoder_out_dim(pcfg) + spec.qpos_dim


def _camera(spec: DataSpec, camera):
    cams = spec_cameras(spec)
    if camera is None:
        return cams[0]
    if isinstance(camera, str):
        return next(c for c in cams if c.name == camera)
    return camera


def crop_shape(pcfg: PolicyConfig, spec: DataSpec, camera=None) -> tuple[int, int]:
    """(h, w) of a camera's crop in its pixels (the first camera's by default): the camera's own
    crop if its features give one, else policy.crop_height x crop_width (0: the full image)."""
    c = _camera(spec, camera)
    if c.crop is not None:
        return tuple(c.crop)
    ch, cw = pcfg.crop_height or c.height, pcfg.crop_width or c.width
    if ch > c.height or cw > c.width:
        raise ValueError(f"policy.crop_height x crop_width = {ch}x{cw}: larger than camera {c.name}'s "
                         f"{c.height}x{c.width} images")
    return ch, cw


def downsample_factor(pcfg: PolicyConfig, spec: DataSpec, camera=None) -> int:
    """The box-downsampling factor from a camera's crop to its encoder input: the camera's own
    input size if its features give one, else policy.image_downsample."""
    c = _camera(spec, camera)
    if c.input is None:
        return pcfg.image_downsample
    return crop_shape(pcfg, spec, c)[0] // c.input[0]


def encoder_image_shape(pcfg: PolicyConfig, spec: DataSpec, camera=None) -> tuple[int, int]:
    """(h, w) of what a camera's encoder sees: the crop, downsampled (downsample_factor)."""
    ch, cw = crop_shape(pcfg, spec, camera)
    f = downsample_factor(pcfg, spec, camera)
    return ch // f, cw // f


def downsample(img: jax.Array, factor: int) -> jax.Array:
    """Area (box) downsampling of images [..., H, W, C] by an integer factor: each output pixel
    is the mean of a factor x factor block (H and W must be multiples of factor)."""
    if factor == 1:
        return img
    h, w = img.shape[-3:-1]
    if h % factor or w % factor:
        raise ValueError(f"downsample: image {h}x{w} is not a multiple of the factor {factor}")
    # the sum of the factor**2 strided sub-images: one elementwise pass (a reduction over the
    # reshaped block axes ran ~7x slower on the CPU; the same values)
    x = img.astype(jnp.promote_types(img.dtype, jnp.float32))
    parts = [x[..., i::factor, j::factor, :] for i in range(factor) for j in range(factor)]
    acc = parts[0]
    for part in parts[1:]:
        acc = acc + part
    return (acc * (1.0 / (factor * factor))).astype(img.dtype)


def prepare_images(img: jax.Array, pcfg: PolicyConfig, spec: DataSpec, key: Optional[jax.Array],
                   where: str, camera=None) -> jax.Array:
    """A camera's images [B, T, H, W, 3] (in [-1, 1]) -> what its encoder sees [B, T, h, w, 3]:
    size check (the error names `where`), random crop (key given: training) or centre crop
    (key None: inference), then the downsampling (downsample_factor). One path for every
    policy, so training and inference see the same pixels. camera: its CameraFeature or name
    (default: the first)."""
    c = _camera(spec, camera)
    if img.shape[-3:-1] != (c.height, c.width):
        raise ValueError(f"{where} images are {img.shape[-3:-1]}, the policy expects "
                         f"{(c.height, c.width)}")
    ch, cw = crop_shape(pcfg, spec, c)
    img = random_crop(key, img, ch, cw) if key is not None else center_crop(img, ch, cw)
    return downsample(img, downsample_factor(pcfg, spec, c))


def _encoder_init(key, pcfg: PolicyConfig) -> Params:
    if pcfg.encoder == "resnet18_gn":
        return resnet18_gn_init(key, 3, feature=pcfg.encoder_pool)
    return small_cnn_init(key, 3, channels=pcfg.encoder_channels, feature_dim=pcfg.encoder_dim,
                          pool=pcfg.encoder_pool)


def _encoder_apply(pcfg: PolicyConfig, p: Params, x: jax.Array) -> jax.Array:
    if pcfg.encoder == "resnet18_gn":
        return resnet18_gn_apply(p, x)
    return small_cnn_apply(p, x)


def obs_init(key: jax.Array, pcfg: PolicyConfig, spec: DataSpec, *, step: bool) -> Params:
    """Encoder params per camera; with step=True also the S_t embedding, null and token.

    {<camera>: enc for each camera[, 'step': dense(1 -> E), 'null': [E], 'token': [E]]}
    (the simulator's: {'head': enc, 'wrist': enc, ...})
    """
    cams = [c.name for c in spec_cameras(spec)]
    keys = jax.random.split(key, len(cams) + 3)
    p = {cam: _encoder_init(k, pcfg) for cam, k in zip(cams, keys)}
    if step:
        e = pcfg.step_embed_dim
        p["step"] = dense_init(keys[-3], 1, e)
        p["null"] = jax.random.normal(keys[-2], (e,), jnp.float32)
        p["token"] = jax.random.normal(keys[-1], (e,), jnp.float32)
    return p


def random_crop(key: jax.Array, img: jax.Array, ch: int, cw: int) -> jax.Array:
    """img [B, T, H, W, C] -> [B, T, ch, cw, C]; one uniform offset per sample (shared over T)."""
    b, t, h, w, c = img.shape
    ky, kx = jax.random.split(key)
    ys = jax.random.randint(ky, (b,), 0, h - ch + 1)
    xs = jax.random.randint(kx, (b,), 0, w - cw + 1)

    def one(im, y, x):
        return jax.lax.dynamic_slice(im, (0, y, x, 0), (t, ch, cw, c))

    return jax.vmap(one)(img, ys, xs)


def center_crop(img: jax.Array, ch: int, cw: int) -> jax.Array:
    """img [..., H, W, C] -> [..., ch, cw, C], the centre (offset (H - ch) // 2, (W - cw) // 2)."""
    h, w = img.shape[-3], img.shape[-2]
    y, x = (h - ch) // 2, (w - cw) // 2
    return img[..., y:y + ch, x:x + cw, :]


def compute_dtype(pcfg: PolicyConfig):
    """The dtype of the networks' matmuls and convolutions (policy.compute_dtype)."""
    return jnp.bfloat16 if pcfg.compute_dtype == "bfloat16" else jnp.float32


def cast_params(params: Params, dtype) -> Params:
    """Floating leaves of `params` cast to `dtype` (inference copies; training keeps float32)."""
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def encode_frames(params: Params, obs: dict, pcfg: PolicyConfig, spec: DataSpec, *,
                  key: Optional[jax.Array] = None) -> jax.Array:
    """Per-frame features [B, T_o, F] from obs (each camera [B, T_o, H, W, 3] in [-1, 1], qpos).

    key given: training (random crop); key None: inference (centre crop).
    """
    feats = []
    cams = spec_cameras(spec)
    keys = jax.random.split(key, len(cams)) if key is not None else [None] * len(cams)
    for cam, k in zip(cams, keys):
        img = prepare_images(obs[cam.name], pcfg, spec, k, f"encode_frames: {cam.name}", cam)
        feats.append(_encoder_apply(pcfg, params[cam.name], img.astype(compute_dtype(pcfg))))
    feats.append(obs["qpos"].astype(jnp.float32))
    return jnp.concatenate([f.astype(jnp.float32) for f in feats], axis=-1)


def step_features(params: Params, timestep: jax.Array, spec: DataSpec, source: str,
                  drop: Optional[jax.Array] = None) -> jax.Array:
    """[B, T_o, E] step features. timestep float [B, T_o] raw S_t (control steps).

    source: 'embed' (linear embedding of S_t / s_scale), 'token' (the learned constant condition
    token of cfgdp-nostep; S_t unused) or 'null' (the null embedding of the unconditional
    branch). drop: optional bool [B]; rows where True get the null embedding (condition dropout).
    """
    b, t = timestep.shape
    e = params["null"].shape[0]
    null = jnp.broadcast_to(params["null"], (b, t, e))
    if source == "null":
        return null
    if source == "token":
        out = jnp.broadcast_to(params["token"], (b, t, e))
    elif source == "embed":
        out = dense_apply(params["step"], (timestep.astype(jnp.float32) / spec.s_scale)[..., None])
    else:
        raise ValueError(f"step_features: source={source!r} must be one of {STEP_MODES}")
    if drop is None:
        return out
    return jnp.where(jnp.asarray(drop)[:, None, None], null, out)


def global_cond(frames: jax.Array, step: Optional[jax.Array] = None) -> jax.Array:
    """frames [B, T_o, F] (+ step [B, T_o, E]) -> [B, T_o * (F + E)]."""
    x = frames if step is None else jnp.concatenate([frames, step.astype(frames.dtype)], axis=-1)
    return x.reshape(x.shape[0], -1)
