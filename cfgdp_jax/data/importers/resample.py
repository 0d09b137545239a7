"""Streams recorded at their own rates -> one episode row per control step (10 Hz by default).

A recording arrives as `Stream`s: sorted timestamps (int64 ns) and a way to get sample i.
The control grid starts at the latest first sample of all streams and ends at the earliest
last one (so every stream has data on all of it): t_k = t_0 + k * period, k = 0 .. T-1, and
S_t = k. Each row takes, per stream, the sample nearest in time to t_k (so a joint value is a
recorded value, exactly, and its time is within half a stream period of t_k); a stream with no
sample within one control period of some t_k (a dropped stretch) is refused, naming it.
Images are resized to each camera's stored size (the features') with OpenCV (INTER_AREA),
after selection, so only the T selected frames are decoded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np

from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.data.features import RobotFeatures


class ImportFailure(EpisodeError):
    """One input (bag, segment, LeRobot episode) that cannot be imported; the message names
    the file, the topic / feature and what is wrong. The other inputs still import."""


@dataclass(frozen=True)
class Stream:
    """times: int64 [n] ns, sorted; get(indices) -> the samples at those indices."""
    name: str  # topic / feature, for messages
    times: np.ndarray
    get: Callable[[np.ndarray], object]


def check_times(times: np.ndarray, where: str, name: str) -> np.ndarray:
    """int64 [n] timestamps, refused (naming `where` and `name`) if empty or going back."""
    t = np.asarray(times, dtype=np.int64)
    if t.size == 0:
        raise ImportFailure(f"{where}: topic {name}: no messages")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise ImportFailure(f"{where}: topic {name}: timestamps are not monotonic (message {i} "
                            f"at {t[i]} ns is earlier than message {i - 1} at {t[i - 1]} ns)")
    return t


def control_grid(streams: Sequence[Stream], period_ns: int, where: str) -> np.ndarray:
    """int64 [T]: t_0 + k * period over the time all streams cover."""
    t0 = max(int(s.times[0]) for s in streams)
    t1 = min(int(s.times[-1]) for s in streams)
    if t1 < t0:
        late = max(streams, key=lambda s: int(s.times[0]))
        raise ImportFailure(f"{where}: topic {late.name} starts after another topic has ended:"
                            f" the streams never overlap in time")
    return t0 + np.arange((t1 - t0) // period_ns + 1, dtype=np.int64) * period_ns


def nearest(times: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """int64 [T]: index of the sample of `times` nearest to each grid time (earlier on ties)."""
    j = np.clip(np.searchsorted(times, grid), 1, max(len(times) - 1, 1))
    if len(times) == 1:
        return np.zeros(len(grid), dtype=np.int64)
    before, after = times[j - 1], times[j]
    return np.where(grid - before <= after - grid, j - 1, j).astype(np.int64)


def select(stream: Stream, grid: np.ndarray, period_ns: int, where: str) -> tuple[np.ndarray, float]:
    """(indices [T], largest |t_sample - t_grid| in ms); refuses gaps of a control period."""
    idx = nearest(stream.times, grid)
    off = np.abs(stream.times[idx] - grid)
    if off.size and off.max() > period_ns:
        k = int(np.argmax(off))
        raise ImportFailure(f"{where}: topic {stream.name}: no message within one control period"
                            f" of t = {(grid[k] - grid[0]) / 1e9:.3f} s (nearest is "
                            f"{off[k] / 1e6:.0f} ms away): a gap in the recording")
    return idx, float(off.max() / 1e6) if off.size else 0.0


# The open outer edges of windows(): the first window (without marks) begins, and the last ends,
# with the recording, not with the joint states (another stream may start before or end after them).
OPEN_START = int(np.iinfo(np.int64).min)
OPEN_END = int(np.iinfo(np.int64).max)


def windows(times: np.ndarray, gap_ns: int | None = None,
            marks: np.ndarray | None = None) -> list[tuple[int, int]]:
    """[(start, end)] ns, end exclusive: the recording cut where `times` (the joint states)
    pauses longer than `gap_ns` and at each time in `marks` (episodes then begin at the marks).
    One window for the whole recording by default. The first window begins at OPEN_START (at the
    first mark with marks) and the last ends at OPEN_END, so a stream that outlasts the joint
    states keeps its messages and the control grid of build_episode runs, as the rule says, to
    the earliest last message of all streams (here: the joint states' last)."""
    cuts = []
    first = OPEN_START
    if gap_ns is not None and len(times) > 1:
        d = np.diff(times)
        cuts += [int(times[i + 1]) for i in np.flatnonzero(d > gap_ns)]
    if marks is not None:  # episodes begin at the marks: what comes before the first is dropped
        inside = [int(m) for m in marks if times[0] <= m <= times[-1]]
        if not inside:
            return []
        cuts += inside
        first = min(inside)
    edges = [first] + sorted(c for c in set(cuts) if c > first) + [OPEN_END]
    return list(zip(edges[:-1], edges[1:]))


def crop(stream: Stream, start: int, end: int) -> Stream | None:
    """The part of `stream` in [start, end) ns (None if empty)."""
    lo, hi = np.searchsorted(stream.times, [start, end])
    if hi <= lo:
        return None
    return Stream(stream.name, stream.times[lo:hi], lambda idx, g=stream.get, lo=lo: g(idx + lo))


def resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 RGB [h, w, 3] -> [height, width, 3] (INTER_AREA shrinking, INTER_LINEAR growing)."""
    if img.shape[:2] == (height, width):
        return np.ascontiguousarray(img)
    shrink = img.shape[0] >= height and img.shape[1] >= width
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def build_episode(cameras: dict[str, Stream], state: Stream, action: Stream | None,
                  period_ns: int, features: RobotFeatures, meta: dict, where: str) -> dict:
    """An episode dict (data/episode.py) of `features` from the streams of one recording.

    cameras: camera -> Stream of uint8 RGB images (any size) via get(idx) -> list; resized to
        the camera's stored size in `features`.
    state: Stream whose get(idx) -> (positions [k, J], velocities [k, J] or None).
    action: Stream whose get(idx) -> [k, A] commanded targets, or None for "next joint
        state" (action[t] = qpos[t + 1], the last row repeating its own).
    The task fields (cycles, bolt_angle, grasped, in_end_zone, phase) are not recorded by a
    robot: they are zero / False. meta gets `resample` (rate, grid start, largest offsets) and
    `image_size_original` per camera.
    """
    streams = [*cameras.values(), state] + ([action] if action is not None else [])
    grid = control_grid(streams, period_ns, where)
    T = len(grid)
    offsets: dict[str, float] = {}
    idx_state, offsets[state.name] = select(state, grid, period_ns, where)
    pos, vel = state.get(idx_state)
    qpos = np.asarray(pos, dtype=np.float32).reshape(T, features.qpos_dim)
    if vel is None:  # no velocities recorded: central differences of the resampled positions
        qvel = (np.gradient(qpos.astype(np.float64), axis=0) * (1e9 / period_ns)
                if T > 1 else np.zeros_like(qpos)).astype(np.float32)
    else:
        qvel = np.asarray(vel, dtype=np.float32).reshape(T, features.qpos_dim)
    if action is None:
        act = np.concatenate([qpos[1:], qpos[-1:]], axis=0)
    else:
        idx_act, offsets[action.name] = select(action, grid, period_ns, where)
        act = np.asarray(action.get(idx_act), dtype=np.float32).reshape(T, features.action_dim)
    for name, a in (("joint state", qpos), ("joint velocity", qvel), ("action", act)):
        if not np.all(np.isfinite(a)):
            raise ImportFailure(f"{where}: {name} has non-finite values")
    ep = {"qpos": qpos, "qvel": qvel, "action": act, "timestep": np.arange(T, dtype=np.int32),
          "cycles": np.zeros(T, np.int32), "bolt_angle": np.zeros(T, np.float32),
          "grasped": np.zeros(T, bool), "in_end_zone": np.zeros(T, bool),
          "phase": np.zeros(T, np.int32)}
    original = dict(meta.get("image_size_original", {}))  # readers that resize while decoding
    for cam, s in cameras.items():
        idx, offsets[s.name] = select(s, grid, period_ns, where)
        frames = s.get(idx)
        original.setdefault(cam, [int(frames[0].shape[0]), int(frames[0].shape[1])])
        c = features.camera(cam)
        ep[cam] = np.stack([resize(f, c.height, c.width) for f in frames])
    ep["features"] = features
    ep["meta"] = {**meta, "length": T, "image_size_original": original,
                  "resample": {"control_hz": 1e9 / period_ns, "method": "nearest sample",
                               "t0_ns": int(grid[0]), "max_offset_ms": offsets}}
    return ep
