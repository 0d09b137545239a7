"""Linear probes: what can a policy's observation tell about a hidden task variable?

The task is meant to be aliased only in the cycle count: from what a T_o = 2 policy sees
(the images, qpos and its change since the previous frame) the first tightening stroke must
look like the second, while the approach before the grasp must look unlike the retreat after
the release. A probe makes that measurable:

    res = probe_episodes(episodes, split, question="stroke", features="qpos+change")
    res.accuracy, (res.lo, res.hi), res.chance

Questions (frames chosen from the recorded episode alone, whatever demonstrator made it):
- "stroke": the tightening-stroke frames (grasped, and the bolt turns between this frame and
  the next: bolt_angle[t + 1] - bolt_angle[t] > TURN_EPS), labelled by the stroke they belong
  to (1, 2, ...: runs of consecutive turning frames, in order, that turn the bolt by at least
  MIN_STROKE in all; the hundredth-of-a-degree creep while the hand closes or opens, or
  while the arm settles, is no stroke). Only strokes 1 and 2 are compared (`strokes=(1, 2)`); episodes without both are
  skipped. `head=n` keeps only the first n frames of each stroke (where a motion carried over
  from the stroke before would show).
- "grasp": the `window` frames before the grasp first engages (label 0, pre-grasp) and the
  `window` frames after it is last released (label 1, post-release): the hover, the way down
  to the handle and the closing hand against the opening hand, the way up and the hover after.

Features of frame t (`frame_features`): "qpos" (7), "qpos+change" (qpos[t] and
qpos[t] - qpos[t-1], 14; the change is 0 at t = 0), "images" (both cameras at t and t - 1,
each box-averaged to `pixels` x `pixels` x 3 and scaled to [0, 1]), "all" (images and
qpos+change).

The probe (`logistic_probe`): binary logistic regression, mean log-loss + l2/2 |w|^2 (bias
unpenalised), fitted by Newton's method in float64 numpy, trained on the train episodes'
frames and scored on the validation episodes' frames. Features are centred and scaled the way
a policy normalises its inputs (`feature_scale`: qpos and its change by their spread over all
frames of the train episodes, not over the probed frames alone, which would blow micrometre
tracking jitter up to unit variance; pixels as they are). Its accuracy comes with a 95 % Wilson interval over validation frames (frames of
one episode are correlated, so the interval is optimistic) and the chance rate of the
majority validation class. `at_chance` means the interval reaches the chance rate.

CLI: `cfgdp probe --data data/screw [--question stroke|grasp] [--features ...]` reads a
demos directory (its dataset.json gives the split) and prints the result as JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.features import episode_features
from cfgdp_jax.data.mcap_io import read_episode
from cfgdp_jax.evaluation.metrics import wilson_interval
from cfgdp_jax.policies.normalizer import RANGE_EPS

TURN_EPS = math.radians(0.2)  # rad: the bolt turns between frames by more than this in a stroke
MIN_STROKE = math.radians(30.0)  # rad: a run of turning frames is a stroke if it turns this much
FEATURES = ("qpos", "qpos+change", "images", "all")
QUESTIONS = ("stroke", "grasp")


class ProbeResult(NamedTuple):
    accuracy: float  # on the validation frames
    correct: int
    n: int  # validation frames
    lo: float  # 95 % Wilson interval of the accuracy
    hi: float
    chance: float  # majority-class rate of the validation frames
    train_accuracy: float
    n_train: int
    num_features: int

    @property
    def at_chance(self) -> bool:
        """The accuracy's interval reaches the chance rate (no better than chance)."""
        return self.lo <= self.chance

    def as_dict(self) -> dict:
        return {**self._asdict(), "at_chance": self.at_chance}


# ----------------------------------------------------------------------------------------------
# Logistic regression
# ----------------------------------------------------------------------------------------------


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 50,
                 tol: float = 1e-10) -> tuple[np.ndarray, float]:
    """(w [d], b) minimising mean log-loss + l2/2 |w|^2 over x [n, d], y in {0, 1} [n]
    (Newton's method, float64)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    n, d = x.shape
    xa = np.concatenate([x, np.ones((n, 1))], 1)
    theta = np.zeros(d + 1)
    reg = np.full(d + 1, float(l2))
    reg[-1] = 0.0
    for _ in range(iters):
        p = _sigmoid(xa @ theta)
        grad = xa.T @ (p - y) / n + reg * theta
        h = (xa * (p * (1 - p))[:, None]).T @ xa / n + np.diag(reg + 1e-12)
        step = np.linalg.solve(h, grad)
        theta -= step
        if np.max(np.abs(step)) < tol:
            break
    return theta[:-1], float(theta[-1])


def logistic_probe(x_train, y_train, x_val, y_val, l2: float = 1e-3,
                   scale: np.ndarray | None = None) -> ProbeResult:
    """Fit on (x_train, y_train), score on (x_val, y_val); labels are 0/1. Features are
    centred on the train mean and multiplied by `scale` [d] (default: 1 / train std)."""
    x_train, x_val = np.asarray(x_train, np.float64), np.asarray(x_val, np.float64)
    y_train, y_val = np.asarray(y_train).astype(np.int64), np.asarray(y_val).astype(np.int64)
    if len(y_train) == 0 or len(y_val) == 0:
        raise ValueError("logistic_probe: no train or no validation frames")
    if not set(np.unique(np.concatenate([y_train, y_val]))) <= {0, 1}:
        raise ValueError("logistic_probe: labels must be 0 or 1")
    mu = x_train.mean(0)
    if scale is None:
        sd = x_train.std(0)
        scale = 1.0 / np.where(sd > 1e-12, sd, 1.0)  # constant features stay constant (0)
    scale = np.asarray(scale, np.float64)
    w, b = fit_logistic((x_train - mu) * scale, y_train, l2)
    pred = lambda x: (((x - mu) * scale) @ w + b > 0).astype(np.int64)  # noqa: E731
    correct = int(np.sum(pred(x_val) == y_val))
    n = len(y_val)
    lo, hi = wilson_interval(correct, n)
    frac1 = float(np.mean(y_val))
    return ProbeResult(accuracy=correct / n, correct=correct, n=n, lo=lo, hi=hi,
                       chance=max(frac1, 1.0 - frac1),
                       train_accuracy=float(np.mean(pred(x_train) == y_train)),
                       n_train=len(y_train), num_features=int(x_train.shape[1]))


# ----------------------------------------------------------------------------------------------
# Frames and features
# ----------------------------------------------------------------------------------------------


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive True in a bool [T]."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1) + 1
    return np.split(idx, cuts)


def stroke_frames(ep: dict) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, stroke number 1, 2, ...) of the tightening-stroke frames of `ep`."""
    bolt = np.asarray(ep["bolt_angle"], np.float64)
    grasped = np.asarray(ep["grasped"], bool)
    turning = np.zeros(len(bolt), bool)
    turning[:-1] = grasped[:-1] & (np.diff(bolt) > TURN_EPS)
    runs = [r for r in _runs(turning) if bolt[r[-1] + 1] - bolt[r[0]] >= MIN_STROKE]
    if not runs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return (np.concatenate(runs).astype(np.int64),
            np.concatenate([np.full(len(r), k + 1) for k, r in enumerate(runs)]).astype(np.int64))


def grasp_frames(ep: dict, window: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, 0 = pre-grasp / 1 = post-release): the `window` frames before the grasp
    first engages and the `window` frames after it is last released (none if never grasped)."""
    grasped = np.asarray(ep["grasped"], bool)
    on = np.flatnonzero(grasped)
    if on.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    first, last = int(on[0]), int(on[-1])
    pre = np.arange(max(0, first - window), first)
    post = np.arange(last + 1, min(len(grasped), last + 1 + window))
    return (np.concatenate([pre, post]).astype(np.int64),
            np.concatenate([np.zeros(len(pre)), np.ones(len(post))]).astype(np.int64))


def _pool(images: np.ndarray, pixels: int) -> np.ndarray:
    """[n, H, W, 3] uint8 -> [n, pixels * pixels * 3] float in [0, 1] (box average)."""
    n, h, w, c = images.shape
    if h % pixels or w % pixels:
        ys = (np.arange(pixels + 1) * h) // pixels
        xs = (np.arange(pixels + 1) * w) // pixels
        out = np.stack([np.stack([images[:, ys[i]:ys[i + 1], xs[j]:xs[j + 1]].mean((1, 2))
                                  for j in range(pixels)], 1) for i in range(pixels)], 1)
    else:
        out = images.reshape(n, pixels, h // pixels, pixels, w // pixels, c).mean((2, 4))
    return out.reshape(n, -1) / 255.0


def frame_features(ep: dict, idx: np.ndarray, features: str = "qpos+change",
                   pixels: int = 8) -> np.ndarray:
    """[len(idx), d] features of frames `idx` of `ep` (see the module doc)."""
    if features not in FEATURES:
        raise ValueError(f"features={features!r}: choose from {', '.join(FEATURES)}")
    idx = np.asarray(idx, np.int64)
    prev = np.maximum(idx - 1, 0)
    parts = []
    if features in ("images", "all"):
        for cam in episode_features(ep).camera_names:
            im = np.asarray(ep[cam])
            if im.ndim != 4 or im.shape[1] == 0:
                raise ValueError(f"features={features!r}: episode has no {cam} images "
                                 f"(generated with render=False?)")
            parts += [_pool(im[idx], pixels), _pool(im[prev], pixels)]
    if features != "images":
        q = np.asarray(ep["qpos"], np.float64)
        parts.append(q[idx])
        if features != "qpos":
            parts.append(q[idx] - q[prev])
    return np.concatenate(parts, 1)


def probe_dataset(episodes: Sequence[dict], split: Sequence[str], question: str = "stroke",
                  features: str = "qpos+change", *, strokes: tuple[int, int] = (1, 2),
                  head: int | None = None, window: int = 10, pixels: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x [n, d], y [n] in {0, 1}, is_train [n]) of `question` over `episodes`."""
    if question not in QUESTIONS:
        raise ValueError(f"question={question!r}: choose from {', '.join(QUESTIONS)}")
    if len(split) != len(episodes):
        raise ValueError(f"split: {len(split)} labels for {len(episodes)} episodes")
    xs, ys, tr = [], [], []
    for ep, s in zip(episodes, split):
        if s not in ("train", "val"):
            raise ValueError(f"split: {s!r} is neither 'train' nor 'val'")
        if question == "stroke":
            idx, lab = stroke_frames(ep)
            if not all(k in lab for k in strokes):
                continue
            keep = (lab == strokes[0]) | (lab == strokes[1])
            if head is not None:  # rank of each frame inside its stroke
                rank = np.arange(len(lab)) - np.searchsorted(lab, lab, side="left")
                keep &= rank < head
            idx, y = idx[keep], (lab[keep] == strokes[1]).astype(np.int64)
        else:
            idx, y = grasp_frames(ep, window)
        if idx.size == 0:
            continue
        xs.append(frame_features(ep, idx, features, pixels))
        ys.append(y)
        tr.append(np.full(len(y), s == "train"))
    if not xs:
        raise ValueError(f"probe: no {question} frames in {len(episodes)} episodes")
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(tr)


def feature_scale(episodes: Sequence[dict], split: Sequence[str], features: str,
                  pixels: int = 8) -> np.ndarray:
    """[d] multipliers of `frame_features`, fitted on every frame of the train episodes, the
    way a policy normalises its inputs: qpos and its change by 1 / their std over all frames
    (a joint the demos never move, train range < policies.normalizer.RANGE_EPS, keeps its raw
    units, as in the policy's normaliser), pixels as they are ([0, 1]). So the tracking jitter
    of a joint that is still during the probed frames is not blown up to unit variance."""
    parts = []
    if features in ("images", "all"):
        parts.append(np.ones(4 * pixels * pixels * 3))
    if features != "images":
        q = [np.asarray(ep["qpos"], np.float64) for ep, s in zip(episodes, split) if s == "train"]
        if not q:
            raise ValueError("probe: no train episodes")
        dq = np.concatenate([np.diff(a, axis=0) for a in q])
        q = np.concatenate(q)
        fixed = (q.max(0) - q.min(0)) < RANGE_EPS
        sq, sdq = q.std(0), dq.std(0)
        parts.append(np.where(fixed | (sq <= 0), 1.0, 1.0 / np.where(sq > 0, sq, 1.0)))
        if features != "qpos":
            parts.append(np.where(fixed | (sdq <= 0), 1.0, 1.0 / np.where(sdq > 0, sdq, 1.0)))
    return np.concatenate(parts)


def probe_episodes(episodes: Sequence[dict], split: Sequence[str], question: str = "stroke",
                   features: str = "qpos+change", *, l2: float = 1e-3, **kw) -> ProbeResult:
    """The probe of `question` from `features`: trained on the 'train' episodes' frames,
    scored on the 'val' episodes' frames, features scaled by `feature_scale` (kw: strokes,
    head, window, pixels of probe_dataset)."""
    x, y, tr = probe_dataset(episodes, split, question, features, **kw)
    scale = feature_scale(episodes, split, features, kw.get("pixels", 8))
    return logistic_probe(x[tr], y[tr], x[~tr], y[~tr], l2, scale=scale)


def probe_directory(data, *, question: str = "both", features: Sequence[str] = FEATURES, l2: float = 1e-3,
                    window: int = 10, pixels: int = 8, head: int | None = None) -> dict:
    """The probes of `cfgdp probe` on the demos directory `data` (its dataset.json split): for each
    question (QUESTIONS, or "both") and feature set, ProbeResult.as_dict() under "question/features"."""
    directory = Path(data)
    summary_path = directory / "dataset.json"
    try:
        summary = json.loads(summary_path.read_text())
        files = summary["files"]
        split = ["val" if i in set(summary["split"]["val"]) else "train" for i in range(len(files))]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--data {directory}: no readable dataset summary {summary_path} ({e})") from None
    task = (summary.get("config") or {}).get("sim", {}).get("task", "screw")
    if task != "screw":
        raise ConfigError(f"--data {directory}: demos of the task {task!r}; the probes' questions (the bolt's "
                          "strokes, the grasp) are the screwing task's")
    images = any(f in ("images", "all") for f in features)
    eps = [read_episode(directory / f, decode_images=images) for f in files]
    questions = QUESTIONS if question == "both" else (question,)
    out = {"data": str(directory), "episodes": len(eps), "l2": l2, "pixels": pixels,
           "window": window, "head": head, "results": {}}
    for q in questions:
        for f in features:
            r = probe_episodes(eps, split, q, f, l2=l2, window=window, pixels=pixels, head=head)
            out["results"][f"{q}/{f}"] = r.as_dict()
    return out
