"""One episode <-> one MCAP file (the layout is described in docs/data.md).

    write_episode("data/screw/episode_0000.mcap", ep)          # atomic; refuses to overwrite
    ep = read_episode("data/screw/episode_0000.mcap")          # validated episode dict

Messages are JSON (message encoding `json`) with JSON-Schema schemas (`jsonschema`), in zstd
chunks. Frame t is logged at log time = publish time = t * 100_000_000 ns (10 Hz simulated
time), on the topics of `schemas.TOPICS` (+ `/policy` for rollouts). Joint values are written
as the float64 value of each float32 (`float(np.float32(x))`, whose repr parses back to the same
float32), so joint data round-trip exactly. Images are JPEG (lossy) or PNG (exact), encoded
with OpenCV from RGB. The episode's `meta` goes into a metadata record named `episode` whose
values are JSON-encoded strings; a record named `cfgdp` holds the file format version, the
joint names, the image size and format.

Errors: anything wrong with a file (truncated, corrupt, not MCAP, missing topic, wrong schema,
bad JSON, a gap in S_t, ...) raises EpisodeError whose message starts with the file's path
and names the topic.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cfgdp_jax import fileio
from cfgdp_jax.data import schemas
from cfgdp_jax.fileio import to_jsonable
from cfgdp_jax import tasks
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.episode import POLICY_FIELDS, EpisodeError, meta_fields, task_of, validate_episode
from cfgdp_jax.data.features import RobotFeatures, simulator_features

FORMAT_VERSION = 1
NS_PER_STEP = 100_000_000  # 10 Hz control: log time of frame t is t * NS_PER_STEP
_NS_PER_SEC = 1_000_000_000
LIBRARY = "cfgdp_jax"


class EpisodeExistsError(EpisodeError, FileExistsError):
    """write_episode would overwrite an existing file (pass overwrite=True to allow it)."""


def step_ns(t: int, control_hz: float = 10.0) -> int:
    """Log time (ns) of frame t at `control_hz` (10 Hz: t * NS_PER_STEP exactly)."""
    if control_hz == 10.0:
        return t * NS_PER_STEP
    return int(round(t * 1e9 / control_hz))


def _stamp(t: int, control_hz: float = 10.0) -> dict:
    ns = step_ns(t, control_hz)
    return {"sec": ns // _NS_PER_SEC, "nsec": ns % _NS_PER_SEC}




def encode_image(rgb: np.ndarray, image_format: str = "jpeg", jpeg_quality: int = 90) -> bytes:
    """uint8 RGB [H, W, 3] -> JPEG or PNG bytes (OpenCV, which expects BGR)."""
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    if image_format == "jpeg":
        # 4:4:4 (no chroma subsampling): at 64x64 the default 4:2:0 blurs thin coloured parts
        # (handle, end-zone edge); measured on the renders at q90: mean error 4.6 -> 3.2 grey
        # levels for +30 % bytes.
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality),
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
    elif image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise EpisodeError(f"image_format={image_format!r}: must be 'jpeg' or 'png'")
    if not ok:
        raise EpisodeError(f"OpenCV could not encode a {rgb.shape} image as {image_format}")
    return buf.tobytes()


def decode_image(data: bytes) -> np.ndarray | None:
    """JPEG / PNG bytes -> uint8 RGB [H, W, 3], or None if OpenCV cannot decode them."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def write_episode(path: str | os.PathLike, ep: dict, image_format: str = "jpeg",
                  jpeg_quality: int = 90, *, overwrite: bool = False) -> Path:
    """Write episode dict `ep` (data/episode.py) to the MCAP file `path`, atomically.

    The file is built as a hidden temp file in the same directory and moved into place only
    when complete, so a crash or an exception never leaves a partial `path` nor a temp file.
    Raises EpisodeExistsError if `path` exists and not `overwrite`; EpisodeError for an episode
    that breaks the contract (non-finite joint values included). Returns `path`.
    """
    path = Path(path)
    if image_format not in ("jpeg", "png"):
        raise EpisodeError(f"{path}: image_format={image_format!r}: must be 'jpeg' or 'png'")
    if not 1 <= int(jpeg_quality) <= 100:
        raise EpisodeError(f"{path}: jpeg_quality={jpeg_quality}: must be in [1, 100]")
    if path.exists() and not overwrite:
        raise EpisodeExistsError(f"{path}: exists; refusing to overwrite it")
    ep = validate_episode(ep, where=str(path))
    task = task_of(ep)
    floats = [f.name for f in task.trace_fields if np.dtype(f.dtype).kind == "f"]
    for k in ("qpos", "qvel", "action", *floats):
        if not np.all(np.isfinite(ep[k])):
            raise EpisodeError(f"{path}: field {k} has non-finite values")
    for name, fields in (("policy", POLICY_FIELDS), ("scene", task.scene_names)):
        for k in fields if ep.get(name) is not None else ():
            if not np.all(np.isfinite(ep[name][k])):
                raise EpisodeError(f"{path}: field {name}.{k} has non-finite values")
    try:  # overwrite=False never clobbers another writer's file, even one that appears meanwhile
        with fileio.atomic_file(path, suffix=".tmp", overwrite=overwrite, fsync=True) as f:
            _write_stream(f, ep, image_format, jpeg_quality, task)
    except FileExistsError:
        raise EpisodeExistsError(f"{path}: exists; refusing to overwrite it") from None
    return path


def _write_stream(f, ep: dict, image_format: str, jpeg_quality: int, task) -> None:
    T = len(ep["timestep"])
    feats: RobotFeatures = ep["features"]
    hz = feats.control_hz
    cams = {c: schemas.camera_topic(c) for c in feats.camera_names}
    H, W = ep[feats.camera_names[0]].shape[1:3]
    w = Writer(f, compression=CompressionType.ZSTD)
    w.start(profile="", library=LIBRARY)
    schema_ids = {}
    policy = ep.get("policy")
    topics = {**{t: schemas.CAMERA_SCHEMA for t in cams.values()}, **schemas.task_topics(task)}
    topics.update({t: n for t, n in schemas.OPTIONAL_TOPICS.items() if ep.get(schemas.OPTIONAL_FIELDS[t]) is not None})
    all_schemas = schemas.task_schemas(task)
    for name in sorted(set(topics.values())):
        schema_ids[name] = w.register_schema(name=name, encoding=schemas.SCHEMA_ENCODING,
                                             data=all_schemas[name])
    chan = {topic: w.register_channel(topic=topic, message_encoding=schemas.MESSAGE_ENCODING,
                                      schema_id=schema_ids[name])
            for topic, name in topics.items()}
    # Metadata first: a truncated file then still says how long it should be.
    meta = to_jsonable(ep["meta"])
    meta = {**meta, "length": T}
    w.add_metadata("episode", {k: json.dumps(v) for k, v in meta.items()})
    w.add_metadata("cfgdp", {
        "format_version": json.dumps(FORMAT_VERSION),
        "joint_names": json.dumps(list(feats.joint_names)),
        **{k: json.dumps(v) for k, v in task.file_metadata.items()},
        "image_height": json.dumps(int(H)),
        "image_width": json.dumps(int(W)),
        "image_format": json.dumps(image_format),
        "features": json.dumps(feats.to_json()),
    })
    # float32 -> exact float64 -> Python float; repr of it parses back to the same float32.
    qpos = ep["qpos"].astype(np.float64).tolist()
    qvel = ep["qvel"].astype(np.float64).tolist()
    act = ep["action"].astype(np.float64).tolist()
    trace = {f.name: f.json_value(ep[f.name]) for f in task.trace_fields}
    if policy is not None:
        lam = policy["lambda"].astype(np.float64).tolist()
        lat = policy["latency_ms"].astype(np.float64).tolist()
    scene = ep.get("scene")
    if scene is not None:
        scene = {k: scene[k].astype(np.float64).tolist() for k in task.scene_names}

    def put(topic: str, t: int, msg: dict) -> None:
        ns = step_ns(t, hz)
        w.add_message(channel_id=chan[topic], log_time=ns, publish_time=ns, sequence=t,
                      data=json.dumps(msg, allow_nan=False, separators=(",", ":")).encode())

    for t in range(T):
        stamp = _stamp(t, hz)
        for cam, topic in cams.items():
            data = encode_image(ep[cam][t], image_format, jpeg_quality)
            put(topic, t, {"timestamp": stamp, "frame_id": cam, "format": image_format,
                           "data": base64.b64encode(data).decode("ascii")})
        put("/joint_states", t, {"timestamp": stamp, "joints": [
            {"name": n, "position": qpos[t][j], "velocity": qvel[t][j]}
            for j, n in enumerate(feats.joint_names)]})
        put("/action", t, {"timestamp": stamp, "joints": [
            {"name": n, "position": act[t][j]} for j, n in enumerate(feats.action_names)]})
        put("/timestep", t, {"timestamp": stamp, "count": t})
        put("/task", t, {"timestamp": stamp, **{k: v[t] for k, v in trace.items()}})
        if policy is not None:
            put("/policy", t, {"timestamp": stamp, "lambda": lam[t], "latency_ms": lat[t]})
        if scene is not None:
            put("/scene", t, {"timestamp": stamp, **{k: v[t] for k, v in scene.items()}})
    w.finish()


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def read_metadata(path: str | os.PathLike) -> dict[str, dict]:
    """All metadata records of `path`, {record name: {key: JSON-decoded value}} (cheap: no
    messages are read)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            records = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    except EpisodeError:
        raise
    except Exception as e:
        raise EpisodeError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
    out = {}
    for name, kv in records:
        try:
            out[name] = {k: json.loads(v) for k, v in kv.items()}
        except json.JSONDecodeError as e:
            raise EpisodeError(f"{path}: metadata record {name!r} holds bad JSON ({e})") from None
    return out


def read_episode(path: str | os.PathLike, decode_images: bool = True) -> dict:
    """Read and validate the MCAP episode `path` -> episode dict (data/episode.py).

    With decode_images=False, `head` and `wrist` are lists of the encoded JPEG/PNG bytes (one per
    frame) instead of arrays, and images are not checked. Rollout files also give `policy` (and `scene` when
    written with it).
    Raises EpisodeError (message starting with the path, naming the topic) on any defect.
    """
    path = Path(path)
    raw: dict[str, list[tuple[int, bytes]]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            metas = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
            feats = _file_features(path, dict(metas).get("cfgdp"))
            task = _file_task(path, dict(metas).get("episode"))
            cams = {c: schemas.camera_topic(c) for c in feats.camera_names}
            required = {**{t: schemas.CAMERA_SCHEMA for t in cams.values()}, **schemas.task_topics(task)}
            wanted = {**required, **schemas.OPTIONAL_TOPICS}
            # File order (the writer's order; log times are checked below): the log-time
            # merge of the mcap reader costs ~40% of the read time.
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                if topic not in wanted:
                    continue
                if topic not in raw:
                    name = schema.name if schema is not None else None
                    if name != wanted[topic]:
                        raise EpisodeError(f"{path}: topic {topic} has schema {name!r}, "
                                           f"expected {wanted[topic]!r}")
                    if channel.message_encoding != schemas.MESSAGE_ENCODING:
                        raise EpisodeError(f"{path}: topic {topic} has message encoding "
                                           f"{channel.message_encoding!r}, expected 'json'")
                    raw[topic] = []
                raw[topic].append((message.log_time, message.data))
    except EpisodeError:
        raise
    except FileNotFoundError:
        raise EpisodeError(f"{path}: no such file") from None
    except Exception as e:  # mcap raises many types for truncated / corrupt files
        raise EpisodeError(f"{path}: not a readable MCAP file, truncated or corrupt "
                           f"({type(e).__name__}: {e})") from None

    meta_rec = dict(metas).get("episode")
    if meta_rec is None:
        raise EpisodeError(f"{path}: no metadata record 'episode'")
    try:
        meta = {k: json.loads(v) for k, v in meta_rec.items()}
    except json.JSONDecodeError as e:
        raise EpisodeError(f"{path}: metadata record 'episode' holds bad JSON ({e})") from None
    missing = [k for k in meta_fields(task) if k not in meta]
    if missing:
        raise EpisodeError(f"{path}: metadata record 'episode' lacks {', '.join(missing)}")
    for topic in required:
        if topic not in raw:
            raise EpisodeError(f"{path}: missing topic {topic}")

    def parse(topic: str) -> list[dict]:
        out = []
        for i, (_, data) in enumerate(raw[topic]):
            try:
                msg = json.loads(data)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise EpisodeError(f"{path}: topic {topic}: message {i} is not valid JSON "
                                   f"({e})") from None
            if not isinstance(msg, dict):
                raise EpisodeError(f"{path}: topic {topic}: message {i} is not a JSON object")
            out.append(msg)
        return out

    def field(topic: str, msgs: list[dict], key: str) -> list:
        try:
            return [m[key] for m in msgs]
        except KeyError:
            raise EpisodeError(f"{path}: topic {topic}: a message lacks field {key!r}") from None

    # S_t: 0, 1, 2, ... without gaps, logged at t * 100 ms.
    ts_msgs = parse("/timestep")
    counts = np.asarray(field("/timestep", ts_msgs, "count"))
    T = len(counts)
    if T == 0 or counts.dtype.kind not in "iu" or not np.array_equal(counts, np.arange(T)):
        bad = next((i for i in range(T) if counts.dtype.kind not in "iu" or counts[i] != i), T)
        raise EpisodeError(f"{path}: topic /timestep: S_t must count 0, 1, 2, ... without gaps "
                           f"(message {bad} has count {counts[bad] if bad < T else None})")
    if int(meta["length"]) != T:
        raise EpisodeError(f"{path}: metadata says length {meta['length']} but topic /timestep "
                           f"has {T} messages (truncated file?)")
    expect_ns = np.array([step_ns(t, feats.control_hz) for t in range(T)], dtype=np.int64)
    present = [t for t in wanted if t in raw]
    for topic in present:
        times = np.array([lt for lt, _ in raw[topic]], dtype=np.int64)
        if len(times) != T:
            raise EpisodeError(f"{path}: topic {topic} has {len(times)} messages, "
                               f"expected {T} (one per S_t)")
        if not np.array_equal(times, expect_ns):
            raise EpisodeError(f"{path}: topic {topic}: log times are not t / {feats.control_hz:g} s")

    ep: dict[str, Any] = {"timestep": np.arange(T, dtype=np.int32)}

    def joints(topic: str, keys: tuple[str, ...], names: tuple[str, ...]) -> dict[str, np.ndarray]:
        msgs = parse(topic)
        out = {k: np.empty((T, len(names)), dtype=np.float64) for k in keys}
        for i, m in enumerate(msgs):
            js = m.get("joints")
            if not isinstance(js, list) or [j.get("name") for j in js] != list(names):
                raise EpisodeError(f"{path}: topic {topic}: message {i} must list the joints "
                                   f"{', '.join(names)} in order")
            for k in keys:
                try:
                    out[k][i] = [j[k] for j in js]
                except (KeyError, TypeError, ValueError):
                    raise EpisodeError(f"{path}: topic {topic}: message {i} lacks a numeric "
                                       f"joint {k}") from None
        return {k: v.astype(np.float32) for k, v in out.items()}

    js = joints("/joint_states", ("position", "velocity"), feats.joint_names)
    ep["qpos"], ep["qvel"] = js["position"], js["velocity"]
    ep["action"] = joints("/action", ("position",), feats.action_names)["position"]

    task_msgs = parse("/task")
    try:
        for f in task.trace_fields:
            col = field("/task", task_msgs, f.name)
            ep[f.name] = (np.asarray(col, dtype=np.float64).astype(f.dtype) if np.dtype(f.dtype).kind == "f"
                          else np.asarray(col, dtype=f.dtype))
    except (TypeError, ValueError) as e:
        raise EpisodeError(f"{path}: topic /task: a field has the wrong type ({e})") from None

    for cam, topic in cams.items():
        msgs = parse(topic)
        blobs = []
        for i, m in enumerate(msgs):
            if m.get("frame_id") != cam or m.get("format") not in ("jpeg", "png"):
                raise EpisodeError(f"{path}: topic {topic}: message {i} needs frame_id {cam!r} "
                                   f"and format 'jpeg' or 'png'")
            try:
                blobs.append(base64.b64decode(m["data"], validate=True))
            except (KeyError, TypeError, ValueError):
                raise EpisodeError(f"{path}: topic {topic}: message {i} has no base64 "
                                   f"image data") from None
        if not decode_images:
            ep[cam] = blobs
            continue
        frames = []
        for i, b in enumerate(blobs):
            img = decode_image(b)
            if img is None:
                raise EpisodeError(f"{path}: topic {topic}: message {i}: OpenCV cannot decode "
                                   f"the image")
            if frames and img.shape != frames[0].shape:
                raise EpisodeError(f"{path}: topic {topic}: message {i} is {img.shape[:2]}, "
                                   f"earlier ones {frames[0].shape[:2]}")
            frames.append(img)
        ep[cam] = np.stack(frames)

    for topic, fields in (("/policy", POLICY_FIELDS), ("/scene", task.scene_names)):
        if topic not in raw:
            continue
        msgs = parse(topic)
        try:
            ep[schemas.OPTIONAL_FIELDS[topic]] = {k: np.asarray(field(topic, msgs, k), dtype=np.float64
                                                          ).astype(np.float32) for k in fields}
        except (TypeError, ValueError) as e:
            raise EpisodeError(f"{path}: topic {topic}: a field has the wrong type ({e})") from None
    ep["meta"] = meta
    if not decode_images:
        ep["features"] = feats
        return ep
    if "features" in (dict(metas).get("cfgdp") or {}):
        ep["features"] = feats
    return validate_episode(ep, where=str(path))


def _file_task(path: Path, record: dict | None):
    """The task of a file's episode (its meta's "task"; a file from before tasks: tasks.DEFAULT)."""
    try:
        name = json.loads((record or {}).get("task", json.dumps(tasks.DEFAULT)))
        return tasks.get(name)
    except (json.JSONDecodeError, TypeError) as e:
        raise EpisodeError(f"{path}: metadata record 'episode' holds a bad task ({e})") from None
    except ConfigError as e:
        raise EpisodeError(f"{path}: metadata record 'episode': {e}") from None


def _file_features(path: Path, record: dict | None) -> RobotFeatures:
    """The features of a file's `cfgdp` record; a file from before them: the simulator's (the
    image sizes, checked later, from the record or 1 x 1 until the images are decoded)."""
    record = record or {}
    if "features" not in record:
        h = int(json.loads(record.get("image_height", "1")))
        w = int(json.loads(record.get("image_width", "1")))
        return simulator_features(h, w)
    try:
        d = json.loads(record["features"])
    except json.JSONDecodeError as e:
        raise EpisodeError(f"{path}: metadata record 'cfgdp' holds bad JSON in features ({e})") from None
    return RobotFeatures.from_json(d, where=f"{path}: metadata record 'cfgdp' features")


__all__ = ["write_episode", "read_episode", "read_metadata", "encode_image", "decode_image",
           "EpisodeExistsError", "FORMAT_VERSION", "NS_PER_STEP", "step_ns"]
