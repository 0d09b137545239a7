"""Atomic file writes and JSON conversion, shared by every part that writes to disk.

Every writer puts its bytes in a hidden temp file in the target's directory and moves it into
place with `os.replace`, so a reader (or a crash) never sees half a file and an existing file is
only ever replaced whole.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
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
def atomic_path(path: str | os.PathLike, suffix: str | None = None, *, overwrite: bool = True,
                fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path beside `path`; on success move it onto `path`, on error remove it.

    overwrite=False: never replace an existing file (FileExistsError, also when `path`
    appeared while writing: the move is a hard link, which fails on an existing name).
    fsync=True: flush the bytes to the disk before the move (checkpoints, episodes).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not overwrite and p.exists():
        raise FileExistsError(f"{p}: exists; refusing to overwrite it")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix or p.suffix or ".tmp", dir=p.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, default_file_mode())
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, p)
        else:
            try:  # link() fails if `path` appeared meanwhile: never clobber another writer's file
                os.link(tmp, p)
            except FileExistsError:
                raise FileExistsError(f"{p}: exists; refusing to overwrite it") from None
            except OSError:  # filesystems without hard links
                os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "wb", **kw) -> Iterator[Any]:
    """An open file (binary by default) whose content replaces `path` whole on success
    (atomic_path's keywords: overwrite, fsync)."""
    with atomic_path(path, **kw) as tmp, open(tmp, mode) as f:
        yield f


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh hidden directory path beside `path` (not yet created, for writers that
    create their own directory); on success rename it to `path`, which must not exist (a
    FileExistsError then, and the new directory is removed); on error remove it."""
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


def finished_result(path: str | os.PathLike, settings: dict, needed=()) -> dict | None:
    """The JSON result at `path` if it was written with these `settings` (its "settings" key)
    and the files `needed` (names beside it) exist; None if absent, unreadable, of other
    settings or incomplete (the caller then computes it again)."""
    path = Path(path)
    if not path.exists() or not all((path.parent / f).exists() for f in needed):
        return None
    try:
        old = json.loads(path.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    return old if isinstance(old, dict) and old.get("settings") == settings else None


def save_figure_atomic(fig, path: str | os.PathLike, dpi: int = 110) -> None:
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def savez_atomic(path: str | os.PathLike, *, compressed: bool = True, fsync: bool = False,
                 **arrays) -> None:
    """np.savez(_compressed) of `arrays` at `path`, atomically (never pickled)."""
    with atomic_file(path, suffix=".npz", fsync=fsync) as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


def write_lines_atomic(path: str | os.PathLike, lines) -> None:
    """Each item of `lines` plus a newline, replacing `path` whole (e.g. a JSON-lines log)."""
    with atomic_file(path, "w", suffix=".tmp") as f:
        for line in lines:
            f.write(line + "\n")
