"""MP4 of an episode: head and wrist cameras side by side, upscaled, with S_t, lambda and the
cycle count drawn on each frame (cv2.VideoWriter, mp4v, control rate fps). Written atomically
(temp file in the same directory, then os.replace)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np


def compose_frames(ep: dict, *, scale: int | None = None, min_height: int = 240) -> np.ndarray:
    """uint8 RGB frames [T, H', W', 3] of episode dict `ep`: head | wrist, each upscaled by
    `scale` (default: the smallest integer giving >= min_height px), with a text overlay."""
    head, wrist = np.asarray(ep["head"]), np.asarray(ep["wrist"])
    if head.ndim != 4 or head.shape != wrist.shape or head.shape[1] == 0:
        raise ValueError(f"compose_frames: head {head.shape} and wrist {wrist.shape} must be equal [T, H, W, 3]")
    T, H, W, _ = head.shape
    s = int(scale or max(1, -(-min_height // H)))
    lam = None
    if ep.get("policy") is not None:
        lam = np.asarray(ep["policy"]["lambda"], np.float32)
    cycles = np.asarray(ep["cycles"])
    steps = np.asarray(ep["timestep"])
    out = np.empty((T, H * s, 2 * W * s, 3), np.uint8)
    font, fs, th = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * max(1.0, s / 3), 1
    for t in range(T):
        frame = np.concatenate([head[t], wrist[t]], axis=1)
        frame = cv2.resize(frame, (2 * W * s, H * s), interpolation=cv2.INTER_NEAREST)
        text = f"S_t={int(steps[t])}  cycles={int(cycles[t])}"
        if lam is not None:
            text += f"  lambda={float(lam[t]):.2f}"
        y = int(14 * max(1.0, s / 3))
        cv2.putText(frame, text, (5, y), font, fs, (0, 0, 0), th + 2, cv2.LINE_AA)
        cv2.putText(frame, text, (5, y), font, fs, (255, 255, 255), th, cv2.LINE_AA)
        out[t] = frame
    return out


def write_video(path: str | os.PathLike, ep: dict, *, fps: float = 10.0, scale: int | None = None) -> Path:
    """Write the episode's MP4 to `path` atomically; returns `path`."""
    path = Path(path)
    frames = compose_frames(ep, scale=scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        h, w = frames.shape[1:3]
        vw = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not vw.isOpened():
            raise OSError(f"{path}: cv2.VideoWriter could not open an mp4v stream")
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        vw.release()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_video_frames(path: str | os.PathLike) -> tuple[int, tuple[int, int]]:
    """(number of frames, (height, width)) of an MP4, decoded (for tests and checks)."""
    cap = cv2.VideoCapture(str(path))
    n, hw = 0, (0, 0)
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n, hw = n + 1, f.shape[:2]
    cap.release()
    return n, hw
