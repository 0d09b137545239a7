"""LeRobot dataset directories -> episode dicts, read with pyarrow and PyAV (no torch, no
`lerobot` package).

    handles = find_episodes("my_lerobot_dataset/")     # [(name, handle)] in episode order
    for key, ep_or_error in read_episode(handle, mapping, (64, 64)): ...

Layouts (by `codebase_version` in meta/info.json):
    v3.0   meta/info.json, meta/episodes/chunk-*/file-*.parquet (one row per episode: length,
           data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
           videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}),
           data/chunk-*/file-*.parquet and videos/<key>/chunk-*/file-*.mp4 holding several
           episodes each (paths from info.json's data_path / video_path templates)
    v2.x   meta/info.json, meta/episodes.jsonl, one parquet and one mp4 per episode
The mapping's cameras are video features (observation.images.<name>), joints.state /
joints.action vector features (observation.state, action) whose `names` in info.json give the
joint order; `timestamp` (seconds from the episode start) times every frame, and a video frame
at presentation time p belongs to the frame at timestamp p - from_timestamp. A timestamp is a
float32 (LeRobot's dtype), up to half a float32 step off the frame grid (1.3 s is 1.2999999523):
it is snapped to k / fps where within LeRobot's sync tolerance (1e-4 s), so that a last frame
whose time rounds down does not lose the control grid its last row. An episode row's
"cfgdp/episode" (written by `cfgdp export --format lerobot`) is the episode's own metadata:
the import keeps its seed and split (meta["origin"]).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from cfgdp_jax.data.importers.mapping import NEXT_STATE, Mapping
from cfgdp_jax.data.importers.resample import (ImportFailure, Stream, build_episode,
                                               check_times, resize)


@dataclass(frozen=True)
class EpisodeHandle:
    root: Path
    index: int
    length: int
    data_file: Path
    videos: tuple  # ((feature, mp4 path, from_timestamp s, to_timestamp s or None), ...)
    info: dict
    origin: dict | None = None  # the episode row's "cfgdp/episode" (a cfgdp export), parsed


ORIGIN_KEY = "cfgdp/episode"
SYNC_TOLERANCE_S = 1e-4  # LeRobot's default tolerance_s: timestamps this close to k / fps are k / fps


def _origin(row: dict) -> dict | None:
    try:
        origin = json.loads(row.get(ORIGIN_KEY) or "null")
    except (TypeError, ValueError):
        return None
    return origin if isinstance(origin, dict) else None


def _info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except OSError as e:
        raise ImportFailure(f"{path}: cannot read ({e.strerror}); not a LeRobot dataset?") from None
    except ValueError as e:
        raise ImportFailure(f"{path}: not valid JSON ({e})") from None
    for k in ("features", "fps", "data_path"):
        if k not in info:
            raise ImportFailure(f"{path}: lacks {k!r}")
    return info


def _fmt(template: str, **kw) -> str:
    return template.format(**kw)


def find_episodes(root: str | Path) -> list[tuple[str, EpisodeHandle]]:
    root = Path(root)
    info = _info(root)
    version = str(info.get("codebase_version", "v3.0"))
    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    out = []
    if version.startswith("v3"):
        import pyarrow.parquet as pq

        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise ImportFailure(f"{root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet")
        rows = []
        for f in files:
            try:
                rows += pq.read_table(f).to_pylist()
            except Exception as e:
                raise ImportFailure(f"{f}: not a readable parquet file ({e})") from None
        for r in sorted(rows, key=lambda r: r["episode_index"]):
            try:
                data = root / _fmt(info["data_path"], chunk_index=r["data/chunk_index"],
                                   file_index=r["data/file_index"])
                vids = tuple(
                    (k, root / _fmt(info["video_path"], video_key=k,
                                    chunk_index=r[f"videos/{k}/chunk_index"],
                                    file_index=r[f"videos/{k}/file_index"]),
                     float(r[f"videos/{k}/from_timestamp"]), float(r[f"videos/{k}/to_timestamp"]))
                    for k in videos)
            except (KeyError, IndexError, ValueError) as e:
                raise ImportFailure(f"{files[0].parent.parent}: episode {r.get('episode_index')}"
                                    f" lacks {e} (v3 episode metadata)") from None
            out.append((int(r["episode_index"]), int(r["length"]), data, vids, _origin(r)))
    else:  # v2.x: one file per episode
        path = root / "meta" / "episodes.jsonl"
        try:
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except (OSError, ValueError) as e:
            raise ImportFailure(f"{path}: cannot read the episode list ({e})") from None
        chunk = int(info.get("chunks_size", 1000))
        for r in sorted(rows, key=lambda r: r["episode_index"]):
            e = int(r["episode_index"])
            kw = {"episode_chunk": e // chunk, "episode_index": e}
            vids = tuple((k, root / _fmt(info["video_path"], video_key=k, **kw), 0.0, None)
                         for k in videos)
            out.append((e, int(r["length"]), root / _fmt(info["data_path"], **kw), vids, None))
    return [(f"episode_{e:06d}", EpisodeHandle(root, e, n, d, v, info, o)) for e, n, d, v, o in out]


@functools.lru_cache(maxsize=2)
def _table(path: Path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


def _names(feature: dict) -> list[str]:
    n = feature.get("names")
    if isinstance(n, dict):  # {"motors": [...]} in some datasets
        n = [x for v in n.values() for x in (v if isinstance(v, list) else [v])]
    return [str(x) for x in n] if isinstance(n, list) else []


def _vector(handle: EpisodeHandle, rows, feature: str, wanted: tuple, where: str) -> np.ndarray:
    info_path = handle.root / "meta" / "info.json"
    feat = handle.info["features"].get(feature)
    if feat is None:
        raise ImportFailure(f"{info_path}: no feature {feature!r} (it has "
                            f"{', '.join(handle.info['features'])})")
    if feature not in rows.column_names:
        raise ImportFailure(f"{where}: no column {feature!r}, which info.json lists: the parquet"
                            f" file does not match info.json")
    try:
        a = np.asarray(rows.column(feature).to_pylist(), dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise ImportFailure(f"{where}: column {feature!r} is not a vector of numbers ({e})") from None
    shape = list(feat.get("shape", []))
    if a.ndim != 2 or (shape and a.shape[1:] != tuple(shape)):
        raise ImportFailure(f"{where}: column {feature!r} has shape {a.shape[1:]}, info.json "
                            f"says {shape}: the parquet file does not match info.json")
    names = _names(feat)
    missing = [n for n in wanted if n not in names]
    if missing:
        raise ImportFailure(f"{info_path}: feature {feature!r} has no joint "
                            f"{', '.join(repr(n) for n in missing)} of the mapping's joints.names"
                            f" (it names {', '.join(names) or 'none'})")
    return a[:, [names.index(n) for n in wanted]]


def _frames(path: Path, start: float, end: float | None, size, where: str, feature: str):
    """(times s [n] relative to `start`, resized RGB frames [n], original (h, w)) of the video
    frames of `path` with presentation time in [start, end)."""
    import av

    times, frames, orig = [], [], None
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            if start > 0:
                c.seek(int(start / s.time_base), stream=s, backward=True, any_frame=False)
            for fr in c.decode(s):
                t = float(fr.pts * s.time_base) if fr.pts is not None else float(fr.time)
                if t < start - 1e-6:
                    continue
                if end is not None and t >= end - 1e-6:
                    break
                img = fr.to_ndarray(format="rgb24")
                orig = orig or [int(img.shape[0]), int(img.shape[1])]
                times.append(t - start)
                frames.append(resize(img, *size))
    except FileNotFoundError:
        raise ImportFailure(f"{path}: no such video (feature {feature})") from None
    except Exception as e:  # PyAV raises av.error.* for truncated / corrupt files
        if not frames:
            raise ImportFailure(f"{path}: feature {feature}: not a readable video, truncated or"
                                f" corrupt ({type(e).__name__}: {e})") from None
        raise ImportFailure(f"{path}: feature {feature}: the video breaks off after "
                            f"{len(frames)} frames of the episode ({type(e).__name__}: {e}); "
                            f"truncated?") from None
    return np.asarray(times), frames, orig


def read_episode(handle: EpisodeHandle, mapping: Mapping, features
                 ) -> Iterator[tuple[str, dict | ImportFailure]]:
    key = f"episode_{handle.index:06d}"
    try:
        yield key, _read(handle, mapping, features)
    except ImportFailure as e:
        yield key, e


def _read(handle: EpisodeHandle, mapping: Mapping, features) -> dict:
    import pyarrow.compute as pc

    where = f"{handle.data_file} (episode {handle.index})"
    try:
        table = _table(handle.data_file)
    except FileNotFoundError:
        raise ImportFailure(f"{handle.data_file}: no such parquet file (episode {handle.index})") from None
    except Exception as e:
        raise ImportFailure(f"{handle.data_file}: not a readable parquet file ({e})") from None
    for col in ("timestamp", "episode_index"):
        if col not in table.column_names:
            raise ImportFailure(f"{where}: no column {col!r}: the parquet file does not match "
                                f"info.json")
    rows = table.filter(pc.equal(table.column("episode_index"), handle.index))
    if rows.num_rows != handle.length:
        raise ImportFailure(f"{where}: {rows.num_rows} rows, the episode metadata says "
                            f"{handle.length}: the parquet file does not match the metadata")
    fps = float(handle.info["fps"])
    ts = np.asarray(rows.column("timestamp").to_pylist(), dtype=np.float64)
    k = np.round(ts * fps)  # float32 seconds -> the frame grid (module docstring)
    ts = np.where(np.abs(ts - k / fps) < SYNC_TOLERANCE_S, k / fps, ts)
    times = check_times(np.round(ts * 1e9).astype(np.int64), where, "timestamp")
    pos = _vector(handle, rows, mapping.state, mapping.joint_names, where)
    state = Stream(mapping.state, times, lambda idx: (pos[idx], None))
    action = None
    if mapping.action != NEXT_STATE:
        act = _vector(handle, rows, mapping.action, mapping.action_names or mapping.joint_names, where)
        action = Stream(mapping.action, times, lambda idx: act[idx])
    vids = {k: (p, a, b) for k, p, a, b in handle.videos}
    cams, original = {}, {}
    for cam, feature in mapping.cameras.items():
        if feature not in vids:
            raise ImportFailure(f"{handle.root / 'meta' / 'info.json'}: no video feature "
                                f"{feature!r} (camera {cam}; it has {', '.join(vids) or 'none'})")
        path, a, b = vids[feature]
        c = features.camera(cam)
        vt, frames, orig = _frames(path, a, b, (c.height, c.width), where, feature)
        if len(frames) < handle.length or (len(vt) and vt[-1] < ts[-1] - 1.5 / fps):
            raise ImportFailure(f"{path}: feature {feature}: {len(frames)} video frames for the "
                                f"{handle.length} of episode {handle.index}: truncated video?")
        original[cam] = orig
        cams[cam] = Stream(feature, check_times(np.round(vt * 1e9).astype(np.int64), str(path),
                                                feature),
                           lambda idx, fr=frames: [fr[i] for i in idx])
    meta = {"source_file": str(handle.data_file.relative_to(handle.root)),
            "lerobot_episode": handle.index, "image_size_original": original}
    if handle.origin:
        meta["origin"] = handle.origin
    return build_episode(cams, state, action, mapping.period_ns, features, meta, where)
