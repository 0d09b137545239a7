"""The camera images a served policy expects, from what the robot's cameras give.

`cfgdp import` turns recorded images into the training size with OpenCV (cfgdp_jax/data/
importers/resample.resize): the whole frame, aspect ratio not kept, INTER_AREA when both sides
shrink, INTER_LINEAR otherwise; RGB uint8. The policy's crop (centre crop at inference) is done
by the server. preprocess_image applies the same resize to a live frame, with the size and the
method the server reports in info["image_preprocessing"]: with OpenCV installed the result is
bit-equal to the import; without it a numpy version of the same interpolations (at most 1 grey
level off on some pixels, where OpenCV's fixed-point rounding differs).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

try:
    import cv2  # optional: the robot's ROS install usually has it (cv_bridge)
except ImportError:  # pragma: no cover - tested by passing use_cv2=False
    cv2 = None


def _preprocessing(info: dict, camera: Optional[str]) -> dict:
    if camera is not None and camera in (info.get("cameras_info") or {}):
        return info["cameras_info"][camera]
    if camera is not None and camera not in info.get("cameras", [camera]):
        raise ValueError(f"camera {camera!r}: the served run has cameras {', '.join(info['cameras'])}")
    return info.get("image_preprocessing") or {}


def target_size(info: dict, camera: Optional[str] = None) -> Tuple[int, int]:
    """(height, width) the server wants for `camera` (default: the first), from an info reply."""
    pre = _preprocessing(info, camera)
    size = pre.get("size") or [info["image_height"], info["image_width"]]
    return int(size[0]), int(size[1])


def preprocess_image(img, info: dict, use_cv2: Optional[bool] = None, camera: Optional[str] = None) -> np.ndarray:
    """uint8 RGB [h, w, 3] (any size) -> uint8 [H, W, 3] at the served size of `camera` (default:
    the first; cameras may differ in size), resized as the training data were (module doc). A
    BGR frame (OpenCV's order) must be converted first."""
    pre = _preprocessing(info, camera)
    if pre.get("resize", "area_or_linear") != "area_or_linear":
        raise ValueError(f"image_preprocessing.resize={pre.get('resize')!r}: unknown to this client")
    H, W = target_size(info, camera)
    return resize(img, H, W, use_cv2=use_cv2)


def resize(img, height: int, width: int, use_cv2: Optional[bool] = None) -> np.ndarray:
    """uint8 [h, w, 3] -> [height, width, 3]: INTER_AREA when shrinking both sides, INTER_LINEAR
    otherwise (the import's rule). use_cv2 None: OpenCV if installed."""
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"image: expected uint8 [h, w, 3] RGB, got {a.dtype} {list(a.shape)}")
    if a.shape[:2] == (height, width):
        return np.ascontiguousarray(a)
    shrink = a.shape[0] >= height and a.shape[1] >= width
    if use_cv2 is None:
        use_cv2 = cv2 is not None
    if use_cv2:
        if cv2 is None:
            raise ImportError("use_cv2=True but OpenCV is not installed (pip install opencv-python-headless)")
        return cv2.resize(a, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if shrink:
        out = np.einsum("ih,hwc,jw->ijc", _area_weights(a.shape[0], height), a.astype(np.float64),
                        _area_weights(a.shape[1], width))
    else:
        out = np.einsum("ih,hwc,jw->ijc", _linear_weights(a.shape[0], height), a.astype(np.float64),
                        _linear_weights(a.shape[1], width))
    return np.clip(np.floor(out + 0.5 + 1e-9), 0, 255).astype(np.uint8)  # OpenCV rounds halves up


def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in]: output pixel i averages the source interval [i s, (i + 1) s), s = n_in / n_out,
    each source pixel weighted by its overlap (OpenCV's INTER_AREA)."""
    s = n_in / n_out
    lo = np.arange(n_out)[:, None] * s
    hi = lo + s
    j = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None)
    return overlap / s


def _linear_weights(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in]: bilinear with half-pixel centres, borders replicated (OpenCV's
    INTER_LINEAR; an axis that shrinks is sampled the same way)."""
    s = n_in / n_out
    f = (np.arange(n_out) + 0.5) * s - 0.5
    x0 = np.floor(f).astype(np.int64)
    t = f - x0
    w = np.zeros((n_out, n_in))
    rows = np.arange(n_out)
    left, right = np.clip(x0, 0, n_in - 1), np.clip(x0 + 1, 0, n_in - 1)
    t = np.where(x0 < 0, 0.0, np.where(x0 >= n_in - 1, 0.0, t))
    np.add.at(w, (rows, left), 1.0 - t)
    np.add.at(w, (rows, right), t)
    return w
