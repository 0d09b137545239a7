"""Episodes on disk (MCAP), the Dataset and its cache, the demos command, dataset statistics.

Synthetic episodes (smooth images, smooth joint data) stand in for the simulator; the last tests
run the real simulator through `make_demos` when `cfgdp_jax.sim.scripted` exists.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cfgdp_jax import cli
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data import mcap_io
from cfgdp_jax.data import schemas as S
from cfgdp_jax.data.dataset import dataset_from_episodes, load_dataset
from cfgdp_jax.data.demos import (check_compatible, episode_path, episode_seeds, make_demos,
                                  split_assignment)
from cfgdp_jax.data.episode import ARRAY_FIELDS, EpisodeError
from cfgdp_jax.data.mcap_io import EpisodeExistsError, read_episode, read_metadata, write_episode
from cfgdp_jax.tasks.screw.stats import cycle_end_steps, cycle_end_summary
from cfgdp_jax.sim.spec import JOINT_NAMES

H, W = 24, 32
TOPICS = {"/camera/head/image": "foxglove.CompressedImage",
          "/camera/wrist/image": "foxglove.CompressedImage",
          "/joint_states": "foxglove.JointStates", "/action": "foxglove.JointStates",
          "/timestep": "cfgdp.Timestep", "/task": "cfgdp.TaskState"}


# ----------------------------------------------------------------------------------------------
# Synthetic episodes
# ----------------------------------------------------------------------------------------------


def smooth_images(rng, T, h, w):
    """uint8 [T, h, w, 3]: colour gradients with a moving blob (JPEG-friendly, like renders)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w, yy / h, 0.5 + 0.0 * xx], -1) * rng.uniform(100, 200, 3)
    t = np.arange(T, dtype=np.float32)[:, None, None]
    cx, cy = w / 2 + w / 4 * np.sin(0.1 * t), h / 2 + h / 4 * np.cos(0.13 * t)
    blob = 80 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (0.02 * h * w))
    return np.clip(base[None] + blob[..., None], 0, 255).astype(np.uint8)


def make_episode(T=30, h=H, w=W, seed=0, split="train", K=2, policy=False):
    """A synthetic episode satisfying data/episode.py; joint data are arbitrary float32."""
    rng = np.random.default_rng(seed)
    t = np.arange(T, dtype=np.float64)[:, None]
    q = np.sin(0.2 * t + rng.uniform(0, 3, 7)) * rng.uniform(0.1, 2.0, 7)
    q[0, 0] = np.float32(1e-30)  # tiny and large magnitudes round-trip exactly too
    q[1, 1] = 3.0e5
    qpos = q.astype(np.float32) + rng.normal(0, 1e-3, (T, 7)).astype(np.float32)
    cycles = np.minimum((np.arange(T) * (K + 1)) // T, K).astype(np.int32)
    ep = dict(
        head=smooth_images(rng, T, h, w), wrist=smooth_images(rng, T, h, w)[:, ::-1].copy(),
        qpos=qpos, qvel=np.gradient(qpos, axis=0).astype(np.float32),
        action=(qpos + rng.normal(0, 0.01, (T, 7))).astype(np.float32),
        timestep=np.arange(T, dtype=np.int32), cycles=cycles,
        bolt_angle=(cycles * np.pi / 3 + rng.uniform(0, 0.1, T)).astype(np.float32),
        grasped=(np.arange(T) > 3) & (np.arange(T) < T - 6), in_end_zone=np.arange(T) > T - 4,
        phase=np.minimum(np.arange(T) * 5 // T, 4).astype(np.int32),
        meta=dict(seed=int(seed), workpiece_pose=dict(x=0.01, y=-0.02, yaw=0.1),
                  required_cycles=K, length=T, success=bool(seed % 5 != 4), split=split,
                  source="scripted", speed_factor=1.05))
    if policy:
        ep["policy"] = {"lambda": rng.uniform(0, 1.1, T).astype(np.float32),
                        "latency_ms": rng.uniform(5, 50, T).astype(np.float32)}
    return ep


def fake_generate(sim_cfg, seeds, render=True, batch_size=None):
    """Stand-in for sim.scripted.generate_episodes: lengths vary with the seed."""
    return [make_episode(T=20 + s % 7, h=sim_cfg.image_height, w=sim_cfg.image_width,
                         seed=s, K=sim_cfg.cycles) for s in seeds]


def assert_same_joint_data(a, b):
    for k in ("qpos", "qvel", "action", "bolt_angle", "timestep", "cycles", "grasped",
              "in_end_zone", "phase"):
        assert a[k].dtype == ARRAY_FIELDS[k] and b[k].dtype == ARRAY_FIELDS[k], k
        assert np.array_equal(a[k], b[k]), k  # exact, bit for bit


def snapshot(directory):
    """{name: (bytes, mtime_ns)} of every file (hidden ones included) directly in directory."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns)
            for p in Path(directory).iterdir() if p.is_file()}


@pytest.fixture(scope="module")
def good_dir(tmp_path_factory):
    """Four written episodes (2 train, 2 val; JPEG); returns (dir, episodes)."""
    d = tmp_path_factory.mktemp("good")
    eps = [make_episode(T=20 + 3 * i, seed=i, split="val" if i % 2 else "train") for i in range(4)]
    for i, ep in enumerate(eps):
        write_episode(d / f"episode_{i:04d}.mcap", ep)
    return d, eps


# ----------------------------------------------------------------------------------------------
# Schemas and numbers
# ----------------------------------------------------------------------------------------------


def test_schemas_are_foxglove_verbatim_and_titled():
    shared = Path("/work/shared/foxglove")
    for name, fname in (("foxglove.CompressedImage", "CompressedImage.json"),
                        ("foxglove.JointStates", "JointStates.json")):
        if (shared / fname).exists():
            assert S.SCHEMAS[name] == (shared / fname).read_bytes()
    for name, data in S.SCHEMAS.items():
        schema = json.loads(data)
        assert schema["title"] == name and schema["type"] == "object"
    assert set(S.TOPICS.values()) | set(S.OPTIONAL_TOPICS.values()) == set(S.SCHEMAS)


def test_float32_json_round_trip_is_exact():
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**32, 200_000, dtype=np.uint64).astype(np.uint32)
    x = bits.view(np.float32)
    x = np.concatenate([x[np.isfinite(x)], np.float32([0.0, -0.0, 1e-45, 3.4028235e38, 0.1])])
    text = json.dumps(x.astype(np.float64).tolist())  # what the writer does
    back = np.asarray(json.loads(text), dtype=np.float64).astype(np.float32)
    assert np.array_equal(back.view(np.uint32), x.view(np.uint32))


# ----------------------------------------------------------------------------------------------
# MCAP round trip and layout
# ----------------------------------------------------------------------------------------------


def test_round_trip_jpeg_and_layout(good_dir):
    d, eps = good_dir
    path = d / "episode_0001.mcap"
    back = read_episode(path)
    assert_same_joint_data(back, eps[1])
    for cam in ("head", "wrist"):
        assert back[cam].shape == eps[1][cam].shape and back[cam].dtype == np.uint8
        err = np.abs(back[cam].astype(np.int16) - eps[1][cam].astype(np.int16))
        assert err.mean() < 2.0 and err.max() < 40, (cam, err.mean(), err.max())
    assert back["meta"] == eps[1]["meta"]

    # Plain mcap reader: topics, schema names / encodings, times, S_t, images, metadata.
    T = len(eps[1]["timestep"])
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert {c.topic: summary.schemas[c.schema_id].name
                for c in summary.channels.values()} == TOPICS
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert summary.chunk_indexes and all(c.compression == "zstd"
                                             for c in summary.chunk_indexes)
        counts, per_topic = [], {t: 0 for t in TOPICS}
        for schema, chan, msg in reader.iter_messages():
            assert msg.log_time == msg.publish_time and msg.log_time % 100_000_000 == 0
            m = json.loads(msg.data)
            t = msg.log_time // 100_000_000
            assert m["timestamp"] == {"sec": t // 10, "nsec": (t % 10) * 100_000_000}
            per_topic[chan.topic] += 1
            if chan.topic == "/timestep":
                counts.append(m["count"])
            if chan.topic == "/camera/wrist/image":
                assert m["frame_id"] == "wrist" and m["format"] == "jpeg"
                img = cv2.imdecode(np.frombuffer(base64.b64decode(m["data"]), np.uint8),
                                   cv2.IMREAD_COLOR)
                assert img.shape == (H, W, 3)
            if chan.topic == "/action":
                assert [j["name"] for j in m["joints"]] == list(JOINT_NAMES)
                assert all(set(j) == {"name", "position"} for j in m["joints"])
        assert counts == list(range(T)) and set(per_topic.values()) == {T}
        md = {m.name: m.metadata for m in reader.iter_metadata()}
    assert all(isinstance(v, str) for v in md["episode"].values())
    meta = {k: json.loads(v) for k, v in md["episode"].items()}
    assert meta["split"] == "val" and meta["success"] is True and meta["length"] == T
    assert json.loads(md["cfgdp"]["image_height"]) == H
    assert read_metadata(path)["episode"]["workpiece_pose"] == {"x": 0.01, "y": -0.02, "yaw": 0.1}


def test_round_trip_png_exact_and_policy_topic(tmp_path):
    ep = make_episode(T=12, seed=3, policy=True)
    p = write_episode(tmp_path / "episode_0000.mcap", ep, image_format="png")
    back = read_episode(p)
    assert_same_joint_data(back, ep)
    assert np.array_equal(back["head"], ep["head"]) and np.array_equal(back["wrist"], ep["wrist"])
    for k in ("lambda", "latency_ms"):
        assert np.array_equal(back["policy"][k], ep["policy"][k])
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names == {**TOPICS, "/policy": "cfgdp.PolicyInfo"}
    mask = os.umask(0)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask  # like open(), not mkstemp's 0o600
    lazy = read_episode(p, decode_images=False)
    assert len(lazy["head"]) == 12 and lazy["head"][0][:8] == b"\x89PNG\r\n\x1a\n"


def test_write_refuses_overwrite_and_bad_values(tmp_path):
    p = tmp_path / "episode_0000.mcap"
    write_episode(p, make_episode(T=8))
    before = snapshot(tmp_path)
    with pytest.raises(EpisodeExistsError, match="episode_0000.mcap"):
        write_episode(p, make_episode(T=9, seed=1))
    bad = make_episode(T=8)
    bad["qpos"][3, 2] = np.nan
    with pytest.raises(EpisodeError, match="qpos"):
        write_episode(tmp_path / "episode_0001.mcap", bad)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("overwrite", [False, True])
def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch, overwrite):
    p = tmp_path / "episode_0000.mcap"
    if overwrite:
        write_episode(p, make_episode(T=8))
    before = snapshot(tmp_path)
    real, calls = mcap_io.encode_image, []

    def failing(*a, **k):
        calls.append(1)
        if len(calls) > 7:
            raise RuntimeError("simulated crash while writing")
        return real(*a, **k)

    monkeypatch.setattr(mcap_io, "encode_image", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_episode(p, make_episode(T=10, seed=2), overwrite=overwrite)
    assert snapshot(tmp_path) == before  # no new file, no temp file, old file untouched
    assert p.exists() == overwrite


# ----------------------------------------------------------------------------------------------
# Bad files
# ----------------------------------------------------------------------------------------------


def rewrite(src, dst, drop_topic=None, mutate=None):
    """Copy an MCAP file message by message with the plain mcap library, dropping a topic or
    changing messages: mutate(topic, t, data) -> data or None (drop)."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages())
        metas = list(reader.iter_metadata())
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = {i: w.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        cid = {}
        for i, c in summary.channels.items():
            if c.topic != drop_topic:
                cid[i] = w.register_channel(c.topic, c.message_encoding, sid[c.schema_id])
        for m in metas:
            w.add_metadata(m.name, m.metadata)
        for _, c, m in msgs:
            if c.topic == drop_topic:
                continue
            data = m.data if mutate is None else mutate(c.topic, m.log_time // 100_000_000, m.data)
            if data is not None:
                w.add_message(cid[c.id], m.log_time, data, m.publish_time)
        w.finish()


def make_bad_files(d, good):
    raw = good.read_bytes()
    (d / "episode_0100.mcap").write_bytes(raw[: len(raw) // 2])  # truncated
    corrupt = bytearray(raw)
    for i in range(len(raw) // 3, len(raw) // 3 + 64):
        corrupt[i] ^= 0xA5
    (d / "episode_0101.mcap").write_bytes(bytes(corrupt))  # corrupt
    rewrite(good, d / "episode_0102.mcap", drop_topic="/task")
    rewrite(good, d / "episode_0103.mcap",
            mutate=lambda topic, t, data: b"{not json" if topic == "/action" and t == 3 else data)
    rewrite(good, d / "episode_0104.mcap",
            mutate=lambda topic, t, data: None if t == 5 else data)  # a gap at S_t = 5
    (d / "episode_0105.mcap").write_bytes(b"this is not an mcap file at all")
    return {"episode_0100.mcap": "truncated|corrupt|length", "episode_0101.mcap": "corrupt",
            "episode_0102.mcap": "missing topic /task",
            "episode_0103.mcap": r"topic /action: message 3 is not valid JSON",
            "episode_0104.mcap": r"topic /timestep: S_t must count",
            "episode_0105.mcap": "not a readable MCAP"}


def test_bad_files_give_clear_errors_and_others_still_load(good_dir, tmp_path, caplog):
    src, eps = good_dir
    for p in sorted(src.glob("episode_*.mcap")):
        (tmp_path / p.name).write_bytes(p.read_bytes())
    expected = make_bad_files(tmp_path, tmp_path / "episode_0002.mcap")
    for name, pattern in expected.items():
        with pytest.raises(EpisodeError, match=pattern) as ei:
            read_episode(tmp_path / name)
        assert str(ei.value).startswith(str(tmp_path / name))
    before = snapshot(tmp_path)
    caplog.clear()
    with caplog.at_level("WARNING", logger="cfgdp_jax"):
        ds = load_dataset(tmp_path, cache=False)
    err = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(err) == len(expected)  # one warning per bad file, naming it
    for name in expected:
        assert sum(name in line for line in err) == 1
    assert ds.num_episodes == 4 and len(ds.skipped) == len(expected)
    for e in range(4):
        assert_same_joint_data(ds.episode(e), eps[e])
    assert snapshot(tmp_path) == before  # nothing rewritten, no temp files
    with pytest.raises(EpisodeError, match="episode_0100.mcap"):
        load_dataset(tmp_path, cache=False, on_error="raise")


def test_every_truncation_point_is_a_clear_error(good_dir, tmp_path):
    raw = (good_dir[0] / "episode_0000.mcap").read_bytes()
    for cut in np.linspace(0, len(raw) - 1, 25).astype(int):
        p = tmp_path / f"episode_{cut:08d}.mcap"
        p.write_bytes(raw[:cut])
        with pytest.raises(EpisodeError, match=f"^{p}: "):
            read_episode(p)


def test_empty_or_hopeless_directory(tmp_path):
    with pytest.raises(EpisodeError, match=str(tmp_path)):
        load_dataset(tmp_path)
    (tmp_path / "episode_0000.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(EpisodeError, match="no loadable episodes"):
        load_dataset(tmp_path, verbose=False)
    with pytest.raises(EpisodeError, match="not a directory"):
        load_dataset(tmp_path / "nope")


# ----------------------------------------------------------------------------------------------
# Dataset and cache
# ----------------------------------------------------------------------------------------------


def test_dataset_from_episodes_concatenates():
    eps = [make_episode(T=5 + i, seed=i, split=("train", "val", "train")[i]) for i in range(3)]
    ds = dataset_from_episodes(eps)
    assert ds.episode_ends.dtype == np.int64 and ds.episode_ends.tolist() == [5, 11, 18]
    assert ds.num_frames == 18 and ds.head.shape == (18, H, W, 3) and ds.image_shape == (H, W)
    assert ds.train_episodes().tolist() == [0, 2] and ds.val_episodes().tolist() == [1]
    for e, ep in enumerate(eps):
        s = ds.episode_slice(e)
        for k in ARRAY_FIELDS:
            assert np.array_equal(getattr(ds, k)[s], ep[k]), k
        assert ds.timestep[s].tolist() == list(range(len(ep["timestep"])))
    sub = ds.select([2, 0])
    assert sub.episode_ends.tolist() == [7, 12] and sub.split.tolist() == ["train", "train"]
    assert np.array_equal(sub.qpos[:7], eps[2]["qpos"]) and sub.meta[0]["seed"] == 2
    bad = make_episode(T=5, h=H + 2)
    with pytest.raises(EpisodeError, match="episode 1"):
        dataset_from_episodes([eps[0], bad])
    bad = make_episode(T=5, split="test")
    with pytest.raises(EpisodeError, match="split"):
        dataset_from_episodes([bad])


def test_load_dataset_cache_used_rebuilt_and_split(good_dir, tmp_path, monkeypatch):
    src, eps = good_dir
    for p in sorted(src.glob("episode_*.mcap")):
        (tmp_path / p.name).write_bytes(p.read_bytes())
    ds = load_dataset(tmp_path)
    caches = list((tmp_path / ".cache").glob("dataset-*.npz"))
    assert len(caches) == 1
    with np.load(caches[0], allow_pickle=False) as z:  # no pickled objects in the cache
        assert {"head", "qpos", "episode_ends", "split", "json"} <= set(z.files)

    def no_reading(*a, **k):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(mcap_io, "read_episode", no_reading)
    cached = load_dataset(tmp_path)
    for k in list(ARRAY_FIELDS) + ["episode_ends", "split"]:
        assert np.array_equal(getattr(cached, k), getattr(ds, k)), k
        assert getattr(cached, k).dtype == getattr(ds, k).dtype, k
    assert cached.meta == ds.meta and cached.files == ds.files
    val = load_dataset(tmp_path, split="val")
    assert val.num_episodes == 2 and set(val.split) == {"val"}
    assert np.array_equal(val.qpos, np.concatenate([eps[1]["qpos"], eps[3]["qpos"]]))
    monkeypatch.undo()

    caches[0].write_bytes(b"corrupt cache")  # corrupt cache -> rebuilt
    again = load_dataset(tmp_path)
    assert np.array_equal(again.head, ds.head)
    with np.load(caches[0], allow_pickle=False) as z:
        assert z["qpos"].shape == ds.qpos.shape
    os.utime(tmp_path / "episode_0000.mcap", ns=(1, 1))  # stale cache -> new key, old removed
    load_dataset(tmp_path)
    new = list((tmp_path / ".cache").glob("dataset-*.npz"))
    assert len(new) == 1 and new[0] != caches[0]
    assert not [p for p in (tmp_path / ".cache").iterdir() if p.name.endswith(".tmp")]


def test_load_dataset_process_pool_matches_serial(tmp_path):
    for i in range(8):
        write_episode(tmp_path / f"episode_{i:04d}.mcap", make_episode(T=6, seed=i))
    serial = load_dataset(tmp_path, cache=False, workers=1)
    pooled = load_dataset(tmp_path, cache=False, workers=2)
    for k in list(ARRAY_FIELDS) + ["episode_ends"]:
        assert np.array_equal(getattr(serial, k), getattr(pooled, k)), k
    assert pooled.files == serial.files


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def test_cycle_end_steps_against_loop():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T, K = int(rng.integers(1, 40)), int(rng.integers(1, 4))
        c = np.cumsum(rng.random(T) < 0.15).astype(np.int32)
        ref = []
        for k in range(1, K + 1):
            hits = [t for t in range(T) if c[t] >= k]
            ref.append(hits[0] if hits else -1)
        assert cycle_end_steps(c, K).tolist() == ref
    s = cycle_end_summary([np.array([0, 1, 1, 2]), np.array([0, 0, 1, 1, 1, 2]),
                           np.array([0, 1, 1])], 2)
    assert s["per_cycle"]["1"] == {"n": 3, "mean": 4 / 3, "std": pytest.approx(np.std([1, 2, 1])),
                                   "min": 1, "max": 2}
    assert s["per_cycle"]["2"]["n"] == 2 and s["missing"]["2"] == 1
    assert s["gaps"]["1-2"] == 1 and s["overlap_fraction"]["1-2"] == 0.0
    assert s["overlap_coefficient"]["1-2"] == 0.0 and s["step_threshold_accuracy"]["1-2"] == 1.0


def test_decision_overlap_on_hand_made_cycle_ends():
    """The overlap of two decisions' S_t (where cycle 1 and cycle 2 end), by hand: disjoint
    ranges share nothing and a threshold on S_t tells them apart; the same sample is all
    overlap and S_t tells nothing; a partial overlap counts the shared mass."""
    from cfgdp_jax.tasks.stats import overlap_coefficient, step_threshold_accuracy

    assert overlap_coefficient([40, 45, 50], [70, 75]) == 0.0
    assert step_threshold_accuracy([40, 45, 50], [70, 75]) == 1.0
    assert overlap_coefficient([40, 45, 50], [50, 45, 40]) == pytest.approx(1.0)
    assert step_threshold_accuracy([40, 45, 50], [40, 45, 50]) == 0.5
    # a: 50 % at 10, 50 % at 20; b: 25 % at 20, 75 % at 30 -> shared min(0.5, 0.25) at 20
    assert overlap_coefficient([10, 20], [20, 30, 30, 30]) == pytest.approx(0.25)
    # the best threshold is 21..30: all of a below it, 3/4 of b from it on -> (1 + 0.75) / 2
    assert step_threshold_accuracy([10, 20], [20, 30, 30, 30]) == pytest.approx(0.875)
    # reversed order (the later decision earlier in S_t) is no cue for "before: a" -> 0.5 floor
    assert step_threshold_accuracy([70, 75], [40, 45]) == 0.5
    with pytest.raises(ValueError):
        overlap_coefficient([], [1])


def test_step_rule_ceiling_on_hand_made_decision_steps():
    """The best "release once S_t >= theta" rule, by hand: disjoint release ranges -> 1; a
    brute force over every integer theta agrees on a random sample; an episode whose K-th
    decision comes before another's (K-1)-th caps the rule."""
    from cfgdp_jax.tasks.stats import step_rule_ceiling

    # K = 2: decisions at the grasp, cycle 1, cycle 2
    assert step_rule_ceiling([[30, 50, 80], [32, 52, 84]]) == 1.0
    # episode 2's cycle-1 end (90) is after episode 1's cycle-2 end (80): one of the two fails
    assert step_rule_ceiling([[30, 50, 80], [30, 90, 120]]) == 0.5
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(5, 60, size=(300, 4)), axis=1)
    brute = max(np.mean((t[:, -2] < th) & (th <= t[:, -1])) for th in range(0, int(t.max()) + 2))
    assert step_rule_ceiling(t) == pytest.approx(brute)
    assert 0.0 < brute < 1.0
    with pytest.raises(ValueError, match="decision steps"):
        step_rule_ceiling([30, 50])


def test_step_imitation_success_on_hand_made_decision_steps():
    """The demos' imitator at the look-alike states: disjoint ranges -> 1; decisions of one
    S_t distribution -> the memoryless optimum K^K / (K+1)^(K+1); a loop over episodes with
    the kernel written out agrees; overlapping ranges put it below the best threshold."""
    from cfgdp_jax.tasks.stats import step_imitation_success, step_rule_ceiling

    rng = np.random.default_rng(1)
    apart = np.arange(3)[None, :] * 1000 + rng.integers(0, 20, size=(50, 3))
    assert step_imitation_success(apart) == pytest.approx(1.0, abs=1e-12)
    for K in (1, 2, 4):
        same = np.repeat(rng.integers(0, 40, size=(60, 1)), K + 1, axis=1)  # every decision at one S_t
        assert step_imitation_success(same) == pytest.approx(K**K / (K + 1) ** (K + 1), rel=1e-12)
    t = np.cumsum(rng.integers(5, 40, size=(12, 3)), axis=1).astype(float)
    h, total = 4.0, 0.0
    for n in range(len(t)):
        others = [m for m in range(len(t)) if m != n]
        p = 1.0
        for k in range(3):
            release = sum(np.exp(-0.5 * ((t[n, k] - t[m, 2]) / h) ** 2) for m in others)
            every = sum(np.exp(-0.5 * ((t[n, k] - t[m, j]) / h) ** 2) for m in others for j in range(3))
            p *= release / every if k == 2 else 1.0 - release / every
        total += p
    assert step_imitation_success(t, bandwidth=h) == pytest.approx(total / len(t), rel=1e-10)
    wide = np.cumsum(rng.integers(5, 60, size=(300, 3)), axis=1)
    assert 0.0 < step_imitation_success(wide) < step_rule_ceiling(wide) < 1.0
    with pytest.raises(ValueError, match="reached"):
        step_imitation_success([[30, -1, 80], [30, 50, 80]])
    with pytest.raises(ValueError, match="bandwidth"):
        step_imitation_success(apart, bandwidth=0.0)


def test_replan_imitation_success_by_hand_and_against_a_simulation():
    """The imitator that re-decides at every replan while it waits: a two-demo case worked out
    by hand (1/2; 1/4 when the timeout cuts the slow path), disjoint timings -> 1, and the exact
    dynamic programme against a Monte Carlo of the process it defines."""
    from cfgdp_jax.tasks.stats import replan_imitation_success as replan

    # K = 1, replan every step. Demo A waits [0, 2), strokes, waits [4, 5), releases; demo B
    # waits [0, 5), strokes, waits [7, 8). From t = 0 with count 0: at t = 1 copy A (stroke,
    # count 1 at t = 4, where A's release and B's stroke are under way: 1/2) or B (wait; at
    # t = 4 A's release, a failure at count 0, or B's stroke, then only B's release: 1/2).
    two = np.array([[[0, 2], [4, 5]], [[0, 5], [7, 8]]])
    assert replan(two, 1, 100, starts=[0], leave_one_out=False) == pytest.approx([0.5], abs=1e-12)
    assert replan(two, 1, 6, starts=[0], leave_one_out=False) == pytest.approx([0.25], abs=1e-12)
    rng = np.random.default_rng(3)
    apart = np.array([[[k * 100 + j, k * 100 + j + 20] for k in range(3)] for j in range(5)])
    assert replan(apart, 8, 400) == pytest.approx(np.ones(5), abs=1e-12)

    # random overlapping waits: the exact value against trajectories of the process
    n, K, ta, max_steps = 6, 2, 3, 120
    w = []
    for _ in range(n):
        t, row = int(rng.integers(0, 5)), []
        for _k in range(K + 1):
            length = int(rng.integers(1, 25))
            row.append([t, t + length])
            t += length + int(rng.integers(5, 12))
        w.append(row)
    w = np.array(w)
    exact = replan(w, ta, max_steps)
    assert 0.0 < exact.mean() < 1.0
    a, b = w[..., 0], w[..., 1]

    def simulate(e):
        t, c = int(a[e, 0]), 0
        while t < max_steps and c <= K:
            under = [(m, k) for m in range(n) for k in range(K + 1) if m != e and a[m, k] <= t < b[m, k]]
            if not under:
                gap = {(m, k): max(a[m, k] - t, t - b[m, k] + 1) for m in range(n) for k in range(K + 1) if m != e}
                under = [mk for mk, g in gap.items() if g == min(gap.values())]
            m, k = under[rng.integers(len(under))]
            if b[m, k] - t > ta:
                t += ta
            elif k < K:
                t, c = int(a[m, k + 1]), c + 1
            else:
                return float(c == K)
        return 0.0

    for e in range(n):
        sims = np.array([simulate(e) for _ in range(3000)])
        assert abs(sims.mean() - exact[e]) < 4 * max(sims.std(), 0.01) / np.sqrt(len(sims)) + 1e-3
    with pytest.raises(ValueError, match="after the one before"):
        replan([[[0, 5], [3, 8]], [[0, 2], [4, 6]]], 1, 50)
    with pytest.raises(ValueError, match=r"\[N, K \+ 1, 2\]"):
        replan([[0, 5]], 1, 50)


# ----------------------------------------------------------------------------------------------
# The demos command (with a stand-in simulator)
# ----------------------------------------------------------------------------------------------


def tiny_cfg(**over):
    base = {"data.num_episodes": 5, "data.batch_envs": 2, "sim.image_height": 64,
            "sim.image_width": 60}
    return get_config("cpu", {**base, **over})


def test_split_assignment_is_fixed_and_80_20():
    a = split_assignment(200, 0.2, 0)
    assert (a == "val").sum() == 40 and np.array_equal(a, split_assignment(200, 0.2, 0))
    assert not np.array_equal(a, split_assignment(200, 0.2, 1))


def test_make_demos_writes_resumes_and_redoes_corrupt(tmp_path):
    cfg = tiny_cfg()
    d = tmp_path / "screw"
    s = make_demos(cfg, d, generate=fake_generate, progress=False, log=lambda m: None)
    split = split_assignment(5, 0.2, 0)
    assert s["status"] == "complete" and s["generated"] == 5 and s["num_val"] == 1
    assert s["split"]["val"] == np.flatnonzero(split == "val").tolist()
    assert s["success_rate"] == 0.8 and s["failed_episodes"] == [4]  # fake seed 4 fails
    on_disk = json.loads((d / "dataset.json").read_text())
    assert on_disk["num_episodes"] == 5 and on_disk["config"]["sim"]["image_height"] == 64
    assert set(on_disk["cycle_end_steps"]["per_cycle"]) == {"1", "2"}
    for i in range(5):
        ep = read_episode(episode_path(d, i))
        assert ep["meta"]["split"] == split[i] and ep["meta"]["seed"] == episode_seeds(cfg)[i]
        assert ep["head"].shape[1:] == (64, 60, 3) and ep["meta"]["source"] == "scripted"
    ds = load_dataset(d)
    assert ds.num_episodes == 5 and ds.val_episodes().tolist() == s["split"]["val"]
    assert ds.success.tolist() == [True, True, True, True, False]

    before = snapshot(d)
    s2 = make_demos(cfg, d, generate=fake_generate, progress=False, log=lambda m: None)
    assert s2["generated"] == 0 and s2["reused"] == 5
    after = snapshot(d)
    assert {k: v for k, v in after.items() if k.startswith("episode_")} == \
        {k: v for k, v in before.items() if k.startswith("episode_")}

    raw = episode_path(d, 2).read_bytes()
    episode_path(d, 2).write_bytes(raw[: len(raw) // 3])  # corrupt one: only it is redone
    msgs = []
    s3 = make_demos(cfg, d, generate=fake_generate, progress=False, log=msgs.append)
    assert s3["generated"] == 1 and any("episode_0002.mcap" in m for m in msgs)
    assert episode_path(d, 2).read_bytes() == raw  # deterministic regeneration
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp")]


def test_make_demos_refuses_other_settings(tmp_path, monkeypatch, capsys):
    d = tmp_path / "screw"
    make_demos(tiny_cfg(), d, generate=fake_generate, progress=False, log=lambda m: None)
    before = snapshot(d)
    with pytest.raises(ConfigError, match="sim.image_height=64 there, 72 now"):
        make_demos(tiny_cfg(**{"sim.image_height": 72}), d, generate=fake_generate,
                   progress=False)
    with pytest.raises(ConfigError, match="sim.cycles"):
        check_compatible(tiny_cfg(**{"sim.cycles": 3}), d)
    # Via the CLI: exit code 2 and one line naming the field; nothing overwritten. (Only the
    # demos subcommand is registered here, so the test does not depend on the other commands.)
    monkeypatch.setattr(cli, "COMMANDS", {"demos": cli.COMMANDS["demos"]})
    capsys.readouterr()
    assert cli.main(["demos", "--data", str(d), "sim.image_width=72", "data.num_episodes=5",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sim.image_width=60 there, 72 now" in err[0]
    (d / "dataset.json").unlink()  # without the summary, the files' metadata still tell
    before.pop("dataset.json")
    with pytest.raises(ConfigError, match="sim.image_height"):
        check_compatible(tiny_cfg(**{"sim.image_height": 72}), d)
    assert snapshot(d) == before


def test_make_demos_force_regenerates_with_new_settings(tmp_path):
    d = tmp_path / "screw"
    make_demos(tiny_cfg(), d, generate=fake_generate, progress=False, log=lambda m: None)
    cfg = tiny_cfg(**{"data.num_episodes": 3, "sim.cycles": 3})
    with pytest.raises(ConfigError, match="data.num_episodes=5 there, 3 now"):
        make_demos(cfg, d, generate=fake_generate, progress=False)
    s = make_demos(cfg, d, force=True, generate=fake_generate, progress=False,
                   log=lambda m: None)
    assert s["generated"] == 3 and sorted(p.name for p in d.glob("episode_*.mcap")) == \
        [f"episode_{i:04d}.mcap" for i in range(3)]
    assert load_dataset(d).meta[0]["required_cycles"] == 3
    check_compatible(cfg, d)  # the summary now describes the new settings


# ----------------------------------------------------------------------------------------------
# End to end with the real simulator (the session fixture of tests/conftest.py)
# ----------------------------------------------------------------------------------------------


def jpeg_reference(rgb, quality=90):
    """What a JPEG round trip of RGB frames [T, H, W, 3] should give (OpenCV, 4:4:4)."""
    out = []
    for im in rgb:
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(im[..., ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
        out.append(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return np.stack(out)


@pytest.mark.slow
def test_demos_end_to_end_with_simulator(tmp_path, sim_small):
    """Two real episodes through make_demos (the simulator's rollout and render stages, at the
    session fixture's batch width so nothing recompiles), read back; they must equal the
    fixture's episodes of the same seeds (joint data exactly, images up to JPEG)."""
    import dataclasses

    cfg = get_config("cpu", {"data.num_episodes": 2, "data.batch_envs": sim_small["batch"]})
    cfg = dataclasses.replace(cfg, sim=sim_small["cfg2"])  # 32x40 images (below the crop size)
    assert episode_seeds(cfg).tolist() == [0, 1]  # = conftest SEEDS2[:2]
    d = tmp_path / "screw"
    s = make_demos(cfg, d, progress=False, log=lambda m: None)
    assert s["num_episodes"] == 2 and s["status"] == "complete"
    assert s["timing"]["simulate_s"] > 0 and s["timing"]["render_s"] > 0
    ds = load_dataset(d)
    assert ds.num_episodes == 2
    assert ds.head.shape[1:] == (cfg.sim.image_height, cfg.sim.image_width, 3)
    for e in range(2):
        ep, ref = ds.episode(e), sim_small[2][e]
        assert_same_joint_data(ep, ref)
        for cam in ("head", "wrist"):
            assert np.array_equal(ep[cam], jpeg_reference(ref[cam]))
            assert np.abs(ep[cam].astype(np.int16) - ref[cam]).mean() < 5.0
        assert ep["meta"]["required_cycles"] == 2 and ep["meta"]["source"] == "scripted"
        assert ep["meta"]["seed"] == e and ep["meta"]["success"] == ref["meta"]["success"]
        assert ep["meta"]["workpiece_pose"] == ref["meta"]["workpiece_pose"]
    assert s["success_rate"] == ds.success.mean()
    for i in range(2):  # the plain mcap reader sees the contract's topics and schema names
        with open(episode_path(d, i), "rb") as f:
            summary = make_reader(f, validate_crcs=True).get_summary()
        assert {c.topic: summary.schemas[c.schema_id].name
                for c in summary.channels.values()} == TOPICS
        assert set(summary.statistics.channel_message_counts.values()) == \
            {int(ds.episode_lengths[i])}
    assert s["cycle_end_steps"] == cycle_end_summary([r["cycles"] for r in sim_small[2][:2]], 2)
