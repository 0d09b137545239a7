"""`cfgdp import` / `cfgdp export --format rosbag2`: real ROS 2 bags written with the rosbags
writer (both storage plugins), a LeRobot v3 layout written with pyarrow + PyAV, checked
against the known signals they were made from; the round trip episodes -> rosbag2 -> episodes;
and each bad input reported by name while the other inputs still import."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cfgdp_jax.config import get_config
from cfgdp_jax.data.importers.command import import_recordings
from cfgdp_jax.data.importers.mapping import MappingError, load_mapping, parse_mapping
from cfgdp_jax.data.mcap_io import read_episode, write_episode
from cfgdp_jax.data.synthetic import synthetic_episode
from cfgdp_jax.sim.spec import JOINT_NAMES

CFG = get_config("tiny")  # 64 x 64 images
H, W = CFG.sim.image_height, CFG.sim.image_width
PERIOD = 100_000_000  # 10 Hz control
T0 = 1_700_000_000_000_000_000  # a wall-clock epoch, like a real recording
ROBOT_JOINTS = [f"arm_{j}" for j in range(6)] + ["gripper"]  # the recording's names
CAM_HZ, JOINT_HZ, CMD_HZ = 30, 200, 10
DURATION_S = 2.5


def _ns(hz, n, offset_ns=0):
    return T0 + offset_ns + np.round(np.arange(n) * 1e9 / hz).astype(np.int64)


def _joint_value(t_ns, j):  # the known joint signal (rad), j = recording column
    t = (t_ns - T0) / 1e9
    return np.sin(2 * np.pi * 0.7 * t + j) + 0.1 * j


def _cam_value(i, cam):  # frame i of a camera is one flat colour (survives resizing, JPEG)
    return np.array([(7 * i + 20) % 230, 60 if cam == "head" else 180, (3 * i + 40) % 230],
                    dtype=np.uint8)


def _mapping(tmp: Path, fmt="rosbag2", **over) -> Path:
    raw = {"format": fmt, "control_hz": 10,
           "cameras": {"head": "/cam/head/image_raw", "wrist": "/cam/wrist/compressed"},
           "joints": {"state": "/joint_states", "action": "/cmd", "names": ROBOT_JOINTS},
           "split": {"val_fraction": 0.5, "seed": 0}}
    if fmt == "lerobot":
        raw["cameras"] = {"head": "observation.images.head", "wrist": "observation.images.wrist"}
        raw["joints"] = {"state": "observation.state", "action": "action", "names": ROBOT_JOINTS}
    raw.update(over)
    p = tmp / f"mapping_{fmt}.json"
    p.write_text(json.dumps(raw))
    return p


# ----------------------------------------------------------------------------------------------
# ROS 2 bags
# ----------------------------------------------------------------------------------------------


BAG_CAMERAS = {"head": ("raw", 96, 80), "wrist": ("jpeg", 48, 64)}  # camera: (kind, h, w)


def write_bag(path: Path, storage: str, *, encoding="rgb8", drop_topic=None, back_in_time=False,
              rename_joint=None, cmd_type="JointState", marks=(), joint_span_ms=None,
              joints=ROBOT_JOINTS, cameras=BAG_CAMERAS, duration_s=DURATION_S):
    """A bag of the known signals: the joint states of `joints` (plus a "torso" joint, in
    another order), a command for them, and per camera of `cameras` a raw (/cam/<c>/image_raw,
    `encoding`) or JPEG (/cam/<c>/compressed) stream at CAM_HZ."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Ty = ts.types
    Time, Header = Ty["builtin_interfaces/msg/Time"], Ty["std_msgs/msg/Header"]
    Image, Comp = Ty["sensor_msgs/msg/Image"], Ty["sensor_msgs/msg/CompressedImage"]
    JS = Ty["sensor_msgs/msg/JointState"]
    F64, Layout = Ty["std_msgs/msg/Float64MultiArray"], Ty["std_msgs/msg/MultiArrayLayout"]
    import cv2

    def hdr(ns):
        return Header(stamp=Time(sec=int(ns // 10**9), nanosec=int(ns % 10**9)), frame_id="")

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    # the recording lists one extra joint, in another order than the project's
    joints = list(joints)
    names = ["torso"] + joints[::-1]
    if rename_joint:
        names = [rename_joint[1] if n == rename_joint[0] else n for n in names]
    col = {n: (joints.index(n) if n in joints else 9) for n in names}
    msgs = []  # (log ns, topic, type, cdr bytes)
    n_cam = int(duration_s * CAM_HZ)
    for cam, (kind, h, w) in cameras.items():
        if kind == "raw":
            for i, ns in enumerate(_ns(CAM_HZ, n_cam, 3_000_000)):
                px = _cam_value(i, cam)
                if encoding == "mono8":
                    data, step = np.full((h, w), px[0], np.uint8), w
                else:
                    rgb = np.broadcast_to(px, (h, w, 3))
                    data, step = (rgb[..., ::-1] if encoding == "bgr8" else rgb), 3 * w
                m = Image(header=hdr(ns), height=h, width=w, encoding=encoding, is_bigendian=0,
                          step=step, data=np.ascontiguousarray(data).reshape(-1))
                msgs.append((ns + 1_000_000, f"/cam/{cam}/image_raw", Image.__msgtype__,
                             ts.serialize_cdr(m, Image.__msgtype__)))
        else:
            for i, ns in enumerate(_ns(CAM_HZ, n_cam, 11_000_000)):
                bgr = np.ascontiguousarray(np.broadcast_to(_cam_value(i, cam)[::-1], (h, w, 3)))
                ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
                m = Comp(header=hdr(ns), format="jpeg", data=buf.reshape(-1))
                msgs.append((ns + 2_000_000, f"/cam/{cam}/compressed", Comp.__msgtype__,
                             ts.serialize_cdr(m, Comp.__msgtype__)))
    jt = _ns(JOINT_HZ, int(duration_s * JOINT_HZ))
    if joint_span_ms is not None:  # joint states only in [lo, hi] ms: other topics outlast them
        jt = jt[(jt >= T0 + joint_span_ms[0] * 1_000_000) & (jt <= T0 + joint_span_ms[1] * 1_000_000)]
    stamps = jt.copy()
    if back_in_time:  # header stamps going back, received in order
        stamps[100], stamps[101] = stamps[101], stamps[100]
    for ns, st in zip(jt, stamps):
        pos = np.array([_joint_value(ns, col[n]) for n in names])
        m = JS(header=hdr(st), name=names, position=pos, velocity=np.cos(pos),
               effort=np.zeros(0))
        msgs.append((ns, "/joint_states", JS.__msgtype__, ts.serialize_cdr(m, JS.__msgtype__)))
    for ns in _ns(CMD_HZ, int(duration_s * CMD_HZ), 40_000_000):
        vals = np.array([_joint_value(ns, j) + 0.5 for j in range(len(joints))])
        if cmd_type == "JointState":
            m = JS(header=hdr(ns), name=list(joints), position=vals, velocity=np.zeros(0),
                   effort=np.zeros(0))
            typ = JS.__msgtype__
        else:
            m, typ = F64(layout=Layout(dim=[], data_offset=0), data=vals), F64.__msgtype__
        msgs.append((ns, "/cmd", typ, ts.serialize_cdr(m, typ)))
    Empty = Ty["std_msgs/msg/Empty"]
    for t in marks:  # episode starts, seconds from T0
        msgs.append((T0 + int(t * 1e9), "/episode_start", Empty.__msgtype__,
                     ts.serialize_cdr(Empty(structure_needs_at_least_one_member=0),
                                      Empty.__msgtype__)))
    msgs.sort(key=lambda x: x[0])
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for _, topic, typ, _ in msgs:
            if topic not in conns and topic != drop_topic:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
        for ns, topic, _, data in msgs:
            if topic != drop_topic:
                w.write(conns[topic], int(ns), data)
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    write_bag(root / "run_a", "mcap", encoding="rgb8")
    write_bag(root / "run_b", "sqlite3", encoding="bgr8", cmd_type="Float64MultiArray")
    write_bag(root / "run_c", "sqlite3", encoding="mono8")
    return root


@pytest.fixture(scope="module")
def imported_bags(bags, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("imp")
    out = tmp / "data"
    s = import_recordings(bags, load_mapping(_mapping(tmp)), out, CFG, log=lambda *a, **k: None)
    return out, s


def _check_against_signals(ep, head_gray=False, joint_span_ms=None):
    """Resampled rows against the known signals, by an independent numpy nearest search."""
    T = len(ep["timestep"])
    cam_h = _ns(CAM_HZ, int(DURATION_S * CAM_HZ), 3_000_000)
    cam_w = _ns(CAM_HZ, int(DURATION_S * CAM_HZ), 11_000_000)
    jt = _ns(JOINT_HZ, int(DURATION_S * JOINT_HZ))
    if joint_span_ms is not None:
        jt = jt[(jt >= T0 + joint_span_ms[0] * 1_000_000) & (jt <= T0 + joint_span_ms[1] * 1_000_000)]
    cmd = _ns(CMD_HZ, int(DURATION_S * CMD_HZ), 40_000_000)
    t0 = max(cam_h[0], cam_w[0], jt[0], cmd[0])
    t1 = min(cam_h[-1], cam_w[-1], jt[-1], cmd[-1])
    assert T == (t1 - t0) // PERIOD + 1
    grid = t0 + np.arange(T) * PERIOD
    assert ep["meta"]["resample"]["t0_ns"] == t0
    for k, t in enumerate(grid):
        j = int(np.argmin(np.abs(jt - t)))
        assert abs(jt[j] - t) <= PERIOD // 2
        want = np.array([_joint_value(jt[j], c) for c in range(7)])
        np.testing.assert_array_equal(ep["qpos"][k], want.astype(np.float32))  # a recorded value
        np.testing.assert_array_equal(ep["qvel"][k], np.cos(want).astype(np.float32))
        c = int(np.argmin(np.abs(cmd - t)))
        assert abs(cmd[c] - t) <= PERIOD // 2
        np.testing.assert_allclose(ep["action"][k], [_joint_value(cmd[c], q) + 0.5 for q in range(7)],
                                   rtol=0, atol=1e-6)
        for cam, times in (("head", cam_h), ("wrist", cam_w)):
            i = int(np.argmin(np.abs(times - t)))
            assert abs(times[i] - t) <= PERIOD // 2
            want_px = _cam_value(i, cam).astype(float)
            if cam == "head" and head_gray:
                want_px = np.full(3, want_px[0])
            # the episode file is JPEG (q90, 4:4:4) and the wrist camera was JPEG too
            assert np.abs(ep[cam][k].astype(float) - want_px).mean() < 4.0, (cam, k)


def test_rosbag2_import_both_storages_matches_signals(imported_bags):
    out, s = imported_bags
    assert s["failed"] == [] and len(s["written"]) == 3 and s["source"] == "rosbag2"
    assert s["num_train"] + s["num_val"] == 3 and s["mapping"]["joints"]["names"] == ROBOT_JOINTS
    for i, gray in ((0, False), (1, False), (2, True)):  # run_a mcap rgb8, run_b sqlite3 bgr8, run_c mono8
        ep = read_episode(out / f"episode_{i:04d}.mcap")
        assert ep["meta"]["source"] == "rosbag2"
        assert ep["meta"]["image_size_original"] == {"head": [96, 80], "wrist": [48, 64]}
        assert ep["head"].shape[1:3] == (H, W)
        _check_against_signals(ep, head_gray=gray)
        assert ep["meta"]["resample"]["max_offset_ms"]["/joint_states"] <= 2.5


def test_imported_directory_loads_and_trains_windows(imported_bags):
    from cfgdp_jax.data.dataset import load_dataset

    out, _ = imported_bags
    ds = load_dataset(out, verbose=False)
    assert ds.num_episodes == 3 and ds.image_shape == (H, W)
    assert sorted(set(ds.split)) == ["train", "val"]
    assert json.loads((out / "dataset.json").read_text())["status"] == "complete"


def test_segments(bags, tmp_path):
    from cfgdp_jax.data.importers.resample import windows

    from cfgdp_jax.data.importers.resample import OPEN_END as END, OPEN_START as START

    t = np.array([0, 10, 20, 100, 110, 300], dtype=np.int64)
    assert windows(t) == [(START, END)]
    assert windows(t, gap_ns=50) == [(START, 100), (100, 300), (300, END)]
    assert windows(t, marks=np.array([15, 500])) == [(15, END)]
    assert windows(t, gap_ns=50, marks=np.array([5])) == [(5, 100), (100, 300), (300, END)]
    assert windows(t, marks=np.array([500])) == []
    write_bag(tmp_path / "bags" / "takes", "mcap", marks=(0.0, 1.2))
    m = load_mapping(_mapping(tmp_path, segments={"topic": "/episode_start"}))
    s = import_recordings(tmp_path / "bags", m, tmp_path / "seg", CFG, log=lambda *a, **k: None)
    assert s["failed"] == [] and len(s["written"]) == 2  # an episode at each /episode_start
    a, b = (read_episode(tmp_path / "seg" / f"episode_{i:04d}.mcap") for i in (0, 1))
    assert (a["meta"]["import_key"], b["meta"]["import_key"]) == ("takes#0", "takes#1")
    # take 0: from the latest first sample (the /cmd at 40 ms) to the last before 1.2 s
    assert len(a["timestep"]) == 12 and a["meta"]["resample"]["t0_ns"] == T0 + 40_000_000
    assert b["meta"]["resample"]["t0_ns"] >= T0 + 1_200_000_000
    m2 = parse_mapping({**json.loads(_mapping(tmp_path).read_text()), "segments": {"gap_s": 0.2}})
    s = import_recordings(bags / "run_a", m2, tmp_path / "gap", CFG, log=lambda *a, **k: None)
    assert len(s["written"]) == 1  # the joint states never pause 0.2 s: one episode


def test_grid_edges_follow_the_rule_when_other_topics_outlast_the_joint_states(tmp_path):
    """docs/data.md: the grid t_k = t_0 + k * 100 ms runs from the latest first message of all
    mapped topics to the earliest last one; T = (t_last - t_0) // 100 ms + 1 rows.

    Topics (ms after T0): head camera 3 + i * 33.3 (i < 75: to 2469.7), wrist 11 + i * 33.3
    (to 2477.7), /cmd 40 + 100 k (k < 25: 25 control steps, to 2440).
    ends: joint states 0 .. 2440 ms (both cameras outlast them). t_0 = max(3, 11, 40, 0) = 40,
        t_last = min(2469.7, 2477.7, 2440, 2440) = 2440: T = (2440 - 40) // 100 + 1 = 25, one
        row per command. (Cut at the last joint state, the cameras' last frames would be 2436.3
        and 2411 ms and the grid would end at 2340 ms: 24 rows.)
    starts: joint states 50 .. 2495 ms (the cameras begin before them). t_0 = max(3, 11, 40,
        50) = 50, t_last = min(2469.7, 2477.7, 2440, 2495) = 2440: T = (2440 - 50) // 100 + 1
        = 24 rows from T0 + 50 ms. (Cut at the first joint state, the cameras' first frames
        would be 69.7 and 77.7 ms and the grid would start at 77.7 ms.)
    """
    write_bag(tmp_path / "bags" / "ends", "mcap", joint_span_ms=(0, 2440))
    write_bag(tmp_path / "bags" / "starts", "mcap", joint_span_ms=(50, 2495))
    s = import_recordings(tmp_path / "bags", load_mapping(_mapping(tmp_path)), tmp_path / "out",
                          CFG, log=lambda *a, **k: None)
    assert s["failed"] == [] and len(s["written"]) == 2
    ends, starts = (read_episode(tmp_path / "out" / f"episode_{i:04d}.mcap") for i in (0, 1))
    assert ends["meta"]["import_key"] == "ends" and len(ends["timestep"]) == 25
    assert ends["meta"]["resample"]["t0_ns"] == T0 + 40_000_000
    assert starts["meta"]["import_key"] == "starts" and len(starts["timestep"]) == 24
    assert starts["meta"]["resample"]["t0_ns"] == T0 + 50_000_000
    _check_against_signals(ends, joint_span_ms=(0, 2440))
    _check_against_signals(starts, joint_span_ms=(50, 2495))


def test_next_state(bags, tmp_path):
    m = load_mapping(_mapping(tmp_path, joints={"state": "/joint_states", "action": "next_state",
                                                "names": ROBOT_JOINTS}))
    s = import_recordings(bags / "run_a", m, tmp_path / "next", CFG, log=lambda *a, **k: None)
    assert s["failed"] == []
    ep = read_episode(tmp_path / "next" / "episode_0000.mcap")
    np.testing.assert_array_equal(ep["action"][:-1], ep["qpos"][1:])
    np.testing.assert_array_equal(ep["action"][-1], ep["qpos"][-1])


# ----------------------------------------------------------------------------------------------
# Round trip: episodes -> cfgdp export --format rosbag2 -> cfgdp import
# ----------------------------------------------------------------------------------------------


def test_roundtrip_export_import(tmp_path):
    from rosbags.highlevel import AnyReader

    from cfgdp_jax.data.export_rosbag2 import export_directory

    src = tmp_path / "demos"
    for i, (T, sp) in enumerate(((23, "train"), (31, "val"), (27, "train"))):
        write_episode(src / f"episode_{i:04d}.mcap", synthetic_episode(T, H, W, seed=100 + i, split=sp, pattern="square"))
    r = export_directory(src, tmp_path / "bags", log=lambda *a, **k: None)
    assert len(r["written"]) == 3 and r["failed"] == []
    with AnyReader([tmp_path / "bags" / "episode_0001"]) as rd:  # a plain rosbags reader
        topics = {c.topic: c.msgtype for c in rd.connections}
        assert topics == {"/camera/head/image": "sensor_msgs/msg/CompressedImage",
                          "/camera/wrist/image": "sensor_msgs/msg/CompressedImage",
                          "/joint_states": "sensor_msgs/msg/JointState",
                          "/action": "sensor_msgs/msg/JointState"}
        assert rd.message_count == 4 * 31
    assert (tmp_path / "bags" / "episode_0001" / "metadata.yaml").read_text().count("mcap") >= 1
    m = load_mapping(tmp_path / "bags" / "mapping.toml")
    s = import_recordings(tmp_path / "bags", m, tmp_path / "back", CFG, log=lambda *a, **k: None)
    assert s["failed"] == [] and len(s["written"]) == 3
    for i in range(3):
        a = read_episode(src / f"episode_{i:04d}.mcap")
        b = read_episode(tmp_path / "back" / f"episode_{i:04d}.mcap")
        for k in ("qpos", "qvel", "action", "timestep"):
            np.testing.assert_array_equal(a[k], b[k])
        for cam in ("head", "wrist"):  # JPEG once more
            assert np.abs(a[cam].astype(float) - b[cam]).mean() < 3.0
        assert (b["meta"]["seed"], b["meta"]["split"]) == (a["meta"]["seed"], a["meta"]["split"])
        assert b["meta"]["source"] == "rosbag2" and b["meta"]["origin"]["source"] == "synthetic"
    # exporting again keeps the bags as they are
    before = (tmp_path / "bags" / "episode_0000" / "metadata.yaml").stat().st_mtime_ns
    r = export_directory(src, tmp_path / "bags", log=lambda *a, **k: None)
    assert r["written"] == [] and len(r["skipped"]) == 3
    assert (tmp_path / "bags" / "episode_0000" / "metadata.yaml").stat().st_mtime_ns == before


# ----------------------------------------------------------------------------------------------
# LeRobot (v3 layout: several episodes per parquet / mp4 file)
# ----------------------------------------------------------------------------------------------

LR_FPS = 30
LR_LENGTHS = (75, 66)


def _write_mp4(path: Path, frames: list[np.ndarray]):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "faststart"}) as c:  # index first
        s = c.add_stream("libx264", rate=LR_FPS)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv444p"
        s.options = {"crf": "4"}
        for i, f in enumerate(frames):
            fr = av.VideoFrame.from_ndarray(f, format="rgb24")
            fr.pts = i
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


LR_CAMERAS = {"head": (96, 128), "wrist": (72, 96)}  # camera: (h, w)


def write_lerobot(root: Path, *, bad_shape=False, truncate_video=False, version="v3.0",
                  joints=ROBOT_JOINTS, cameras=LR_CAMERAS, lengths=None):
    """A LeRobot dataset of the known signals: observation.state / action of `joints` (plus a
    "torso" joint, in another order) and a video feature observation.images.<c> per camera."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    joints = list(joints)
    lengths = lengths or LR_LENGTHS
    names = ["torso"] + joints[::-1]
    col = [joints.index(n) if n in joints else 9 for n in names]
    rows, frames, ep_rows, start, t_start = [], {c: [] for c in cameras}, [], 0, 0.0
    for e, n in enumerate(lengths):
        for i in range(n):
            ns = T0 + int(round(i * 1e9 / LR_FPS))
            st = [float(np.float32(_joint_value(ns, c))) for c in col]
            rows.append({"observation.state": st[:-1] if bad_shape else st,
                         "action": [v + 0.5 for v in st], "timestamp": np.float32(i / LR_FPS),
                         "frame_index": i, "episode_index": e, "index": start + i, "task_index": 0})
            for cam, (h, w) in cameras.items():
                frames[cam].append(np.ascontiguousarray(np.broadcast_to(
                    _cam_value(start + i, cam), (h, w, 3))))
        ep_rows.append({"episode_index": e, "length": n, "data/chunk_index": 0, "data/file_index": 0,
                        "dataset_from_index": start, "dataset_to_index": start + n,
                        **{f"videos/observation.images.{cam}/{k}": v for cam in cameras
                           for k, v in (("chunk_index", 0), ("file_index", 0),
                                        ("from_timestamp", t_start),
                                        ("to_timestamp", t_start + n / LR_FPS))}})
        start += n
        t_start += n / LR_FPS
    feats = {"observation.state": {"dtype": "float32", "shape": [len(names)], "names": names},
             "action": {"dtype": "float32", "shape": [len(names)], "names": names},
             **{f"observation.images.{cam}": {"dtype": "video", "shape": [h, w, 3],
                                              "names": ["height", "width", "channels"]}
                for cam, (h, w) in cameras.items()},
             "timestamp": {"dtype": "float32", "shape": [1]}}
    if version == "v2.1":  # one parquet and one mp4 per episode, meta/episodes.jsonl
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text(json.dumps({
            "codebase_version": "v2.1", "fps": LR_FPS, "features": feats, "chunks_size": 1000,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}))
        (root / "meta" / "episodes.jsonl").write_text("".join(
            json.dumps({"episode_index": e, "length": n}) + "\n" for e, n in enumerate(lengths)))
        (root / "data" / "chunk-000").mkdir(parents=True)
        a = 0
        for e, n in enumerate(lengths):
            pq.write_table(pa.Table.from_pylist(rows[a:a + n]),
                           root / f"data/chunk-000/episode_{e:06d}.parquet")
            for cam in cameras:
                _write_mp4(root / f"videos/chunk-000/observation.images.{cam}/episode_{e:06d}.mp4",
                           frames[cam][a:a + n])
            a += n
        return root
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": LR_FPS, "features": feats,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "total_episodes": len(lengths), "total_frames": start}))
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "data/chunk-000/file-000.parquet")
    for cam in cameras:
        p = root / f"videos/observation.images.{cam}/chunk-000/file-000.mp4"
        _write_mp4(p, frames[cam])
        if truncate_video:
            data = p.read_bytes()
            p.write_bytes(data[: len(data) * 9 // 10])  # the second episode breaks off
    return root


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_lerobot_import_matches_signals(tmp_path, version):
    root = write_lerobot(tmp_path / "lr", version=version)
    m = load_mapping(_mapping(tmp_path, "lerobot"))
    s = import_recordings(root, m, tmp_path / "data", CFG, log=lambda *a, **k: None)
    assert s["failed"] == [] and len(s["written"]) == 2 and s["source"] == "lerobot"
    start = 0
    for e, n in enumerate(LR_LENGTHS):
        ep = read_episode(tmp_path / "data" / f"episode_{e:04d}.mcap")
        ft = np.round(np.arange(n) * 1e9 / LR_FPS).astype(np.int64)  # frame times
        T = len(ep["timestep"])
        assert T == ft[-1] // PERIOD + 1
        assert ep["meta"]["image_size_original"] == {"head": [96, 128], "wrist": [72, 96]}
        for k in range(T):
            i = int(np.argmin(np.abs(ft - k * PERIOD)))
            assert abs(ft[i] - k * PERIOD) <= PERIOD // 2
            want = np.array([_joint_value(T0 + ft[i], c) for c in range(7)], dtype=np.float32)
            np.testing.assert_array_equal(ep["qpos"][k], want)
            np.testing.assert_allclose(ep["action"][k], want + 0.5, atol=1e-6)
            for cam in ("head", "wrist"):
                assert np.abs(ep[cam][k].astype(float) - _cam_value(start + i, cam)).mean() < 4.0
        start += n


# ----------------------------------------------------------------------------------------------
# Bad inputs: one message naming the file / topic; the others still import; nothing overwritten
# ----------------------------------------------------------------------------------------------


def _bad_case(tmp_path, make_bad, mapping_path, fmt="rosbag2"):
    inp = tmp_path / "in"
    inp.mkdir()
    if fmt == "rosbag2":
        write_bag(inp / "good", "mcap")
    out = tmp_path / "out"
    logs = []
    make_bad(inp)
    s = import_recordings(inp, load_mapping(mapping_path), out, CFG,
                          log=lambda *a, **k: logs.append(" ".join(map(str, a))))
    return s, logs, out


@pytest.mark.parametrize("kind, kwargs, words", [
    ("missing topic", {"drop_topic": "/cam/wrist/compressed"}, ["no topic /cam/wrist/compressed"]),
    ("encoding", {"encoding": "yuv422"}, ["/cam/head/image_raw", "unknown image encoding 'yuv422'"]),
    ("time", {"back_in_time": True}, ["/joint_states", "not monotonic"]),
    ("joint", {"rename_joint": ("arm_3", "elbow_x")}, ["/joint_states", "no joint 'arm_3'"]),
])
def test_bad_bag_reported_others_import(tmp_path, kind, kwargs, words):
    s, logs, out = _bad_case(tmp_path, lambda inp: write_bag(inp / "zbad", "sqlite3", **kwargs),
                             _mapping(tmp_path))
    assert len(s["written"]) == 1 and len(s["failed"]) == 1, kind
    msg = s["failed"][0]["reason"]
    assert "zbad" in msg and all(w in msg for w in words), msg
    assert len(logs) == 1 and "zbad" in logs[0]
    assert sorted(p.name for p in out.glob("*.mcap")) == ["episode_0000.mcap"]
    assert not list(out.glob(".*"))  # no temp files left
    # a rerun keeps what was imported, byte for byte, and does not import it twice
    before = (out / "episode_0000.mcap").read_bytes()
    s2 = import_recordings(tmp_path / "in", load_mapping(_mapping(tmp_path)), out, CFG,
                           log=lambda *a, **k: None)
    assert s2["written"] == [] and s2["kept"] == ["good"] and len(s2["failed"]) == 1
    assert (out / "episode_0000.mcap").read_bytes() == before


@pytest.mark.parametrize("kind, kwargs, words", [
    ("parquet", {"bad_shape": True}, ["file-000.parquet", "observation.state", "does not match info.json"]),
    ("mp4", {"truncate_video": True}, ["file-000.mp4", "observation.images.head", "truncated"]),
])
def test_bad_lerobot_reported(tmp_path, kind, kwargs, words):
    root = write_lerobot(tmp_path / "lr", **kwargs)
    s = import_recordings(root, load_mapping(_mapping(tmp_path, "lerobot")), tmp_path / "out", CFG,
                          log=lambda *a, **k: None)
    assert s["failed"], kind
    for f in s["failed"]:
        assert all(w in f["reason"] for w in words), f["reason"]
    if kind == "mp4":  # the first episode lies in the readable half of the video
        assert len(s["written"]) == 1


def test_lerobot_joint_missing_from_info(tmp_path):
    root = write_lerobot(tmp_path / "lr")
    names = ROBOT_JOINTS[:-1] + ["claw"]
    m = load_mapping(_mapping(tmp_path, "lerobot", joints={"state": "observation.state",
                                                          "action": "action", "names": names}))
    s = import_recordings(root, m, tmp_path / "out", CFG, log=lambda *a, **k: None)
    assert len(s["failed"]) == 2 and s["written"] == []
    assert "info.json" in s["failed"][0]["reason"] and "no joint 'claw'" in s["failed"][0]["reason"]


def test_mapping_errors_name_the_key(tmp_path):
    good = json.loads(_mapping(tmp_path).read_text())
    for bad, word in ((dict(good, format="rosbag1"), "format"),
                      (dict(good, cameras={}), "cameras"),
                      (dict(good, cameras={"qpos": "/a"}), "reserved"),
                      (dict(good, cameras={"front": {"topic": "/a", "height": 0}}), "cameras.front.height"),
                      (dict(good, joints={**good["joints"], "names": ROBOT_JOINTS[:5] * 2}), "joints.names"),
                      (dict(good, joints={**good["joints"], "units": ["rad"]}), "joints.units"),
                      (dict(good, control_hz=0), "control_hz"),
                      (dict(good, colour="red"), "unknown key")):
        with pytest.raises(MappingError, match=word):
            parse_mapping(bad, where="robot.toml")
    (tmp_path / "m.toml").write_text("format = ")
    with pytest.raises(MappingError, match="m.toml: not valid TOML"):
        load_mapping(tmp_path / "m.toml")


def test_import_and_demos_never_mix(bags, imported_bags, tmp_path):
    from cfgdp_jax.config import ConfigError
    from cfgdp_jax.data.demos import check_compatible
    from cfgdp_jax.data.episode import EpisodeError

    demos = tmp_path / "demos"
    write_episode(demos / "episode_0000.mcap", synthetic_episode(12, H, W, seed=1, pattern="square"))
    before = (demos / "episode_0000.mcap").read_bytes()
    with pytest.raises(EpisodeError, match="not an episode imported from rosbag2"):
        import_recordings(bags, load_mapping(_mapping(tmp_path)), demos, CFG)
    assert sorted(p.name for p in demos.iterdir()) == ["episode_0000.mcap"]
    assert (demos / "episode_0000.mcap").read_bytes() == before
    out, _ = imported_bags  # `cfgdp demos` refuses a directory of imported episodes
    with pytest.raises(ConfigError, match="imported from rosbag2"):
        check_compatible(CFG, out)
    with pytest.raises(EpisodeError, match="source 'rosbag2'"):  # nor does lerobot go there
        import_recordings(tmp_path, load_mapping(_mapping(tmp_path, "lerobot")), out, CFG)


# ----------------------------------------------------------------------------------------------
# Round trip: episodes -> cfgdp export --format lerobot -> cfgdp import
# ----------------------------------------------------------------------------------------------


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean(np.square(a.astype(np.float64) - b.astype(np.float64)))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


@pytest.mark.slow
def test_roundtrip_export_lerobot_import(sim_small, tmp_path, monkeypatch, capsys):
    """Three rendered scripted episodes (conftest's sim_small, 32x40) -> `cfgdp export --format
    lerobot` -> `cfgdp import` with the mapping it wrote: the same rows, joint states and
    actions bit for bit, seeds and splits kept, images within H.264's loss."""
    import pyarrow.parquet as pq

    from cfgdp_jax import cli

    from cfgdp_jax.data.episode import ARRAY_FIELDS

    # episode 2 cut to 100 frames: its last timestamp, float32(9.9 s), is 9.8999996 s (below the
    # frame grid), which must not cost the imported episode its last row
    eps = [dict(ep) for ep in sim_small[2]]
    eps[2] = {**{k: v[:100] for k, v in eps[2].items() if k in ARRAY_FIELDS or k in ("head", "wrist")},
              "meta": {**eps[2]["meta"], "length": 100}}
    assert float(np.float32(9.9)) < 9.9
    src = tmp_path / "demos"
    for i, ep in enumerate(eps):
        write_episode(src / f"episode_{i:04d}.mcap",
                      {**ep, "meta": {**ep["meta"], "split": "val" if i == 1 else "train"}})
    out = tmp_path / "lerobot"
    monkeypatch.setattr(cli, "COMMANDS", {k: cli.COMMANDS[k] for k in ("export", "import")})
    assert cli.main(["export", "--format", "lerobot", "--data", str(src), "--out", str(out)]) == 0
    assert "3 episodes written as one LeRobot dataset" in capsys.readouterr().out
    info = json.loads((out / "meta" / "info.json").read_text())
    lengths = [len(ep["timestep"]) for ep in eps]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"]) == (3, sum(lengths))
    assert info["features"]["observation.state"]["names"] == list(JOINT_NAMES)
    assert info["features"]["observation.images.head"]["shape"] == [32, 40, 3]
    for p in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet", "mapping.toml",
              "videos/observation.images.head/chunk-000/file-000.mp4",
              "videos/observation.images.wrist/chunk-000/file-000.mp4"):
        assert (out / p).is_file(), p
    frames = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert frames.num_rows == sum(lengths) and frames.column("index").to_pylist() == list(range(sum(lengths)))
    stats = json.loads((out / "meta" / "stats.json").read_text())
    qpos = np.concatenate([ep["qpos"] for ep in eps])
    np.testing.assert_allclose(stats["observation.state"]["mean"], qpos.mean(0), rtol=1e-5, atol=1e-6)
    heads = np.concatenate([read_episode(src / f"episode_{i:04d}.mcap")["head"] for i in range(3)])
    head = stats["observation.images.head"]  # per channel in [0, 1], shape [3, 1, 1], frames counted
    np.testing.assert_allclose(head["mean"], heads.reshape(-1, 3).mean(0)[:, None, None] / 255, rtol=1e-9)
    np.testing.assert_allclose(head["std"], heads.reshape(-1, 3).std(0)[:, None, None] / 255, rtol=1e-6)
    np.testing.assert_allclose(head["max"], heads.reshape(-1, 3).max(0)[:, None, None] / 255)
    assert head["count"] == [sum(lengths)]
    assert pq.read_table(out / "meta" / "tasks.parquet").column("task_index").to_pylist() == [0]

    cfg = ["--config", "tiny", "image_height=32", "image_width=40", "crop_height=28", "crop_width=36"]
    back = tmp_path / "back"
    assert cli.main(["import", "--input", str(out), "--mapping", str(out / "mapping.toml"),
                     "--data", str(back), *cfg]) == 0
    for i in range(3):
        a = read_episode(src / f"episode_{i:04d}.mcap")
        b = read_episode(back / f"episode_{i:04d}.mcap")
        assert len(b["timestep"]) == len(a["timestep"]) == lengths[i]  # one row per frame
        np.testing.assert_array_equal(b["qpos"], a["qpos"])
        np.testing.assert_array_equal(b["action"], a["action"])
        assert (b["meta"]["seed"], b["meta"]["split"]) == (a["meta"]["seed"], a["meta"]["split"])
        assert b["meta"]["source"] == "lerobot" and b["meta"]["origin"]["source_file"] == f"episode_{i:04d}.mcap"
        for cam in ("head", "wrist"):  # H.264 (yuv444p, crf 18), then JPEG again into the episode file
            err, psnr = np.abs(a[cam].astype(float) - b[cam]).mean(), _psnr(a[cam], b[cam])
            assert err < 3.0 and psnr > 32.0, (cam, err, psnr)

    # an existing directory is refused; a failure part way leaves nothing at --out
    assert cli.main(["export", "--format", "lerobot", "--data", str(src), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    from cfgdp_jax.data import export_lerobot

    calls = []

    def broken(self, frames):
        calls.append(1)
        if len(calls) > 3:
            raise OSError("disk full")
        return real_add(self, frames)

    real_add = export_lerobot._Video.add
    monkeypatch.setattr(export_lerobot._Video, "add", broken)
    with pytest.raises(OSError, match="disk full"):
        export_lerobot.export_directory(src, tmp_path / "half")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["back", "demos", "lerobot"]
