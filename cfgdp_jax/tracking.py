"""Experiment tracking of a run (`train.tracker=none|tensorboard|wandb`): the training's metrics,
its loss curve and the evaluations' summaries, beside metrics.jsonl and metrics.json, which stay
the records the code reads back.

    tracker = open_tracker(kind, run_dir, config_dict, resume=...)
    tracker.log_scalars(step, {"loss": 0.1, ...})      # numbers only; other values are skipped
    tracker.log_image(step, "loss_curve", png_bytes)   # PNG bytes or an HxWx3 uint8 array
    tracker.log_summary({"success_rate": 0.8}, "eval", step=...)
    tracker.close()

none: nothing is written. tensorboard: event files in RUN/tensorboard/ (the tensorboard
package's own writer and protos; a resumed run appends a new file to the same directory).
wandb: a run in RUN/wandb/ whose id is kept in RUN/wandb_id, so a resumed training and a later
evaluation continue the same run; offline unless WANDB_API_KEY is set (online) or WANDB_MODE
says otherwise. Both packages are the optional `tracking` extra and are imported only when
asked for.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import secrets
import struct
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.config import TRACKERS, ConfigError

_log = logging.getLogger(__name__)

TENSORBOARD_DIR = "tensorboard"  # RUN/tensorboard/: the event files
WANDB_ID_FILE = "wandb_id"  # RUN/wandb_id: the wandb run's id
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


class Tracker(Protocol):
    kind: str

    def log_scalars(self, step: int, scalars: Mapping[str, Any]) -> None: ...

    def log_image(self, step: int, tag: str, image: bytes | np.ndarray) -> None: ...

    def log_summary(self, summary: Mapping[str, Any], prefix: str, *, step: int | None = None) -> None: ...

    def close(self) -> None: ...


def require(kind: str) -> None:
    """ConfigError (naming train.tracker) if `kind` is unknown or its package is not installed;
    nothing is imported."""
    if kind not in TRACKERS:
        raise ConfigError(f"train.tracker={kind!r}: must be one of {', '.join(TRACKERS)}")
    pkg = _PACKAGES.get(kind)
    if pkg is not None and sys.modules.get(pkg) is None and importlib.util.find_spec(pkg) is None:
        raise ConfigError(f"train.tracker={kind}: needs `pip install -e .[tracking]`")


def open_tracker(kind: str, run_dir: str | os.PathLike, config_dict: Mapping[str, Any], *,
                 resume: bool, step: int | None = None) -> Tracker:
    """The tracker `kind` of the run in run_dir. config_dict: the run's config (to_dict; wandb
    records it, train.tracker_project names the wandb project). resume: go on with the run's
    wandb run (else a new one; TensorBoard always adds a file to the directory). step: the step
    a training starts or resumes from; TensorBoard then drops what an earlier, killed process
    logged after it, as the training drops those rows of metrics.jsonl."""
    require(kind)
    run_dir = Path(run_dir)
    if kind == "tensorboard":
        return TensorBoardTracker(run_dir / TENSORBOARD_DIR, restart_step=step)
    if kind == "wandb":
        project = str(config_dict.get("train", {}).get("tracker_project") or "cfgdp_jax")
        return WandbTracker(run_dir, project, config_dict, resume=resume)
    return NullTracker()


def log_run_summary(run_dir: str | os.PathLike, summary: Mapping[str, Any], prefix: str, *,
                    step: int | None = None) -> bool:
    """Log an evaluation's summary (metrics.summarize: each entry's numeric "value") under
    `prefix` to the tracker the run in run_dir was trained with (its config.json's train.tracker);
    False, logging nothing, when it had none. A tracker that cannot be opened (its package
    missing) is a warning: the evaluation's own files are written already."""
    path = Path(run_dir) / "config.json"
    try:
        cfg = json.loads(path.read_text())
        kind = cfg.get("train", {}).get("tracker", "none")
    except (OSError, json.JSONDecodeError, AttributeError):
        return False
    if kind == "none":
        return False
    try:
        tracker = open_tracker(kind, run_dir, cfg, resume=True)
    except ConfigError as e:
        _log.warning(f"{path}: summary not tracked ({e})")
        return False
    try:
        tracker.log_summary(summary, prefix, step=step)
    finally:
        tracker.close()
    return True


def summary_scalars(summary: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """{prefix/name: number} of a summary whose entries are numbers or dicts with a numeric
    "value" (metrics.summarize); entries without one (None, text) are left out."""
    out = {}
    for k, v in summary.items():
        if isinstance(v, Mapping):
            v = v.get("value")
        if _is_number(v):
            out[f"{prefix}/{k}" if prefix else str(k)] = float(v)
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _numbers(scalars: Mapping[str, Any]) -> dict[str, float]:
    return {str(k): float(v) for k, v in scalars.items() if _is_number(v)}


# ----------------------------------------------------------------------------------------------
# Trackers
# ----------------------------------------------------------------------------------------------


class NullTracker:
    """train.tracker=none: logs nothing."""

    kind = "none"

    def log_scalars(self, step, scalars) -> None:
        pass

    def log_image(self, step, tag, image) -> None:
        pass

    def log_summary(self, summary, prefix, *, step=None) -> None:
        pass

    def close(self) -> None:
        pass


class TensorBoardTracker:
    """Event files in `logdir` through tensorboard's EventFileWriter, flushed at every call (a
    killed run loses nothing it logged). restart_step: a SessionLog START just after it, which
    makes TensorBoard drop the events an earlier process logged beyond that step."""

    kind = "tensorboard"

    def __init__(self, logdir: Path, restart_step: int | None = None):
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary, self._session_log = event_pb2.Event, summary_pb2.Summary, event_pb2.SessionLog
        self.logdir = Path(logdir)
        self._writer = EventFileWriter(str(self.logdir))
        if restart_step is not None:
            self._add(restart_step + 1, session_log=self._session_log(status=self._session_log.START))

    def _add(self, step: int, **fields) -> None:
        self._writer.add_event(self._event(wall_time=time.time(), step=int(step), **fields))
        self._writer.flush()

    def log_scalars(self, step, scalars) -> None:
        values = [self._summary.Value(tag=k, simple_value=v) for k, v in _numbers(scalars).items()]
        if values:
            self._add(step, summary=self._summary(value=values))

    def log_image(self, step, tag, image) -> None:
        png = image if isinstance(image, (bytes, bytearray)) else encode_png(image)
        width, height, channels = png_size(png)
        img = self._summary.Image(height=height, width=width, colorspace=channels,
                                  encoded_image_string=bytes(png))
        self._add(step, summary=self._summary(value=[self._summary.Value(tag=tag, image=img)]))

    def log_summary(self, summary, prefix, *, step=None) -> None:
        self.log_scalars(step or 0, summary_scalars(summary, prefix))

    def close(self) -> None:
        self._writer.close()


def wandb_mode(environ: Mapping[str, str] = os.environ) -> str | None:
    """The wandb mode: None (wandb's own choice) when WANDB_MODE is set, "online" with a
    WANDB_API_KEY, else "offline" (RUN/wandb/ only; `wandb sync` uploads it later)."""
    if environ.get("WANDB_MODE"):
        return None
    return "online" if environ.get("WANDB_API_KEY") else "offline"


class WandbTracker:
    """One wandb run per run directory (its id in RUN/wandb_id), continued when resumed."""

    kind = "wandb"

    def __init__(self, run_dir: Path, project: str, config_dict: Mapping[str, Any], *, resume: bool):
        import wandb  # heavy (~2 s): only for runs that ask for it

        self._wandb = wandb
        id_path = run_dir / WANDB_ID_FILE
        run_id = id_path.read_text().strip() if resume and id_path.exists() else ""
        if not run_id:
            run_id = secrets.token_hex(4)
            run_dir.mkdir(parents=True, exist_ok=True)
            fileio.write_text_atomic(id_path, run_id + "\n")
        self.run = wandb.init(dir=str(run_dir), project=project, name=run_dir.name, id=run_id,
                              resume="allow", config=dict(config_dict), allow_val_change=True,
                              mode=wandb_mode())

    def log_scalars(self, step, scalars) -> None:
        values = _numbers(scalars)
        if values:
            self.run.log(values, step=int(step))

    def log_image(self, step, tag, image) -> None:
        array = decode_png(image) if isinstance(image, (bytes, bytearray)) else np.asarray(image)
        self.run.log({tag: self._wandb.Image(array)}, step=int(step))

    def log_summary(self, summary, prefix, *, step=None) -> None:
        self.run.summary.update(summary_scalars(summary, prefix))

    def close(self) -> None:
        self.run.finish()


# ----------------------------------------------------------------------------------------------
# PNG
# ----------------------------------------------------------------------------------------------


def png_size(png: bytes) -> tuple[int, int, int]:
    """(width, height, channels) from a PNG's header."""
    if png[:8] != b"\x89PNG\r\n\x1a\n" or png[12:16] != b"IHDR":
        raise ValueError("not a PNG image")
    width, height = struct.unpack(">II", png[16:24])
    channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}[png[25]]  # colour type -> channels (palette: RGB)
    return width, height, channels


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an HxWx3 uint8 RGB image."""
    import cv2

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image: need an HxWx3 uint8 array, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("image: PNG encoding failed")
    return buf.tobytes()


def decode_png(png: bytes) -> np.ndarray:
    """HxWx3 uint8 RGB of PNG bytes."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a PNG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
