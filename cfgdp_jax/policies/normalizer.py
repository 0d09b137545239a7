"""Normalisation of policy inputs and outputs (fitted on the TRAIN split only).

Joint positions (`qpos`) and actions are mapped by a per-dimension affine map from their
train-split [min, max] to [-1, 1] (the reference Diffusion Policy's "limits" mode). A dimension
whose range is below `range_eps` (e.g. `upper_arm_roll`, which the demonstrator holds at 0) is
centred on 0 with unit scale, so it cannot blow up, and un-normalising an action returns that
dimension's constant whatever the network predicts: the sampler's residual noise in a
dimension the demonstrations never move must not reach the robot (with the unit scale it would
be +-0.1-0.3 rad of upper-arm roll, several centimetres at the hand). The qpos of such a joint gets the same
centred unit scale: its train range is only tracking jitter, and min-max scaling it (x400)
made the policy hypersensitive to it and out of distribution in closed loop. Images go from uint8 [0, 255] to float32 [-1, 1]. The fitted
statistics are a JSON-able dict stored with every checkpoint. The normaliser also names the
cameras whose images a batch holds (`cameras`, the data's features; () in checkpoints from
before them: the simulator's).
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import jax.numpy as jnp
import numpy as np

from cfgdp_jax.config import ConfigError

RANGE_EPS = 1e-4  # joint units (rad); smaller ranges are treated as constant


class Normalizer(NamedTuple):
    """Per-dimension affine maps x_n = x * scale + offset for `qpos` [J] and `action` [A];
    image_height x image_width: the first camera's size; cameras: the cameras' names."""

    qpos_scale: np.ndarray
    qpos_offset: np.ndarray
    action_scale: np.ndarray
    action_offset: np.ndarray
    image_height: int
    image_width: int
    action_fixed: np.ndarray | None = None  # bool [A]: constant in the train split (None: none)
    cameras: tuple = ()  # camera names of a batch; (): the simulator's
    # the held dimensions' constants, float32 (device_arrays fills it for a jitted program);
    # None: computed in float64 from action_offset and action_scale (action_constants)
    action_const: Any = None


def camera_names(n: Normalizer) -> tuple[str, ...]:
    """The cameras whose images normalize_batch maps (the simulator's for an older normaliser)."""
    if n.cameras:
        return tuple(n.cameras)
    from cfgdp_jax.sim.spec import CAMERA_NAMES

    return tuple(CAMERA_NAMES)


def _affine(lo: np.ndarray, hi: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    lo = lo.astype(np.float64)
    hi = hi.astype(np.float64)
    rng = hi - lo
    const = rng < eps
    scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng))
    offset = np.where(const, -(hi + lo) / 2.0, -1.0 - scale * lo)
    return scale.astype(np.float32), offset.astype(np.float32)


def fit_normalizer(qpos: np.ndarray, action: np.ndarray, image_hw: tuple[int, int],
                   *, range_eps: float = RANGE_EPS, cameras: tuple = ()) -> Normalizer:
    """Fit on train-split rows: qpos, action float [N, D] (joint units); image_hw = (H, W) px
    of the first camera; cameras: the camera names (() : the simulator's)."""
    qpos = np.asarray(qpos)
    action = np.asarray(action)
    if qpos.ndim != 2 or action.ndim != 2 or len(qpos) == 0 or len(action) == 0:
        raise ValueError(f"fit_normalizer: need non-empty [N, D] arrays, got {qpos.shape}, {action.shape}")
    fixed = (action.max(0).astype(np.float64) - action.min(0)) < range_eps
    q_lo, q_hi = qpos.min(0), qpos.max(0)
    if qpos.shape[1] == action.shape[1]:
        # A joint commanded to a constant only shows tracking jitter in qpos (upper_arm_roll:
        # +-0.0025 rad). Min-max scaling would blow that up x400 into a full-range input the
        # network learns to read, and any closed-loop drift (0.01-0.1 rad) lands far outside
        # it; give such a joint the constant treatment (centred, unit scale) as its action.
        q_lo = np.where(fixed, (q_lo + q_hi) / 2.0, q_lo)
        q_hi = np.where(fixed, q_lo, q_hi)
    qs, qo = _affine(q_lo, q_hi, range_eps)
    as_, ao = _affine(action.min(0), action.max(0), range_eps)
    return Normalizer(qs, qo, as_, ao, int(image_hw[0]), int(image_hw[1]), fixed, tuple(cameras))


def normalize_qpos(n: Normalizer, q):
    """q [..., 7] joint units -> [..., 7] in [-1, 1] over the train range."""
    return q * jnp.asarray(n.qpos_scale) + jnp.asarray(n.qpos_offset)


def normalize_action(n: Normalizer, a):
    """a [..., 7] joint units -> [..., 7] in [-1, 1] over the train range."""
    return a * jnp.asarray(n.action_scale) + jnp.asarray(n.action_offset)


def action_range(n: Normalizer) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) float64 [7]: the train split's action [min, max] per dimension, as the affine map
    holds it (a constant dimension: its constant, twice)."""
    scale = np.asarray(n.action_scale, np.float64)
    offset = np.asarray(n.action_offset, np.float64)
    lo, hi = (-1.0 - offset) / scale, (1.0 - offset) / scale
    if n.action_fixed is not None:
        const = -offset / scale
        lo, hi = np.where(n.action_fixed, const, lo), np.where(n.action_fixed, const, hi)
    return lo, hi


def action_constants(n: Normalizer) -> np.ndarray:
    """float32 [A]: what each action dimension constant in the train split is executed as, the
    value unnormalize_action returns for it (computed in float64, then rounded once)."""
    return (-np.asarray(n.action_offset, np.float64) / np.asarray(n.action_scale, np.float64)).astype(np.float32)


def unnormalize_action(n: Normalizer, a):
    """Inverse of `normalize_action`: [..., 7] normalised -> joint units (dimensions constant in
    the train split return their constant, action_constants)."""
    out = (a - jnp.asarray(n.action_offset)) / jnp.asarray(n.action_scale)
    if n.action_fixed is None:
        return out
    const = action_constants(n) if n.action_const is None else n.action_const
    return jnp.where(jnp.asarray(n.action_fixed), jnp.asarray(const).astype(out.dtype), out)


def normalize_image(img):
    """uint8 [..., H, W, 3] -> float32 in [-1, 1]."""
    return img.astype(jnp.float32) * (2.0 / 255.0) - 1.0


ARRAY_FIELDS = ("qpos_scale", "qpos_offset", "action_scale", "action_offset", "action_fixed", "action_const")


def device_arrays(n: Normalizer) -> dict:
    """The normaliser's arrays as a jitted program's argument (float32, action_fixed a bool
    mask, all False for none, the held dimensions' constants computed on the host), so that runs of one architecture share the program; the rest
    (image size, cameras) is static: the program's own normaliser's (with_arrays)."""
    fixed = np.zeros(len(n.action_scale), bool) if n.action_fixed is None else np.asarray(n.action_fixed, bool)
    out = {f: jnp.asarray(np.asarray(getattr(n, f)), jnp.float32) for f in ARRAY_FIELDS[:4]}
    return {**out, "action_fixed": jnp.asarray(fixed), "action_const": jnp.asarray(action_constants(n))}


def with_arrays(n: Normalizer, arrays: Mapping[str, Any]) -> Normalizer:
    """`n` with the arrays of device_arrays (traced, inside a jitted program) in place of its own."""
    return n._replace(**{f: arrays[f] for f in ARRAY_FIELDS})


def normalize_batch(n: Normalizer, raw: Mapping[str, Any]) -> dict:
    """Raw observation windows (uint8 images, joint units, S_t counts) -> a policy Obs / Batch
    (policies/base.py): images and qpos to [-1, 1], timestep float32 (raw S_t); `action`
    (training windows) normalised, `action_is_pad` passed through. The one normalisation of
    policy inputs, shared by training, evaluation and the runners of policies/api.py."""
    out = {c: normalize_image(raw[c]) for c in camera_names(n)}
    out.update({"qpos": normalize_qpos(n, jnp.asarray(raw["qpos"], jnp.float32)),
                "timestep": jnp.asarray(raw["timestep"], jnp.float32)})
    if "action" in raw:
        out["action"] = normalize_action(n, raw["action"])
    if "action_is_pad" in raw:
        out["action_is_pad"] = raw["action_is_pad"]
    return out


def to_dict(n: Normalizer) -> dict[str, Any]:
    return {
        "qpos_scale": [float(x) for x in n.qpos_scale],
        "qpos_offset": [float(x) for x in n.qpos_offset],
        "action_scale": [float(x) for x in n.action_scale],
        "action_offset": [float(x) for x in n.action_offset],
        "image_height": int(n.image_height),
        "image_width": int(n.image_width),
        "action_fixed": [bool(x) for x in (n.action_fixed if n.action_fixed is not None
                                           else np.zeros(len(n.action_scale), bool))],
        **({"cameras": list(n.cameras)} if n.cameras else {}),
    }


def from_dict(d: Mapping[str, Any], where: str = "normalizer") -> Normalizer:
    try:
        vec = {k: np.asarray(d[k], dtype=np.float32) for k in
               ("qpos_scale", "qpos_offset", "action_scale", "action_offset")}
        h, w = int(d["image_height"]), int(d["image_width"])
        fixed = np.asarray(d.get("action_fixed", [False] * len(vec["action_scale"])), dtype=bool)
        cameras = tuple(str(c) for c in d.get("cameras", ()))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{where}: malformed normaliser ({e!r})") from None
    for k, v in vec.items():
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise ConfigError(f"{where}: field {k} must be a finite vector")
    if fixed.shape != vec["action_scale"].shape:
        raise ConfigError(f"{where}: field action_fixed must have one entry per action dimension")
    return Normalizer(vec["qpos_scale"], vec["qpos_offset"], vec["action_scale"],
                      vec["action_offset"], h, w, fixed, cameras)


def check_image_size(n: Normalizer, shape: tuple[int, ...], where: str) -> None:
    """Raise ConfigError naming the field when an image [.., H, W, 3] is not the trained size."""
    if tuple(shape[-3:-1]) != (n.image_height, n.image_width) or shape[-1] != 3:
        raise ConfigError(
            f"{where}: image is {shape[-3]}x{shape[-2]}x{shape[-1]} but the policy was trained on "
            f"sim.image_height x sim.image_width = {n.image_height}x{n.image_width} (RGB)")
