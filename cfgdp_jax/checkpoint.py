"""Checkpoints: one `.npz` per save, no pickle anywhere.

A checkpoint file `ckpt_<step:08d>.npz` holds every array leaf of a pytree (training state:
params, EMA params, optimiser state, PRNG key) under its path key, e.g.
`params/obs/head/conv0/w`, plus one uint8 array `__meta__` with UTF-8 JSON (config,
normaliser, step, anything JSON-able). It is written atomically (fileio.atomic_file: a temp
file in the same directory, fsynced, moved into place), so a reader (or a crash) never sees
half a file; the newest `keep` files are kept. Training (training/train.py) writes and resumes
checkpoints, the policy API (policies/api.py) reads them: this module sits below both. Loading uses `np.load(allow_pickle=False)` and restores into a
template pytree (from `jax.eval_shape` of the init function), checking every key and shape.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import jax
import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.config import ConfigError

META_KEY = "__meta__"
_NAME = re.compile(r"^ckpt_(\d{8})\.npz$")


def _key_str(path) -> str:
    parts = []
    for k in path:
        if isinstance(k, jax.tree_util.DictKey):
            parts.append(str(k.key))
        elif isinstance(k, jax.tree_util.SequenceKey):
            parts.append(str(k.idx))
        elif isinstance(k, jax.tree_util.GetAttrKey):
            parts.append(str(k.name))
        else:
            parts.append(str(k))
    return "/".join(parts)


def flatten_with_keys(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """{path key: numpy array} for every leaf of `tree` (nested dicts / tuples / NamedTuples)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    out = {}
    for path, leaf in flat:
        k = prefix + _key_str(path)
        if k in out or k == META_KEY:
            raise ValueError(f"checkpoint: duplicate key {k!r}")
        a = np.asarray(leaf)
        if a.dtype == object:
            raise ValueError(f"checkpoint: leaf {k!r} is an object array (would need pickle)")
        out[k] = a
    return out


def unflatten_into(template: Any, arrays: dict[str, np.ndarray], *, prefix: str = "",
                   where: str = "checkpoint") -> Any:
    """Fill `template`'s structure (arrays or ShapeDtypeStructs) from `arrays`; shapes checked."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for path, leaf in flat:
        k = prefix + _key_str(path)
        if k not in arrays:
            raise ConfigError(f"{where}: missing array {k!r} (written by a different model config?)")
        a = arrays[k]
        if tuple(a.shape) != tuple(leaf.shape):
            raise ConfigError(f"{where}: array {k!r} has shape {tuple(a.shape)}, the model expects "
                              f"{tuple(leaf.shape)} (written by a different model config?)")
        dtype = np.dtype(leaf.dtype)
        if a.dtype.kind == "V" and a.dtype.itemsize == dtype.itemsize:
            a = a.view(dtype)  # bfloat16 & co. are stored by numpy as raw void bytes
        leaves.append(a.astype(dtype, copy=False))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    return Path(directory) / f"ckpt_{int(step):08d}.npz"


def list_checkpoints(directory: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of the complete checkpoints in `directory`, ascending by step."""
    d = Path(directory)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _meta_array(meta: dict) -> np.ndarray:
    """The metadata as stored under META_KEY: sorted UTF-8 JSON as uint8."""
    return np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), np.uint8)


def _write_npz(path: Path, arrays: dict) -> Path:
    """np.savez (uncompressed) atomically and fsynced (never half-written)."""
    fileio.savez_atomic(path, compressed=False, fsync=True, **arrays)
    return path


def save_checkpoint(directory: str | os.PathLike, step: int, tree: Any, meta: dict, *,
                    keep: int = 3) -> Path:
    """Write `tree` and `meta` (JSON-able) atomically as ckpt_<step>.npz; prune to `keep` newest."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    arrays = flatten_with_keys(jax.device_get(tree))
    arrays[META_KEY] = _meta_array(dict(meta, step=int(step)))
    final = _write_npz(checkpoint_path(d, step), arrays)
    for _, old in list_checkpoints(d)[:-keep] if keep > 0 else []:
        try:
            old.unlink()
        except OSError:
            pass
    return final


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays by key, meta dict) of one checkpoint file; never unpickles."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise ConfigError(f"{p}: not a readable checkpoint ({e})") from None
    if META_KEY not in arrays:
        raise ConfigError(f"{p}: checkpoint lacks {META_KEY}")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: corrupt checkpoint metadata ({e})") from None
    return arrays, meta


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    ck = list_checkpoints(directory)
    return ck[-1][1] if ck else None


def export_inference(src: str | os.PathLike, dst: str | os.PathLike, *, prefix: str = "ema/") -> Path:
    """Write an inference-only copy of checkpoint `src` at `dst`: the `prefix` parameters
    (EMA by default) and the metadata, without the raw parameters and the optimiser state
    (a quarter of the size). `policies.api.load_run` reads it like a full checkpoint; training
    cannot resume from it. The metadata records `inference_only` and where it came from."""
    arrays, meta = read_checkpoint(src)
    keep = {k: v for k, v in arrays.items() if k.startswith(prefix)}
    if not keep:
        raise ConfigError(f"{src}: no '{prefix}' arrays to export")
    keep[META_KEY] = _meta_array(dict(meta, inference_only=True, exported_from=Path(src).name))
    out = Path(dst)
    out.parent.mkdir(parents=True, exist_ok=True)
    return _write_npz(out, keep)
