"""Atomic file writes and JSON conversion, shared by every part that writes to disk.

Every writer puts its bytes in a hidden temp file in the target's directory and moves it into
place with `os.replace`, so a reader (or a crash) never sees half a file and an existing file is
only ever replaced whole.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def to_jsonable(x: Any) -> Any:
    """Plain JSON types from numpy scalars / arrays, recursively (non-finite floats -> None)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x) if np.isfinite(x) else None
    return x


def default_file_mode() -> int:
    """0o666 minus the process umask: what open() would give (mkstemp files are 0o600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temp path beside `path`; on success move it onto `path`, on error remove it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix or p.suffix or ".tmp", dir=p.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh hidden directory path beside `path` (not yet created, for writers that
    create their own directory); on success rename it to `path`, which must not exist (a
    FileExistsError then, and the new directory is removed); on error remove it."""
    import shutil

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    holder = Path(tempfile.mkdtemp(prefix=f".{p.name}.", dir=p.parent))
    tmp = holder / p.name
    try:
        yield tmp
        if p.exists():
            raise FileExistsError(f"{p}: exists; refusing to overwrite it")
        os.rename(tmp, p)
    finally:
        shutil.rmtree(holder, ignore_errors=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_text_atomic(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n")


def save_figure_atomic(fig, path: str | os.PathLike, dpi: int = 110) -> None:
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def savez_atomic(path: str | os.PathLike, **arrays) -> None:
    with atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
