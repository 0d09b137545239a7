"""`cfgdp export --format lerobot`: episode files (demos or rollouts) -> a LeRobot v3.0 dataset.

    cfgdp export --format lerobot --data data/screw --out /tmp/screw_lerobot [--episodes 0 1 2]

Written with pyarrow and PyAV (no torch, no `lerobot` package), in the layout that
importers/lerobot.py reads (LeRobot's codebase_version v3.0), every episode in one file of each
kind:
    meta/info.json                                  fps 10, features, path templates, totals
    meta/stats.json                                 min / max / mean / std / count per feature
                                                    (images: per channel, in [0, 1])
    meta/tasks.parquet                              the one task (index "task", task_index)
    meta/episodes/chunk-000/file-000.parquet        a row per episode: length, tasks,
                                                    dataset_from_index / dataset_to_index, the data
                                                    and video file indices, videos/<key>/
                                                    from_timestamp / to_timestamp, and
                                                    "cfgdp/episode" (the episode's metadata, JSON)
    data/chunk-000/file-000.parquet                 a row per frame: observation.state,
                                                    observation.velocity, action (float32 [7],
                                                    named by the features' joints), timestamp (t / fps),
                                                    frame_index, episode_index, index, task_index
    videos/observation.images.<cam>/chunk-000/file-000.mp4   H.264 (yuv444p, crf 18, a keyframe
                                                    every 2 frames as LeRobot encodes), the
                                                    episodes one after another, frame i at i / 10 s
    mapping.toml                                    the mapping that imports it back (`cfgdp import`)
The task fields (cycles, bolt angle, grasp, end zone, phase) and a rollout's /policy topic have
no LeRobot feature and are not exported. The dataset is written into a hidden directory beside
`out` and renamed into place when complete (fileio.atomic_directory): a half-written export is
never at `out`, and an existing `out` is refused.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.data.export_rosbag2 import MAPPING_NAME, export_files
from cfgdp_jax.data.importers.lerobot import ORIGIN_KEY  # the episodes column the importer reads back
from cfgdp_jax.data.features import RobotFeatures, simulator_features
from cfgdp_jax.data.importers.mapping import mapping_toml as _mapping_toml
from cfgdp_jax.data.mcap_io import read_episode

_log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
TASK = "tighten the bolt with the ratchet wrench"
STATE, VELOCITY, ACTION = "observation.state", "observation.velocity", "action"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
# H.264 4:4:4 (no chroma subsampling): on the 64x64 renders 4:2:0 blurs the thin coloured parts
# (head camera, crf 18: PSNR 29.4 dB, mean abs error 3.6 with yuv420p; 38.3 dB, 1.7 with yuv444p,
# 12 % larger). Decoded by FFmpeg (PyAV, torchcodec: LeRobot's loaders), not by most browsers.
# A keyframe every 2 frames, as LeRobot encodes, for random access.
VIDEO_CODEC, VIDEO_PIX_FMT, VIDEO_CRF, VIDEO_GOP = "libx264", "yuv444p", 18, 2


def video_key(cam: str) -> str:
    return f"observation.images.{cam}"


def mapping_toml(features: RobotFeatures | None = None) -> str:
    """The mapping file that imports an exported dataset of `features` back (docs/data.md;
    None: the simulator's at 64 x 64)."""
    features = features or simulator_features(64, 64)
    return _mapping_toml("lerobot", features, {c: video_key(c) for c in features.camera_names}, STATE, ACTION,
                         "Written by `cfgdp export --format lerobot`: imports this dataset back.")


def _fps(features: RobotFeatures):
    """LeRobot's fps: an int when the rate is whole (10), else the float."""
    hz = features.control_hz
    return int(hz) if float(hz).is_integer() else hz


class _Moments:
    """Running min / max / mean / std / count over axis 0 of the arrays added (float64)."""

    def __init__(self):
        self.n, self.s, self.ss, self.lo, self.hi = 0, 0.0, 0.0, None, None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        self.n += x.shape[0]
        self.s = self.s + x.sum(0)
        self.ss = self.ss + np.square(x).sum(0)
        lo, hi = x.min(0), x.max(0)
        self.lo = lo if self.lo is None else np.minimum(self.lo, lo)
        self.hi = hi if self.hi is None else np.maximum(self.hi, hi)

    def stats(self) -> dict:
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.ss / self.n - np.square(mean), 0.0))
        out = {"min": self.lo, "max": self.hi, "mean": mean, "std": std}
        return {**{k: np.atleast_1d(v).tolist() for k, v in out.items()}, "count": [int(self.n)]}


class _PixelMoments:
    """The same statistics of uint8 RGB frames, per channel in [0, 1] (shape [3, 1, 1]), from a
    256-bin histogram per channel (exact, and ~10x faster than float reductions over pixels)."""

    def __init__(self):
        self.hist, self.frames = np.zeros((3, 256), np.int64), 0

    def add(self, frames: np.ndarray) -> None:
        self.frames += len(frames)
        for c in range(3):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)

    def stats(self) -> dict:
        v = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = self.hist @ v / n
        std = np.sqrt(np.maximum(self.hist @ np.square(v) / n - np.square(mean), 0.0))
        lo = np.array([v[np.flatnonzero(h)[0]] for h in self.hist])
        hi = np.array([v[np.flatnonzero(h)[-1]] for h in self.hist])
        out = {k: x.reshape(3, 1, 1).tolist() for k, x in (("min", lo), ("max", hi), ("mean", mean),
                                                             ("std", std))}
        return {**out, "count": [int(self.frames)]}  # images count frames, as LeRobot's stats do


class _Video:
    """One camera's mp4: frames appended at pts 0, 1, 2, ... (time base 1 / fps)."""

    def __init__(self, path: Path, height: int, width: int, fps=10):
        from fractions import Fraction

        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w", options={"movflags": "faststart"})
        self.pix_fmt = VIDEO_PIX_FMT
        s = self.container.add_stream(VIDEO_CODEC, rate=Fraction(fps).limit_denominator(1001))
        s.width, s.height, s.pix_fmt = width, height, self.pix_fmt
        s.options = {"crf": str(VIDEO_CRF), "g": str(VIDEO_GOP)}
        self.stream, self.frames, self.size = s, 0, (height, width)

    def add(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            fr.pts = self.frames
            self.frames += 1
            for p in self.stream.encode(fr):
                self.container.mux(p)

    def close(self) -> None:
        for p in self.stream.encode():
            self.container.mux(p)
        self.container.close()


def _feature(shape, dtype, names=None, fps=10) -> dict:
    return {"dtype": dtype, "shape": list(shape), "names": names, "fps": fps}


def _frame_columns(ep: dict, index: int, start: int, fps=10) -> dict:
    """The data parquet's columns of one episode (episode `index`, its first row `start`)."""
    T = len(ep["timestep"])
    return {STATE: ep["qpos"], VELOCITY: ep["qvel"], ACTION: ep["action"],
            "timestamp": (np.arange(T) / fps).astype(np.float32),
            "frame_index": np.arange(T, dtype=np.int64), "episode_index": np.full(T, index, np.int64),
            "index": start + np.arange(T, dtype=np.int64), "task_index": np.zeros(T, np.int64)}


def _info(num_episodes: int, num_frames: int, videos: dict, feats: RobotFeatures) -> dict:
    """meta/info.json."""
    fps = _fps(feats)
    vector = _feature((feats.qpos_dim,), "float32", list(feats.joint_names), fps)
    features = {STATE: vector, VELOCITY: vector,
                ACTION: _feature((feats.action_dim,), "float32", list(feats.action_names), fps)}
    for cam, v in videos.items():
        (h, w), key = v.size, video_key(cam)
        features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                         "info": {"video.height": h, "video.width": w, "video.codec": "h264",
                                  "video.pix_fmt": v.pix_fmt, "video.is_depth_map": False,
                                  "video.fps": fps, "video.channels": 3, "has_audio": False}}
    features["timestamp"] = _feature((1,), "float32", fps=fps)
    features.update({k: _feature((1,), "int64", fps=fps) for k in ("frame_index", "episode_index", "index", "task_index")})
    return {"codebase_version": CODEBASE_VERSION, "robot_type": "cfgdp_humanoid",
            "total_episodes": num_episodes, "total_frames": num_frames, "total_tasks": 1,
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": fps, "splits": {"train": f"0:{num_episodes}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH, "features": features}


def export_directory(data: str | Path, out: str | Path, episodes: list[int] | None = None,
                     log=_log.info) -> dict:
    """Export the episode files of `data` (episode_*.mcap, or rollout_*.mcap of an evaluation)
    as one LeRobot dataset `out`; returns {"written", "skipped", "failed": [(file, reason)],
    "seconds", "frames"}. Raises EpisodeError if `out` exists or no file can be read; a file
    that cannot be read (or has images of another size than the first) is left out and named."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data, out = Path(data), Path(out)
    if out.exists():
        raise EpisodeError(f"{out}: exists; export a LeRobot dataset into a new directory "
                           f"(nothing was changed)")
    files = export_files(data, episodes)
    t0 = time.perf_counter()
    written, failed = [], []
    cols: dict[str, list] = {}
    moments: dict = {}
    rows, videos, start, feats = [], {}, 0, None
    with fileio.atomic_directory(out) as tmp:
        try:
            for f in files:
                try:
                    ep = read_episode(f)
                except EpisodeError as e:
                    failed.append((str(f), str(e)))
                    _log.warning(f"not exported: {e}")
                    continue
                if feats is None:  # the first episode's features (cameras, image sizes) are the dataset's
                    feats = ep["features"]
                    videos = {cam: _Video(tmp / VIDEO_PATH.format(video_key=video_key(cam), chunk_index=0,
                                                                  file_index=0), *ep[cam].shape[1:3], _fps(feats))
                              for cam in feats.camera_names}
                    moments.update({video_key(cam): _PixelMoments() for cam in feats.camera_names})
                diff = ep["features"].differences(feats)
                if diff:
                    failed.append((str(f), f"{f}: its features differ from the first exported episode's "
                                           f"({'; '.join(diff)})"))
                    _log.warning(f"not exported: {failed[-1][1]}")
                    continue
                odd = [cam for cam in feats.camera_names if ep[cam].shape[1:3] != videos[cam].size]
                if odd:
                    failed.append((str(f), f"{f}: {odd[0]} images are {ep[odd[0]].shape[1:3]}, the "
                                           f"first exported episode's {videos[odd[0]].size}"))
                    _log.warning(f"not exported: {failed[-1][1]}")
                    continue
                T = len(ep["timestep"])
                for k, v in _frame_columns(ep, len(rows), start, feats.control_hz).items():
                    cols.setdefault(k, []).append(np.asarray(v))
                    moments.setdefault(k, _Moments()).add(np.reshape(v, (T, -1)))
                row = {"episode_index": len(rows), "tasks": [TASK], "length": T,
                       "data/chunk_index": 0, "data/file_index": 0,
                       "dataset_from_index": start, "dataset_to_index": start + T}
                for cam in feats.camera_names:
                    k, first = video_key(cam), videos[cam].frames
                    videos[cam].add(ep[cam])
                    moments[k].add(ep[cam])
                    row.update({f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": 0,
                                f"videos/{k}/from_timestamp": first / feats.control_hz,
                                f"videos/{k}/to_timestamp": (first + T) / feats.control_hz})
                row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                            ORIGIN_KEY: json.dumps(fileio.to_jsonable({**ep["meta"], "source_file": f.name}),
                                                   sort_keys=True)})
                rows.append(row)
                written.append(f.name)
                start += T
        finally:
            for v in videos.values():
                v.close()
        if not rows:
            raise EpisodeError(f"{data}: none of the {len(files)} episode files could be read "
                               f"(nothing was written)")
        table = {}
        for k, v in cols.items():
            a = np.concatenate(v)
            table[k] = (pa.FixedSizeListArray.from_arrays(pa.array(a.ravel()), a.shape[1]) if a.ndim == 2
                        else pa.array(a))
        (tmp / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(table), tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        (tmp / EPISODES_PATH).parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(rows), tmp / EPISODES_PATH)
        _write_tasks(tmp / "meta" / "tasks.parquet", [TASK])
        fileio.write_json_atomic(tmp / "meta" / "info.json", _info(len(rows), start, videos, feats))
        fileio.write_json_atomic(tmp / "meta" / "stats.json", {k: m.stats() for k, m in moments.items()})
        fileio.write_text_atomic(tmp / MAPPING_NAME, mapping_toml(feats))
    log(f"{out}: {len(rows)} episodes, {start} frames")
    return {"written": written, "skipped": [], "failed": failed, "frames": start,
            "seconds": time.perf_counter() - t0}


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as LeRobot writes it with pandas: column task_index, index "task"
    (pandas' schema metadata says so, for readers that use pandas)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
         "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)
