"""`cfgdp import`: a robot's recordings -> the project's episode files (docs/data.md).

    cfgdp import --input recordings/ --mapping robot.toml --data data/robot [--config cpu]

Reads every input (a rosbag2 directory, or a LeRobot dataset's episodes) with the mapping
file (mapping.py), resamples it to the control rate (resample.py), resizes the images to each
camera's stored size (the mapping's, default the preset's `sim.image_height` x
`sim.image_width`) and writes `<data>/episode_NNNN.mcap` with the
project's episode writer, then `<data>/dataset.json` (source, input, mapping, resampling,
counts, split, failures, timings). Train / validation split: by input (all segments of a bag
share it) with `split.val_fraction` and `split.seed` of the mapping, like `cfgdp demos`; a bag
exported by `cfgdp export` keeps its recorded split and seed.

Bad inputs are reported one line each (file, topic / feature, what is wrong) and left out;
the others still import (exit code 1 when any failed, 0 otherwise). Nothing on disk is
overwritten: a rerun into the same directory keeps the episodes it already imported (matched
by input and segment) and numbers new ones after them; every file is written atomically.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.config import to_dict
from cfgdp_jax.data.dataset import summary_features
from cfgdp_jax.data.demos import SUMMARY_NAME, episode_path, split_assignment, summarize
from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.data.importers.mapping import Mapping
from cfgdp_jax.data.importers.resample import ImportFailure
from cfgdp_jax.data.importers import lerobot, rosbag2
from cfgdp_jax.data.mcap_io import read_metadata, write_episode

_log = logging.getLogger(__name__)

SUMMARY_VERSION = 1


def _inputs(mapping: Mapping, root: Path) -> list[tuple[str, object]]:
    """[(input name, handle)] in a fixed order, and the reader of a handle."""
    if mapping.format == "rosbag2":
        return [(b.name, b) for b in rosbag2.find_bags(root)]
    return lerobot.find_episodes(root)


def _read(mapping: Mapping, handle, features):
    if mapping.format == "rosbag2":
        return rosbag2.read_bag(handle, mapping, features)
    return lerobot.read_episode(handle, mapping, features)


def _existing(directory: Path, source: str) -> tuple[dict[str, dict], int]:
    """{import key: meta} of the episode files already in `directory`, and the next index.
    Refuses a directory holding episodes of another kind (demos, another importer's)."""
    summary = directory / SUMMARY_NAME
    if summary.exists():
        try:
            have = json.loads(summary.read_text()).get("source", "scripted")
        except (OSError, ValueError, AttributeError):
            have = None
        if have != source:
            raise EpisodeError(f"{directory} holds a dataset of source {have!r} ({summary}); "
                               f"import {source} into another --data directory (nothing was "
                               f"changed)")
    found, nxt = {}, 0
    for f in sorted(directory.glob("episode_*.mcap")):
        stem = f.stem.split("_", 1)[1]
        if stem.isdigit():
            nxt = max(nxt, int(stem) + 1)
        try:
            meta = read_metadata(f).get("episode", {})
        except EpisodeError:
            continue  # a broken file keeps its number; the loader reports it
        if "import_key" not in meta or meta.get("source") != source:
            raise EpisodeError(f"{f}: not an episode imported from {source}; import into "
                               f"another --data directory (nothing was changed)")
        found[str(meta["import_key"])] = {**meta, "file": f.name}
    return found, nxt


def import_recordings(input_dir: str | Path, mapping: Mapping, directory: str | Path, cfg,
                      log=_log.info) -> dict:
    """Import every input of `input_dir` into `directory`; returns the dataset.json summary."""
    input_dir, directory = Path(input_dir), Path(directory)
    if not input_dir.is_dir():
        raise EpisodeError(f"{input_dir}: not a directory")
    features = mapping.features(cfg)
    existing, index = _existing(directory, mapping.format)  # refuse a wrong directory first
    have = summary_features(directory)
    if have is not None and have.differences(features):
        raise EpisodeError(f"{directory / SUMMARY_NAME}: holds another robot's data "
                           f"({'; '.join(have.differences(features))}: 'here' the directory, 'there' "
                           f"{mapping.path}); import into another --data directory (nothing was changed)")
    inputs = _inputs(mapping, input_dir)
    if not inputs:
        raise EpisodeError(f"{input_dir}: no {mapping.format} inputs found"
                           + (" (no subdirectory holds a metadata.yaml)"
                              if mapping.format == "rosbag2" else ""))
    directory.mkdir(parents=True, exist_ok=True)
    split = split_assignment(len(inputs), mapping.val_fraction, mapping.split_seed)
    t0 = time.perf_counter()
    written, kept, failed = [], [], []
    for (name, handle), sp in zip(inputs, split):
        if name in existing or any(k.startswith(name + "#") for k in existing):
            kept += [k for k in existing if k == name or k.startswith(name + "#")]
            continue
        for key, ep in _read(mapping, handle, features):
            if isinstance(ep, ImportFailure):
                failed.append((key, str(ep)))
                log(f"warning: not imported: {ep}")
                continue
            origin = ep["meta"].get("origin", {})
            meta = {"seed": origin.get("seed", index),
                    "workpiece_pose": origin.get("workpiece_pose", {}),
                    "required_cycles": mapping.meta.get("required_cycles",
                                                        origin.get("required_cycles", cfg.sim.cycles)),
                    "success": bool(origin.get("success", True)),
                    "split": origin.get("split", str(sp)) if origin.get("split") in ("train", "val")
                    else str(sp),
                    **{k: v for k, v in mapping.meta.items() if k != "required_cycles"},
                    **ep["meta"], "source": mapping.format, "import_key": key,
                    "input": str(input_dir)}
            path = episode_path(directory, index)
            try:
                write_episode(path, {**ep, "meta": meta}, cfg.data.image_format,
                              cfg.data.jpeg_quality)
            except EpisodeError as e:
                failed.append((key, str(e)))
                log(f"warning: not imported: {key}: {e}")
                continue
            written.append(path.name)
            existing[key] = {**meta, "length": len(ep["timestep"]), "file": path.name}
            index += 1
    seconds = time.perf_counter() - t0
    metas = sorted(existing.values(), key=lambda m: m["file"])
    light = [{"cycles": np.zeros(int(m["length"]), np.int32), "meta": m} for m in metas]
    summary = summarize(cfg, light, [m["split"] for m in metas]) if light else {}
    summary.update({
        "version": SUMMARY_VERSION, "status": "complete", "source": mapping.format,
        "input": str(input_dir.resolve()), "mapping_file": mapping.path,
        "mapping": mapping.to_dict(),
        "resampling": {"control_hz": mapping.control_hz, "method": "nearest sample by timestamp",
                       "grid": "t_k = t_0 + k / control_hz from the latest first sample of all "
                               "streams to the earliest last one; S_t = k",
                       "image_size": {c.name: [c.height, c.width] for c in features.cameras},
                       "image_resize": "OpenCV INTER_AREA"},
        "features": features.to_json(),
        "config": {"name": cfg.name, "sim": to_dict(cfg.sim), "data": to_dict(cfg.data)},
        "files": [m["file"] for m in metas], "written": written, "kept": kept,
        "failed": [{"input": k, "reason": r} for k, r in failed],
        "timing": {"import_s": seconds,
                   "episodes_per_s": len(written) / seconds if seconds > 0 else None},
    })
    fileio.write_json_atomic(directory / SUMMARY_NAME, summary)
    return summary
