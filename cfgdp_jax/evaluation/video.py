"""MP4 of an episode: its cameras side by side, upscaled, with S_t, lambda and the cycle count
drawn on each frame, at the control rate. `write_mp4` (also used by the films of
film.py) encodes H.264 (libx264, yuv420p, +faststart: browsers and common players) through
PyAV, or OpenCV's mp4v where PyAV or its libx264 is missing. Written atomically."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from cfgdp_jax import fileio


def compose_frames(ep: dict, *, scale: int | None = None, min_height: int = 240) -> np.ndarray:
    """uint8 RGB frames [T, H', W', 3] of episode dict `ep`: its cameras (the features' order:
    the simulator's head | wrist) side by side, each upscaled by `scale` (default: the smallest
    integer giving >= min_height px for the tallest) and padded to the tallest, with S_t, the
    count (`cycles`, where the episode has one) and lambda drawn."""
    from cfgdp_jax.data.features import episode_features

    names = episode_features(ep).camera_names
    cams = [np.asarray(ep[c]) for c in names]
    T = int(np.asarray(ep["timestep"]).shape[0])
    for c, im in zip(names, cams):
        if im.ndim != 4 or im.shape[0] != T or im.shape[1] == 0 or im.shape[-1] != 3:
            raise ValueError(f"compose_frames: camera {c!r} has shape {im.shape}: expected [T={T}, H, W, 3]")
    H = max(im.shape[1] for im in cams)
    s = int(scale or max(1, -(-min_height // H)))
    lam = None
    if ep.get("policy") is not None:
        lam = np.asarray(ep["policy"]["lambda"], np.float32)
    cycles = np.asarray(ep["cycles"]) if "cycles" in ep else None
    steps = np.asarray(ep["timestep"])
    widths = [im.shape[2] * s for im in cams]
    out = np.zeros((T, H * s, sum(widths), 3), np.uint8)
    font, fs, th = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * max(1.0, s / 3), 1
    for t in range(T):
        frame = out[t]
        x = 0
        for im, w in zip(cams, widths):
            frame[:im.shape[1] * s, x:x + w] = cv2.resize(im[t], (w, im.shape[1] * s), interpolation=cv2.INTER_NEAREST)
            x += w
        text = f"S_t={int(steps[t])}" + (f"  cycles={int(cycles[t])}" if cycles is not None else "")
        if lam is not None:
            text += f"  lambda={float(lam[t]):.2f}"
        y = int(14 * max(1.0, s / 3))
        cv2.putText(frame, text, (5, y), font, fs, (0, 0, 0), th + 2, cv2.LINE_AA)
        cv2.putText(frame, text, (5, y), font, fs, (255, 255, 255), th, cv2.LINE_AA)
    return out


def h264_available() -> bool:
    try:
        import av

        av.codec.Codec("libx264", "w")
        return True
    except Exception:  # noqa: BLE001 - no PyAV, or a build without libx264
        return False


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], *, fps: float = 10.0,
              total: int | None = None, progress: bool = True, desc: str = "film",
              on_frame: Callable[[int, np.ndarray], None] | None = None) -> dict:
    """Encode uint8 RGB frames (equal size, streamed) to `path` atomically. Returns {path,
    codec, frames, seconds}. H.264 (yuv420p, even size, crf 23) where PyAV gives libx264,
    else OpenCV mp4v."""
    from cfgdp_jax.progress import Progress

    path = Path(path)
    codec = "h264" if h264_available() else "mp4v"
    t0 = time.perf_counter()
    n = 0
    bar = Progress(total=total, desc=desc, unit="frame", file=sys.stderr, disable=not progress,
               dynamic_ncols=True, mininterval=1.0)
    with fileio.atomic_path(path, ".mp4") as tmp:
        out = stream = vw = None
        try:
            for f in frames:
                f = np.ascontiguousarray(f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2])
                if n == 0:
                    h, w = f.shape[:2]
                    if codec == "h264":
                        import av

                        out = av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"})
                        stream = out.add_stream("libx264", rate=int(round(fps)))
                        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                        stream.options = {"crf": "23", "preset": "veryfast"}
                    else:
                        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                        if not vw.isOpened():
                            raise OSError(f"{path}: cv2.VideoWriter could not open an mp4v stream")
                if on_frame is not None:
                    on_frame(n, f)
                if codec == "h264":
                    import av

                    for pkt in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                        out.mux(pkt)
                else:
                    vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
                n += 1
                bar.update(1)
            if n == 0:
                raise ValueError(f"{path}: no frames to write")
            if codec == "h264":
                for pkt in stream.encode():
                    out.mux(pkt)
        finally:
            bar.close()
            if out is not None:
                out.close()
            if vw is not None:
                vw.release()
    return {"path": str(path), "codec": codec, "frames": n, "seconds": time.perf_counter() - t0}


def write_video(path: str | os.PathLike, ep: dict, *, fps: float = 10.0, scale: int | None = None) -> Path:
    """Write the episode's MP4 to `path` atomically; returns `path`."""
    write_mp4(path, compose_frames(ep, scale=scale), fps=fps, progress=False)
    return Path(path)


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
