"""A dataset of episodes as concatenated numpy arrays (like diffusion_policy's replay buffer).

    ds = load_dataset("data/screw")               # reads data/screw/episode_*.mcap (cached)
    ds = dataset_from_episodes([ep0, ep1, ...])   # from in-memory episode dicts (tests, sim)
    for e in ds.train_episodes(): frames = ds.episode_slice(e)   # a slice into the N frames

Frames of all episodes are concatenated along axis 0 (N frames in total); episode e occupies
rows `episode_slice(e)` (`episode_ends` is cumulative, int64 [E]). Loading
decodes every file once and caches the arrays as an `.npz` (no pickle) under
`<directory>/.cache/`, keyed by a hash of the episode files' names, sizes and mtimes; a stale or
corrupt cache is rebuilt. Bad files are skipped with one warning line each (`on_error="skip"`),
or raise (`on_error="raise"`). See docs/data.md.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax import tasks
from cfgdp_jax.data.episode import BASE_FIELDS, EpisodeError, frame_fields, task_of, validate_episode
from cfgdp_jax.data.features import RobotFeatures, episode_features
from cfgdp_jax.data.mcap_io import read_episode
from cfgdp_jax.fileio import to_jsonable

_log = logging.getLogger(__name__)

# Bump when the cache layout or the decoding changes: old caches are then ignored and rebuilt.
CACHE_VERSION = 1
CACHE_DIRNAME = ".cache"
EPISODE_GLOB = "episode_*.mcap"
SPLITS = ("train", "val")


@dataclass(frozen=True, eq=False)
class Dataset:
    """Episodes concatenated over frames. N = total frames, E = episodes, H x W = image size.

    images        {camera: uint8 [N, H, W, 3]} RGB, one entry per camera of `features`, in
                  its order (also readable as attributes: ds.head for the simulator's data)
    qpos, qvel    float32 [N, J]        joint positions (features.joint_units) / velocities
    action        float32 [N, A]        commanded joint targets at each frame
    timestep      int32   [N]           S_t, restarting at 0 in every episode
    trace         {name: [N]} the task's per-frame fields (tasks/base.Task.trace_fields; also
                  readable as attributes: ds.cycles, ds.grasped, ... for the screwing task)
    task          the episodes' task (its name)
    episode_ends  int64   [E]           cumulative frame counts (episode e ends at row ends[e])
    split         <U5     [E]           "train" or "val" per episode
    meta          tuple of E dicts      each episode's metadata (seed, workpiece_pose, ...)
    files         tuple of E str        source file per episode ("" for in-memory episodes)
    features      data/features.RobotFeatures: joints, actions, cameras, control rate
    """

    images: dict
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    timestep: np.ndarray
    trace: dict
    episode_ends: np.ndarray
    split: np.ndarray
    meta: tuple = ()
    files: tuple = ()
    skipped: tuple = ()  # (file, reason) of each bad file left out by load_dataset
    fingerprint: dict | None = None  # load_dataset's data_fingerprint of the directory (None in memory)
    features: RobotFeatures | None = None
    task: str = tasks.DEFAULT

    def __getattr__(self, name: str):
        """A camera's images by its name (ds.head) and a trace field by its (ds.cycles), as the
        frame arrays are attributes."""
        for group in ("images", "trace"):
            arrays = self.__dict__.get(group)
            if arrays is not None and name in arrays:
                return arrays[name]
        raise AttributeError(f"{type(self).__name__} has no attribute, camera or trace field {name!r}")

    def frame_arrays(self) -> dict:
        """{name: [N]} of every per-frame array but the images (qpos ... timestep, the trace)."""
        return {**{k: getattr(self, k) for k in BASE_FIELDS}, **self.trace}

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.images)

    def arrays(self) -> dict:
        """{camera: images, qpos, action, timestep}: what training windows are cut from."""
        return {**self.images, "qpos": self.qpos, "action": self.action, "timestep": self.timestep}

    # -- sizes -------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_ends))

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def episode_lengths(self) -> np.ndarray:
        """int64 [E]: frames per episode."""
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the first camera's images."""
        return tuple(int(s) for s in next(iter(self.images.values())).shape[1:3])

    @property
    def success(self) -> np.ndarray:
        """bool [E]: each episode's recorded outcome (meta["success"])."""
        return np.array([bool(m.get("success", False)) for m in self.meta], dtype=bool)

    # -- episodes ----------------------------------------------------------------------------
    def episode_slice(self, e: int) -> slice:
        """Rows of episode `e` in the frame arrays."""
        if not 0 <= e < self.num_episodes:
            raise IndexError(f"episode {e} out of range (dataset has {self.num_episodes})")
        start = 0 if e == 0 else int(self.episode_ends[e - 1])
        return slice(start, int(self.episode_ends[e]))

    def episodes_in(self, split: str) -> np.ndarray:
        """int64 [k]: indices of the episodes in `split` ("train" or "val"), ascending."""
        if split not in SPLITS:
            raise ValueError(f"split {split!r}: must be one of {SPLITS}")
        return np.flatnonzero(self.split == split).astype(np.int64)

    def train_episodes(self) -> np.ndarray:
        return self.episodes_in("train")

    def val_episodes(self) -> np.ndarray:
        return self.episodes_in("val")

    def episode(self, e: int) -> dict:
        """Episode `e` as an episode dict (views into the frame arrays, plus its meta)."""
        s = self.episode_slice(e)
        ep = {**{c: v[s] for c, v in self.images.items()}, **{k: v[s] for k, v in self.frame_arrays().items()}}
        ep["meta"] = dict(self.meta[e]) if self.meta else {}
        if self.features is not None:
            ep["features"] = self.features
        return ep

    def select(self, episodes: Iterable[int]) -> "Dataset":
        """A new Dataset holding only `episodes` (in the given order); copies the frames."""
        idx = [int(e) for e in episodes]
        if not idx:
            raise EpisodeError("Dataset.select: no episodes selected")
        rows = np.concatenate([np.arange(self.episode_slice(e).start, self.episode_slice(e).stop)
                               for e in idx])
        lengths = self.episode_lengths[idx]
        kw = {k: getattr(self, k)[rows] for k in BASE_FIELDS}
        return Dataset(images={c: v[rows] for c, v in self.images.items()}, **kw,
                       trace={k: v[rows] for k, v in self.trace.items()}, task=self.task,
                       features=self.features, episode_ends=np.cumsum(lengths).astype(np.int64),
                       split=self.split[idx].copy(),
                       meta=tuple(self.meta[e] for e in idx) if self.meta else (),
                       files=tuple(self.files[e] for e in idx) if self.files else (),
                       skipped=self.skipped, fingerprint=self.fingerprint)


def dataset_from_episodes(episodes: Sequence[dict], files: Sequence[str] | None = None) -> Dataset:
    """Concatenate episode dicts (the contract in data/episode.py) into a Dataset.

    Each episode is validated; all must share the features (joints, cameras, image sizes,
    control rate; data/features.py). The split of episode e is
    `ep["meta"]["split"]` ("train" / "val"). `files` optionally names the source of each episode.
    """
    if len(episodes) == 0:
        raise EpisodeError("dataset_from_episodes: no episodes")
    eps = []
    for i, ep in enumerate(episodes):
        where = files[i] if files else f"episode {i}"
        ep = validate_episode(ep, where=where)
        split = ep["meta"].get("split")
        if split not in SPLITS:
            raise EpisodeError(f"{where}: meta.split={split!r}, expected 'train' or 'val'")
        eps.append(ep)
    feats = eps[0]["features"]
    task = task_of(eps[0])
    for i, ep in enumerate(eps):
        if task_of(ep).name != task.name:
            where = files[i] if files else f"episode {i}"
            raise EpisodeError(f"{where}: an episode of task {task_of(ep).name!r} among episodes of "
                               f"task {task.name!r}")
        diff = ep["features"].differences(feats)
        if diff:
            where = files[i] if files else f"episode {i}"
            raise EpisodeError(f"{where}: its features differ from the other episodes' "
                               f"({'; '.join(diff)})")
    kw = {k: np.concatenate([ep[k] for ep in eps]).astype(dtype, copy=False)
          for k, dtype in frame_fields(task).items()}
    trace = {k: kw.pop(k) for k in task.field_names}
    images = {c: np.concatenate([ep[c] for ep in eps]).astype(np.uint8, copy=False)
              for c in feats.camera_names}
    lengths = np.array([len(ep["timestep"]) for ep in eps], dtype=np.int64)
    return Dataset(images=images, **kw, trace=trace, task=task.name, features=feats,
                   episode_ends=np.cumsum(lengths),
                   split=np.array([ep["meta"]["split"] for ep in eps], dtype="<U5"),
                   meta=tuple(to_jsonable(ep["meta"]) for ep in eps),
                   files=tuple(files) if files else ("",) * len(eps))


# ----------------------------------------------------------------------------------------------
# Loading from a directory of MCAP files, with an .npz cache
# ----------------------------------------------------------------------------------------------


def episode_files(directory: str | os.PathLike) -> list[Path]:
    """The `episode_*.mcap` files in `directory`, sorted by name."""
    return sorted(Path(directory).glob(EPISODE_GLOB))


# dataset.json keys that a rerun of `cfgdp demos` / `cfgdp import` over the same episodes changes
# (timings, what this run wrote or kept, the command's bookkeeping settings): not part of the
# data's fingerprint.
RERUN_SUMMARY_KEYS = ("timing", "generated", "reused", "written", "kept", "failed", "status", "config")


def data_fingerprint(directory: str | os.PathLike, files: Sequence[Path] | None = None) -> dict:
    """What a training run records of its data (training/train.py): {"directory", "summary_sha256"
    (of dataset.json without RERUN_SUMMARY_KEYS; None without a dataset.json), "files" (the
    episode file names), "sha256" (of the summary hash and every file's name and size)}. The
    same episodes give the same "sha256" after a rerun of the command that wrote them; another
    dataset, an episode more or less, or a file of another size give another."""
    directory = Path(directory)
    files = episode_files(directory) if files is None else list(files)
    summary_sha = None
    summary_path = directory / "dataset.json"
    if summary_path.exists():
        try:
            full = json.loads(summary_path.read_text())
            summary = {k: v for k, v in full.items() if k not in RERUN_SUMMARY_KEYS}
            if _default_features(full):  # what the summary read as without them
                summary.pop("features")
            text = json.dumps(summary, sort_keys=True)
        except (OSError, ValueError, AttributeError):
            text = summary_path.read_bytes().decode("utf-8", "replace")
        summary_sha = hashlib.sha256(text.encode()).hexdigest()
    h = hashlib.sha256(f"cfgdp-data\n{summary_sha}\n".encode())
    for f in files:
        h.update(f"{f.name}\t{f.stat().st_size}\n".encode())
    return {"directory": str(directory.resolve()), "summary_sha256": summary_sha,
            "files": [f.name for f in files], "sha256": h.hexdigest()}


def _default_features(summary: dict) -> bool:
    """Whether a dataset.json's features are the simulator's at its config (what a summary from
    before the features reads as): they leave the data's fingerprint as it was."""
    from cfgdp_jax.data.features import FeaturesError, simulator_features

    f, sim = summary.get("features"), (summary.get("config") or {}).get("sim") or {}
    try:
        return f is not None and RobotFeatures.from_json(f) == simulator_features(
            sim["image_height"], sim["image_width"], sim.get("control_hz", 10))
    except (FeaturesError, KeyError, TypeError):
        return False


def summary_features(directory: str | os.PathLike) -> RobotFeatures | None:
    """The features `directory/dataset.json` declares (None: no dataset.json, or one from before
    the features); FeaturesError names the file and the field."""
    path = Path(directory) / "dataset.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or "features" not in summary:
        return None
    return RobotFeatures.from_json(summary["features"], where=f"{path}: features")


def _cache_key(files: Sequence[Path]) -> str:
    h = hashlib.sha256(f"cfgdp-dataset-cache-v{CACHE_VERSION}\n".encode())
    for f in files:
        st = f.stat()
        h.update(f"{f.name}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


def _read_one(path: str) -> tuple[str, dict | None, str | None]:
    """Worker: (path, episode or None, error message or None). Top-level for process pools."""
    try:
        return path, read_episode(path, decode_images=True), None
    except EpisodeError as e:
        return path, None, str(e)


def _read_all(paths: list[str], workers: int) -> list[tuple[str, dict | None, str | None]]:
    if workers <= 1 or len(paths) < 8:
        return [_read_one(p) for p in paths]
    # spawn, not fork: the parent may hold jax / XLA threads, which fork does not survive.
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        return list(pool.map(_read_one, paths, chunksize=max(1, len(paths) // (4 * workers))))


def _save_cache(path: Path, ds: Dataset, skipped: list[tuple[str, str]]) -> None:
    """Write the cache atomically (fileio.savez_atomic)."""
    arrays = {**ds.images, **ds.frame_arrays()}
    arrays["episode_ends"] = ds.episode_ends
    arrays["split"] = ds.split
    side = {"version": CACHE_VERSION, "meta": list(ds.meta), "files": list(ds.files),
            "skipped": skipped, "features": ds.features.to_json(), "task": ds.task}
    arrays["json"] = np.array(json.dumps(side))
    fileio.savez_atomic(path, compressed=False, **arrays)
    for old in path.parent.glob("dataset-*.npz"):  # drop caches of earlier directory states
        if old != path:
            try:
                old.unlink()
            except OSError:
                pass


def _load_cache(path: Path) -> tuple[Dataset, list[tuple[str, str]]] | None:
    """The cached Dataset and skipped list, or None if missing / corrupt / another version."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            side = json.loads(str(z["json"][()]))
            if side.get("version") != CACHE_VERSION:
                return None
            task = tasks.get(side.get("task", tasks.DEFAULT))
            kw = {k: z[k] for k in BASE_FIELDS}
            trace = {k: z[k] for k in task.field_names}
            # a cache from before the features: the simulator's cameras
            feats = (RobotFeatures.from_json(side["features"], str(path)) if "features" in side
                     else episode_features(z))
            ds = Dataset(images={c: z[c] for c in feats.camera_names}, **kw, trace=trace, task=task.name,
                         features=feats,
                         episode_ends=z["episode_ends"].astype(np.int64),
                         split=z["split"].astype("<U5"), meta=tuple(side["meta"]),
                         files=tuple(side["files"]))
        if len(ds.meta) != ds.num_episodes or ds.num_frames != len(ds.timestep):
            return None
        return ds, [tuple(s) for s in side["skipped"]]
    except Exception:  # a truncated / corrupt cache is simply rebuilt
        return None


def shard_blocks(num: int, shards: int) -> list[np.ndarray]:
    """Positions 0..num-1 in `shards` contiguous blocks of near-equal size (the first blocks one
    larger), as np.array_split: the episode files of each data shard (training/train.py)."""
    return np.array_split(np.arange(num, dtype=np.int64), shards)


def load_dataset(directory: str | os.PathLike, *, split: str | None = None,
                 on_error: str = "skip", cache: bool = True, workers: int = 1,
                 verbose: bool = True, files: Sequence[int] | None = None) -> Dataset:
    """Load every `episode_*.mcap` in `directory` into one Dataset.

    split: None (all episodes) or "train" / "val" (only those episodes).
    on_error: "skip" (a bad file is left out with one warning line naming it and the reason;
        the other episodes still load) or "raise" (the first bad file raises EpisodeError).
    cache: read / write the decoded arrays under `<directory>/.cache/dataset-<key>.npz`.
    files: positions in `episode_files(directory)` to load, the others are not read (one
        process's share of a multi-process training run); no cache. The fingerprint is still
        the whole directory's.
    workers: processes decoding files. 1 (default): in-process. > 1: a `spawn` process pool
        (for >= 8 files), which re-imports the `__main__` module in each worker, so a script
        calling this must guard its top level with `if __name__ == "__main__":` (the `cfgdp`
        command and pytest do). Decoding happens once per directory state (then cached).
    Raises EpisodeError naming the directory when it holds no (loadable) episodes.
    """
    if on_error not in ("skip", "raise"):
        raise ValueError(f"on_error={on_error!r}: must be 'skip' or 'raise'")
    if split is not None and split not in SPLITS:
        raise ValueError(f"split={split!r}: must be None, 'train' or 'val'")
    directory = Path(directory)
    if not directory.is_dir():
        raise EpisodeError(f"{directory}: not a directory")
    share = files
    files = episode_files(directory)
    if not files:
        raise EpisodeError(f"{directory}: no {EPISODE_GLOB} files")
    cache_path = directory / CACHE_DIRNAME / f"dataset-{_cache_key(files)}.npz"
    if share is not None:
        cache = False
    loaded = _load_cache(cache_path) if cache else None
    if loaded is None:
        results = _read_all([str(f) for f in (files if share is None else [files[int(i)] for i in share])],
                            workers)
        good = [(p, ep) for p, ep, err in results if err is None]
        skipped = [(p, err) for p, ep, err in results if err is not None]
        if skipped and on_error == "raise":
            raise EpisodeError(skipped[0][1])
        if not good:
            raise EpisodeError(f"{directory}: no loadable episodes ({len(skipped)} bad files)")
        ds = dataset_from_episodes([ep for _, ep in good], files=[Path(p).name for p, _ in good])
        if cache:
            try:
                _save_cache(cache_path, ds, skipped)
            except OSError as e:  # a read-only dataset still loads, just uncached
                _log.warning(f"load_dataset: could not write cache {cache_path}: {e}")
    else:
        ds, skipped = loaded
        if skipped and on_error == "raise":
            raise EpisodeError(skipped[0][1])
    declared = summary_features(directory)
    if declared is not None and ds.features.differences(declared):
        raise EpisodeError(f"{directory / 'dataset.json'}: its features differ from the episode files' "
                           f"({'; '.join(declared.differences(ds.features))})")
    if verbose:
        for _, err in skipped:  # one line per bad file; err starts with the file's path
            _log.warning(f"load_dataset skipped {err}")
    ds = dataclasses.replace(ds, skipped=tuple((str(p), str(e)) for p, e in skipped),
                             fingerprint=data_fingerprint(directory, files))
    if split is not None:
        idx = ds.episodes_in(split)
        if len(idx) == 0:
            raise EpisodeError(f"{directory}: no episodes in split {split!r}")
        ds = ds.select(idx)
    return ds




__all__ = ["Dataset", "dataset_from_episodes", "load_dataset", "episode_files", "data_fingerprint",
            "shard_blocks", "summary_features"]
