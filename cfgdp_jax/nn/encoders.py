"""Image encoders: ResNet-18 with GroupNorm (paper config) and a small strided CNN (CPU config).

Both take NHWC float images (any leading batch axes: `[..., H, W, C]`, e.g. `[B, T_o, H, W, 3]`)
and return one feature vector per image `[..., D]`. Inputs are expected roughly zero-mean, unit
scale: the shared observation pipeline feeds images in [-1, 1] (ImageNet normalisation works
too; the encoders are trained from scratch, so either is fine).

GroupNorm replaces BatchNorm as in the reference's `replace_bn_with_gn`: GroupNorm(C // 16, C)
(`features_per_group=16`). No running statistics exist, so there is no train/eval mode.
The pooling head is read from the parameter keys ('spatial_softmax' present or not), and the
group counts from the channel counts, so `apply` needs no settings besides
`features_per_group` (which must equal the one given to `init`).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp

from cfgdp_jax.nn.layers import (
    Array, Params, ParamSpec, conv2d_apply, conv2d_spec, dense_apply, dense_spec,
    group_norm_apply, group_norm_spec, init_from_spec, max_pool2d, relu, spatial_softmax_apply,
    spatial_softmax_spec,
)

__all__ = ["resnet18_gn_init", "resnet18_gn_apply", "small_cnn_init", "small_cnn_apply"]

_POOLS = ("avgpool", "spatial_softmax")


def _flatten_images(x: Array, name: str) -> tuple[Array, tuple[int, ...]]:
    if x.ndim < 4:
        raise ValueError(f"{name}: expected images [..., H, W, C], got shape {x.shape}")
    lead = x.shape[:-3]
    return x.reshape((-1,) + x.shape[-3:]), lead


def _gn(p: Params, x: Array, fpg: int) -> Array:
    c = x.shape[-1]
    return group_norm_apply(p, x, groups=max(1, c // fpg))


def _kaiming_normal_fan_out(kh: int, kw: int, cin: int, cout: int) -> ParamSpec:
    """torchvision ResNet conv init: kaiming_normal_(mode='fan_out', nonlinearity='relu')."""
    return ParamSpec("normal", (kh, kw, cin, cout), math.sqrt(2.0 / (cout * kh * kw)))


def _check_pool(name: str, feature: str) -> None:
    if feature not in _POOLS:
        raise ValueError(f"{name}: feature={feature!r} must be one of {_POOLS}")


def _check_fpg(name: str, channels: Sequence[int], fpg: int) -> None:
    for c in channels:
        if c % max(1, c // fpg):
            raise ValueError(f"{name}: GroupNorm(C // {fpg}, C) needs C // {fpg} to divide C "
                             f"(C = {c})")


# ----------------------------------------------------------------------------------------------
# ResNet-18 with GroupNorm
# ----------------------------------------------------------------------------------------------

_RESNET18_STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))  # (width, stride of first block)


def resnet18_gn_init(key: Array, in_ch: int = 3, *, features_per_group: int = 16,
                     feature: str = "avgpool", num_kp: int = 32) -> Params:
    """torchvision resnet18 without fc, BatchNorm -> GroupNorm(C // features_per_group, C).

    feature: 'avgpool' (global mean of the 512-channel map -> D = 512) or 'spatial_softmax'
    (robomimic-style 1x1 conv to num_kp maps + soft-argmax -> D = 2 * num_kp).
    Convs have no bias and torchvision's kaiming-normal (fan_out) init; norms scale 1, bias 0.
    features_per_group: channels per GroupNorm group (groups = C // features_per_group).
    """
    fpg = features_per_group
    _check_pool("resnet18_gn_init", feature)
    _check_fpg("resnet18_gn_init", [w for w, _ in _RESNET18_STAGES], fpg)
    p: dict = {"stem": {"conv": {"w": _kaiming_normal_fan_out(7, 7, in_ch, 64)},
                          "norm": group_norm_spec(64)}}
    cin = 64
    for s, (width, stride) in enumerate(_RESNET18_STAGES):
        for b in range(2):
            st = stride if b == 0 else 1
            blk: dict = {
                "conv1": {"w": _kaiming_normal_fan_out(3, 3, cin, width)},
                "norm1": group_norm_spec(width),
                "conv2": {"w": _kaiming_normal_fan_out(3, 3, width, width)},
                "norm2": group_norm_spec(width),
            }
            if st != 1 or cin != width:
                blk["down_conv"] = {"w": _kaiming_normal_fan_out(1, 1, cin, width)}
                blk["down_norm"] = group_norm_spec(width)
            p[f"layer{s + 1}_{b}"] = blk
            cin = width
    if feature == "spatial_softmax":
        p["spatial_softmax"] = spatial_softmax_spec(512, num_kp)
    return init_from_spec(key, p)


def _basic_block(p: Params, x: Array, stride: int, fpg: int) -> Array:
    out = relu(_gn(p["norm1"], conv2d_apply(p["conv1"], x, stride=stride, padding=1), fpg))
    out = _gn(p["norm2"], conv2d_apply(p["conv2"], out, padding=1), fpg)
    if "down_conv" in p:
        x = _gn(p["down_norm"], conv2d_apply(p["down_conv"], x, stride=stride, padding=0), fpg)
    return relu(out + x)


def _pool(p: Params, h: Array) -> Array:
    """The pooling head: spatial soft-argmax if the params have one, else global average pool."""
    if "spatial_softmax" in p:
        return spatial_softmax_apply(p["spatial_softmax"], h)
    return jnp.mean(h.astype(jnp.promote_types(h.dtype, jnp.float32)), axis=(1, 2)).astype(h.dtype)


def resnet18_gn_features(p: Params, x: Array, *, features_per_group: int = 16) -> Array:
    """The trunk: images `[N, H, W, C]` -> layer-4 feature map `[N, ceil(H/32), ceil(W/32), 512]`
    (no pooling head; ACT turns it into tokens)."""
    fpg = features_per_group
    h = conv2d_apply(p["stem"]["conv"], x, stride=2, padding=3)
    h = max_pool2d(relu(_gn(p["stem"]["norm"], h, fpg)), window=3, stride=2, padding=1)
    for s, (_, stride) in enumerate(_RESNET18_STAGES):
        for b in range(2):
            h = _basic_block(p[f"layer{s + 1}_{b}"], h, stride if b == 0 else 1, fpg)
    return h


def resnet18_gn_apply(p: Params, x: Array, *, features_per_group: int = 16) -> Array:
    """Images `[..., H, W, C]` -> features `[..., D]` (D = 512 or 2 * num_kp); x's dtype."""
    x4, lead = _flatten_images(x, "resnet18_gn_apply")
    h = resnet18_gn_features(p, x4, features_per_group=features_per_group)
    f = _pool(p, h)
    return f.reshape(lead + f.shape[-1:])


# ----------------------------------------------------------------------------------------------
# Small CNN (fast on CPU)
# ----------------------------------------------------------------------------------------------


def small_cnn_init(key: Array, in_ch: int = 3, *, channels: Sequence[int] = (32, 64, 128),
                   feature_dim: int = 64, kernel: int = 3, pool: str = "spatial_softmax",
                   num_kp: int = 32, features_per_group: int = 16) -> Params:
    """A few stride-2 convs, each followed by GroupNorm(C // 16, C) + ReLU, then a pooling head
    and a dense layer to `feature_dim`.

    Layer i: conv(kernel x kernel, stride 2, padding kernel // 2) channels[i-1] -> channels[i];
    a 64x64 image becomes 8x8 after three layers. pool: 'spatial_softmax' (1x1 conv to num_kp
    maps, soft-argmax -> 2 * num_kp coordinates in [-1, 1]) or 'avgpool' (global mean of the last
    map). Then Linear(-> feature_dim). PyTorch default init throughout.
    """
    _check_pool("small_cnn_init", pool)
    channels = tuple(int(c) for c in channels)
    if not channels:
        raise ValueError("small_cnn_init: channels must not be empty")
    _check_fpg("small_cnn_init", channels, features_per_group)
    p: dict = {}
    cin = in_ch
    for i, c in enumerate(channels):
        p[f"conv{i}"] = {"conv": conv2d_spec(cin, c, kernel), "norm": group_norm_spec(c)}
        cin = c
    if pool == "spatial_softmax":
        p["spatial_softmax"] = spatial_softmax_spec(cin, num_kp)
        pooled = 2 * num_kp
    else:
        pooled = cin
    p["fc"] = dense_spec(pooled, feature_dim)
    return init_from_spec(key, p)


def small_cnn_features(p: Params, x: Array, *, features_per_group: int = 16) -> Array:
    """The conv stack: images `[N, H, W, C]` -> feature map `[N, h, w, channels[-1]]` (no head)."""
    h = x
    for i in range(sum(1 for k in p if k.startswith("conv"))):
        lp = p[f"conv{i}"]
        pad = lp["conv"]["w"].shape[0] // 2
        h = relu(_gn(lp["norm"], conv2d_apply(lp["conv"], h, stride=2, padding=pad),
                     features_per_group))
    return h


def small_cnn_apply(p: Params, x: Array, *, features_per_group: int = 16) -> Array:
    """Images `[..., H, W, C]` -> features `[..., feature_dim]` in x's dtype."""
    x4, lead = _flatten_images(x, "small_cnn_apply")
    h = small_cnn_features(p, x4, features_per_group=features_per_group)
    f = _pool(p, h)
    f = dense_apply(p["fc"], f)
    return f.reshape(lead + f.shape[-1:])
