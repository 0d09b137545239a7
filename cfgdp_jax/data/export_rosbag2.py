"""`cfgdp export --format rosbag2`: episode files (demos or rollouts) -> ROS 2 bags.

    cfgdp export --format rosbag2 --data data/screw --out /tmp/screw_bags [--episodes 0 1 2]
    cfgdp export --format rosbag2 --data runs/cfgdp-cpu-seed0/eval --out /tmp/rollout_bags

One bag per episode file (`<out>/<file stem>/`: metadata.yaml + an MCAP storage file), CDR
messages on the episode's topic names, stamped (header and receive time) t * 100 ms:
    /camera/head/image, /camera/wrist/image   sensor_msgs/msg/CompressedImage (the file's own
                                              JPEG / PNG bytes, not re-encoded)
    /joint_states                             sensor_msgs/msg/JointState (position, velocity)
    /action                                   sensor_msgs/msg/JointState (position: the targets)
The episode's metadata goes into the bag's custom_data as `cfgdp.episode` (JSON). `<out>/
mapping.toml` is the mapping that imports the bags back (`cfgdp import --input <out>
--mapping <out>/mapping.toml`). Bags are written into a hidden directory and renamed into
place when complete; an existing bag is never overwritten (it is skipped with a line saying so).
Readable by `rosbags` and by `ros2 bag info` / `ros2 bag play`.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.data import schemas
from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.data.features import RobotFeatures, simulator_features
from cfgdp_jax.data.importers.mapping import mapping_toml as _mapping_toml
from cfgdp_jax.data.importers.rosbag2 import CUSTOM_META_KEY
from cfgdp_jax.data.mcap_io import read_episode, read_metadata, step_ns

_log = logging.getLogger(__name__)

FORMATS = ("rosbag2",)
MAPPING_NAME = "mapping.toml"


def mapping_toml(features: RobotFeatures | None = None) -> str:
    """The mapping file that imports exported bags of `features` back (docs/data.md; None: the
    simulator's at 64 x 64)."""
    features = features or simulator_features(64, 64)
    return _mapping_toml("rosbag2", features, {c: schemas.camera_topic(c) for c in features.camera_names},
                         "/joint_states", "/action", "Written by `cfgdp export --format rosbag2`: imports "
                         "these bags back.", time="header")


def export_episode(src: str | Path, bag: str | Path, typestore=None) -> Path:
    """Write the episode file `src` as the rosbag2 directory `bag` (MCAP storage), atomically.
    Raises FileExistsError if `bag` exists, EpisodeError for an unreadable `src`."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = typestore or get_typestore(Stores.ROS2_HUMBLE)
    src, bag = Path(src), Path(bag)
    if bag.exists():
        raise FileExistsError(f"{bag}: exists; refusing to overwrite it")
    ep = read_episode(src, decode_images=False)
    fmt = read_metadata(src).get("cfgdp", {}).get("image_format", "jpeg")
    T = len(ep["timestep"])
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    JointState = ts.types["sensor_msgs/msg/JointState"]
    feats = ep["features"]
    cams = {c: schemas.camera_topic(c) for c in feats.camera_names}
    names, act_names = list(feats.joint_names), list(feats.action_names)
    empty = np.zeros(0, dtype=np.float64)
    with fileio.atomic_directory(bag) as tmp:
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            w.set_custom_data(CUSTOM_META_KEY, json.dumps(fileio.to_jsonable(ep["meta"])))
            conn = {topic: w.add_connection(topic, Compressed.__msgtype__, typestore=ts)
                    for topic in cams.values()}
            for topic in ("/joint_states", "/action"):
                conn[topic] = w.add_connection(topic, JointState.__msgtype__, typestore=ts)
            qpos = ep["qpos"].astype(np.float64)
            qvel = ep["qvel"].astype(np.float64)
            act = ep["action"].astype(np.float64)
            for t in range(T):
                ns = step_ns(t, feats.control_hz)
                stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
                for cam, topic in cams.items():
                    msg = Compressed(header=Header(stamp=stamp, frame_id=cam), format=fmt,
                                     data=np.frombuffer(ep[cam][t], dtype=np.uint8))
                    w.write(conn[topic], ns, ts.serialize_cdr(msg, Compressed.__msgtype__))
                js = JointState(header=Header(stamp=stamp, frame_id=""), name=names,
                                position=qpos[t], velocity=qvel[t], effort=empty)
                w.write(conn["/joint_states"], ns, ts.serialize_cdr(js, JointState.__msgtype__))
                cmd = JointState(header=Header(stamp=stamp, frame_id=""), name=act_names,
                                 position=act[t], velocity=empty, effort=empty)
                w.write(conn["/action"], ns, ts.serialize_cdr(cmd, JointState.__msgtype__))
    return bag


def export_files(data: Path, episodes: list[int] | None = None) -> list[Path]:
    """The files an export of `data` reads: its episode_*.mcap (demos, imports), else its
    rollout_*.mcap (an evaluation), sorted; `episodes`: only these indices into that list."""
    files = sorted(data.glob("episode_*.mcap")) or sorted(data.glob("rollout_*.mcap"))
    if not files:
        raise EpisodeError(f"{data}: no episode_*.mcap or rollout_*.mcap files to export")
    if episodes is not None:
        files = [files[i] for i in episodes if 0 <= i < len(files)]
    return files


def export_directory(data: str | Path, out: str | Path, episodes: list[int] | None = None,
                     log=_log.info) -> dict:
    """Export the episode files of `data` (episode_*.mcap, or rollout_*.mcap of an evaluation)
    into `out`; returns {"written", "skipped", "failed": [(file, reason)], "seconds"}."""
    from rosbags.typesys import Stores, get_typestore

    data, out = Path(data), Path(out)
    files = export_files(data, episodes)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    t0 = time.perf_counter()
    written, skipped, failed = [], [], []
    for f in files:
        bag = out / f.stem
        if bag.exists():
            skipped.append(str(bag))
            log(f"{bag}: exists; kept as it is")
            continue
        try:
            export_episode(f, bag, ts)
            written.append(str(bag))
        except EpisodeError as e:
            failed.append((str(f), str(e)))
            log(f"warning: not exported: {e}")
    mapping = out / MAPPING_NAME
    if not mapping.exists():
        fileio.write_text_atomic(mapping, mapping_toml(read_episode(files[0], decode_images=False)["features"]
                                                       if files else None))
    return {"written": written, "skipped": skipped, "failed": failed,
            "seconds": time.perf_counter() - t0}
