"""The robot-side client package (clients/python, cfgdp_client) and the server's safety limits:
the two copies of the wire format write the same bytes, the image preprocessing equals the
import's, act_async overlaps the next chunk's sampling with the current chunk's execution, the
chunk runner gives every step its own action, and the server clamps actions, refuses a first
action that jumps, closes an idle session and reports all of it in `info`."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

import cfgdp_client
from cfgdp_client import ChunkRunner, PolicyClient, ServerError, preprocess_image
from cfgdp_client import images as client_images
from cfgdp_client import protocol as CP
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.importers.resample import resize as import_resize
from cfgdp_jax.policies import api
from cfgdp_jax.policies.normalizer import action_range
from cfgdp_jax.serving import protocol as SP
from cfgdp_jax.serving.server import BackgroundServer, warm_up
from cfgdp_jax.serving.session import Limits, Session, run_info
from cfgdp_jax.sim.spec import JOINT_NAMES
from cfgdp_jax.training.train import check_run_settings, data_control_hz
from test_evaluation import dataset, tiny_run  # noqa: F401  (fixtures: shared compiles)


@pytest.fixture(scope="module")
def run(tiny_run):
    r = api.load_run(tiny_run)
    warm_up(r)  # compiled before it is served, as `cfgdp serve` does: a client's timeout is for replies
    return r


def frame(run, t, seed=0, qpos=None):
    rng = np.random.default_rng(seed + t)
    H, W = run.normalizer.image_height, run.normalizer.image_width
    q = np.zeros(7, np.float32) if qpos is None else np.asarray(qpos, np.float32)
    return {"head": rng.integers(0, 256, (H, W, 3), np.uint8), "wrist": rng.integers(0, 256, (H, W, 3), np.uint8),
            "qpos": q, "timestep": t}


# -- the wire format: one spec, two copies -------------------------------------------------------


def test_both_packers_write_the_same_bytes_and_read_each_other():
    rng = np.random.default_rng(0)
    msgs = [{"type": "info", "id": 1}, {"type": "reset", "seed": 7, "allow_jump": True, "id": "a"},
            {"type": "act", "obs": {"head": rng.integers(0, 256, (4, 5, 3), np.uint8),
                                    "wrist": rng.integers(0, 256, (4, 5, 3), np.uint8),
                                    "qpos": rng.normal(size=7).astype(np.float32), "timestep": np.int64(3)}},
            {"type": "act", "actions": rng.normal(size=(8, 7)).astype(">f4"), "lambda": None, "clamped": 2,
             "latency_ms": 1.5, "nested": [{"x": np.float64(2.5)}, np.zeros((0, 7), np.float16)]},
            {"type": "error", "error": "first_action_jump", "message": "joint elbow by 0.4"}]
    for dt in CP.ARRAY_DTYPES:
        msgs.append({"a": np.arange(6).astype(dt).reshape(2, 3)})
    assert CP.ARRAY_DTYPES == SP.ARRAY_DTYPES and CP.PROTOCOL == SP.PROTOCOL and CP.REQUESTS == SP.REQUESTS
    assert (CP.TOKEN_ENV, CP.DEFAULT_PORT, CP.DEFAULT_MAX_MESSAGE_BYTES, CP.MAX_NDIM) == \
        (SP.TOKEN_ENV, SP.DEFAULT_PORT, SP.DEFAULT_MAX_MESSAGE_BYTES, SP.MAX_NDIM)
    for m in msgs:
        b = SP.pack(m)
        assert CP.pack(m) == b
        x, y = SP.unpack(b), CP.unpack(b)
        assert SP.pack(x) == CP.pack(y) == b  # decoded alike: packing the decoded value again gives the bytes
    bad = SP.pack({"a": np.zeros(3, np.float32)})[:-1]
    for P in (SP, CP):
        with pytest.raises(P.ProtocolError, match="msgpack"):
            P.unpack(bad)


def test_client_package_is_python38_clean_and_imports_only_its_dependencies():
    import ast
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(cfgdp_client.__file__).parent
    for f in root.glob("*.py"):
        tree = ast.parse(f.read_text(), feature_version=(3, 8))  # no match, no 3.9+ syntax
        assert "from __future__ import annotations" in f.read_text(), f
        for n in ast.walk(tree):
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in n.names] if isinstance(n, ast.Import) else [n.module or ""]
                for m in mods:
                    assert m.split(".")[0] not in ("cfgdp_jax", "jax", "mujoco"), (f, m)
    code = ("import sys\nfor m in ('jax', 'jaxlib', 'mujoco', 'cfgdp_jax', 'cv2'): sys.modules[m] = None\n"
            "import cfgdp_client\nprint('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


# -- images ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("hw,size", [((480, 640), (32, 40)), ((128, 160), (64, 80)), ((240, 320), (96, 96)),
                                     ((20, 30), (32, 40)), ((32, 40), (32, 40)), ((100, 30), (32, 40))])
def test_preprocess_image_equals_the_import_resize(hw, size):
    info = {"image_height": size[0], "image_width": size[1],
            "image_preprocessing": {"size": list(size), "resize": "area_or_linear"}}
    for seed in range(3 if hw[0] * hw[1] <= 128 * 160 else 1):  # the numpy fallback is slow on big images
        img = np.random.default_rng(seed).integers(0, 256, (*hw, 3), np.uint8)
        ref = import_resize(img, *size)
        np.testing.assert_array_equal(preprocess_image(img, info, use_cv2=True), ref)  # bit-equal with OpenCV
        ours = preprocess_image(img, info, use_cv2=False)  # numpy only
        assert ours.shape == ref.shape and ours.dtype == np.uint8
        assert np.abs(ours.astype(int) - ref).max() <= 1
        if hw == (2 * size[0], 2 * size[1]):  # 2x2 averages (OpenCV rounds their halves up too): exact
            np.testing.assert_array_equal(ours, ref)
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(np.zeros((*hw, 3), np.float32), info)
    with pytest.raises(ValueError, match="resize"):
        preprocess_image(img, {**info, "image_preprocessing": {"resize": "letterbox"}})


def test_area_weights_average_each_source_interval():
    w = client_images._area_weights(5, 2)  # 2.5 source pixels per output pixel
    np.testing.assert_allclose(w.sum(1), 1.0)
    np.testing.assert_allclose(w[0], [0.4, 0.4, 0.2, 0, 0])


# -- the chunk runner: which action each step gets -----------------------------------------------


class FakeClient:
    """act_async replies a chunk whose action i is S_t(request) + i (all joints) after `delay`
    more act/observe calls (a round trip of `delay` control steps)."""

    def __init__(self, n, delay):
        self.n, self.delay, self.sent, self.calls = n, delay, [], 0

    def act_async(self, obs):
        self.sent.append(("act", obs["timestep"]))
        return FakePending(self, obs["timestep"])

    def observe_async(self, obs):
        self.sent.append(("observe", obs["timestep"]))
        self.calls += 1


class FakePending:
    def __init__(self, c, t):
        self.c, self.timestep, self.ready_at = c, t, c.calls + c.delay

    def done(self):
        return self.c.calls >= self.ready_at

    def result(self):
        return np.repeat(np.arange(self.timestep, self.timestep + self.c.n, dtype=np.float32)[:, None], 7, 1)


@pytest.mark.parametrize("prefetch,delay", [(0, 0), (2, 1), (2, 2), (3, 5), (1, 9)])
def test_chunk_runner_gives_each_step_the_action_for_its_timestep(prefetch, delay):
    c = FakeClient(n=4, delay=delay)
    r = ChunkRunner(c, prefetch=prefetch)
    got = [r.step({"timestep": t})[0] for t in range(40)]
    assert got == list(range(40))  # action i of a chunk asked at S_t is the action for S_t + i
    assert [t for _, t in c.sent] == list(range(40))  # every frame reaches the server once, in order
    if prefetch == 0:  # synchronous: one act call per chunk, at its first step
        assert [t for k, t in c.sent if k == "act"] == list(range(0, 40, 4))
    elif delay < prefetch:
        assert r.stalls == 1  # only the very first chunk is waited for
    if delay >= 4 + prefetch:
        assert r.skipped > 0  # replies later than their chunk: asked again


# -- act_async against a slow policy ---------------------------------------------------------------


def test_act_async_samples_the_next_chunk_while_the_robot_executes(run, monkeypatch):
    T_a = int(run.policy.action_horizon)
    events, lock = [], threading.Lock()

    def log(e):
        with lock:
            events.append(e)

    def slow_act(self, observation):  # a policy call of 0.2 s that holds the robot still
        self.observe(observation)
        log("policy_start")
        time.sleep(0.2)
        log("policy_end")
        self.info = {"latency_ms": 200.0, "lambda": None}
        return np.zeros((T_a, 7), np.float32)

    monkeypatch.setattr(api.PolicyRunner, "act", slow_act)
    overlap = {}
    with BackgroundServer(run, log=lambda s: None) as srv, PolicyClient(srv.url) as c:
        for prefetch in (0, 2):
            c.reset(0, allow_jump=True)
            r = ChunkRunner(c, prefetch=prefetch)
            events.clear()
            for t in range(3 * T_a):
                log("step")
                r.step(frame(run, t))
                time.sleep(0.01)  # the motion of one step
            # robot steps that began while the server was sampling
            inside, n = False, 0
            for e in events:
                inside = True if e == "policy_start" else False if e == "policy_end" else inside
                n += e == "step" and inside
            overlap[prefetch] = (n, r.requests)
    assert overlap[0][0] == 0  # synchronous: the robot waits out every call
    n, requests = overlap[2]
    assert requests >= 3 and n >= requests - 1  # async: every prefetched call overlaps the robot's steps


# -- safety on the server --------------------------------------------------------------------------


def fake_policy(monkeypatch, make):
    """PolicyRunner.act returns make(obs, T_a) (a policy output the test chooses)."""

    def act(self, observation):
        self.observe(observation)
        self.info = {"latency_ms": 0.1, "lambda": None}
        return np.asarray(make(observation, self.run.policy.action_horizon), np.float32)

    monkeypatch.setattr(api.PolicyRunner, "act", act)


def test_out_of_range_and_too_fast_actions_come_back_clamped(run, monkeypatch):
    lo, hi = action_range(run.normalizer)
    sc = run.cfg.serve
    wild = lambda o, n: np.tile(np.where(np.arange(7) % 2, hi + 10.0, lo - 10.0), (n, 1))  # noqa: E731
    fake_policy(monkeypatch, wild)
    q0 = (lo + hi) / 2
    with BackgroundServer(run, log=lambda s: None) as srv, PolicyClient(srv.url) as c:
        info = c.info()
        np.testing.assert_allclose(info["joint_limits"]["lower"], lo - sc.action_margin, atol=1e-6)
        np.testing.assert_allclose(info["joint_limits"]["upper"], hi + sc.action_margin, atol=1e-6)
        step = sc.max_joint_speed / info["control_hz"]
        assert info["safety"]["max_delta_per_step"] == pytest.approx(step)
        c.reset(0, allow_jump=True)
        a = c.act(frame(run, 0, qpos=q0))
        assert c.last["clamped"] > 0
        lower, upper = np.float32(info["joint_limits"]["lower"]), np.float32(info["joint_limits"]["upper"])
        assert np.all(a >= lower) and np.all(a <= upper)
        d = np.diff(np.concatenate([q0[None].astype(np.float32), a]), axis=0)
        assert np.all(np.abs(d) <= step + 1e-6)  # from qpos, then from each action before
        moving = hi - lo > 1e-3
        at_limit = np.isclose(a, lower, atol=1e-6) | np.isclose(a, upper, atol=1e-6)
        # each step moves a full `step` towards the wild target, or has reached the limit
        assert np.all((np.abs(d) >= step - 1e-6) | at_limit)
        # the next chunk continues from the last action sent (synchronous: S_t + T_a)
        T_a = len(a)
        b = c.act(frame(run, T_a, qpos=q0))
        assert np.all(np.abs(b[0] - a[-1]) <= step + 1e-6)
        # enough steps: the range clamp holds the action at the widened limit
        for k in range(2, 12):
            b = c.act(frame(run, k * T_a, qpos=q0))
        np.testing.assert_allclose(b[-1, moving], np.where(np.arange(7) % 2, upper, lower)[moving], atol=1e-5)


def test_a_wider_margin_and_no_rate_limit_change_the_clamp(run):
    lo, hi = action_range(run.normalizer)
    wide = Limits(api.with_overrides(run, ["serve.action_margin=1.0", "serve.max_joint_speed=0"]))
    narrow = Limits(run)
    a = np.tile(hi + 0.5, (3, 1)).astype(np.float32)
    out_w, n_w = wide.clamp(a, hi)
    out_n, n_n = narrow.clamp(a, hi)
    np.testing.assert_array_equal(out_w, a)  # within the wide margin, no rate limit
    assert n_w == 0 and n_n == a.size and np.all(out_n < a)


def test_a_first_action_that_jumps_is_refused_unless_allowed(run, monkeypatch):
    jump = run.cfg.serve.first_action_max_jump
    lo, hi = action_range(run.normalizer)
    q0 = ((lo + hi) / 2).astype(np.float32)
    target = q0.copy()
    target[3] += 2 * jump  # the elbow, twice the allowed jump
    fake_policy(monkeypatch, lambda o, n: np.tile(target, (n, 1)))
    with BackgroundServer(run, log=lambda s: None) as srv, PolicyClient(srv.url) as c:
        c.reset(0)
        with pytest.raises(ServerError) as e:
            c.act(frame(run, 0, qpos=q0))
        assert e.value.code == "first_action_jump" and "elbow" in str(e.value)
        near = frame(run, 0, qpos=target)  # the robot where the policy starts: no jump
        assert c.act(near).shape[1] == 7
        c.reset(1, allow_jump=True)
        a = c.act(frame(run, 0, qpos=q0))  # allowed: approached at the rate limit
        assert a[0, 3] > q0[3] and np.all(np.abs(a[0] - q0) <= c.info()["safety"]["max_delta_per_step"] + 1e-6)
        c.reset(2)  # a reset without allow_jump refuses again
        with pytest.raises(ServerError, match="first_action_jump"):
            c.act(frame(run, 0, qpos=q0))


def test_an_idle_session_is_closed_by_the_server(run):
    lines = []
    idle = api.with_overrides(run, ["serve.idle_timeout_s=0.3"])
    with BackgroundServer(idle, log=lines.append) as srv:
        with PolicyClient(srv.url) as c:
            c.info()
            time.sleep(0.2)
            c.request({"type": "info"})  # activity restarts the clock
            deadline = time.time() + 10
            while not any("idle" in s for s in lines) and time.time() < deadline:
                time.sleep(0.05)
            with pytest.raises(ConnectionClosed):
                c.request({"type": "info"})
        assert any("idle for 0.3 s" in s for s in lines), lines
        with PolicyClient(srv.url) as c:  # the server goes on
            assert c.request({"type": "info"})["safety"]["idle_timeout_s"] == 0.3


def test_client_timeout_raises_a_clear_timeout_error(run, monkeypatch):
    fake_policy(monkeypatch, lambda o, n: (time.sleep(1.0), np.zeros((n, 7)))[1])
    with BackgroundServer(run, log=lambda s: None) as srv, PolicyClient(srv.url, timeout=0.2) as c:
        c.reset(0, allow_jump=True)
        with pytest.raises(TimeoutError, match="no reply to act within 0.2 s"):
            c.act(frame(run, 0))
        time.sleep(1.0)  # the late reply arrives and is dropped, not taken for the next one
        assert c.request({"type": "info"})["type"] == "info"


# -- info: the data's control rate, old runs -------------------------------------------------------


def test_info_reports_the_training_data_rate_and_old_runs_fall_back_to_the_sim(run, dataset):
    info = run_info(run, SP.PROTOCOL)
    assert (info["control_hz"], info["control_hz_source"]) == (10.0, "data")
    assert info["image_preprocessing"]["size"] == [32, 40] and info["image_preprocessing"]["server_crop"] == \
        {"height": 28, "width": 36, "where": "centre"}
    assert info["joint_names"] == list(JOINT_NAMES) and set(info["safety"]) >= {
        "action_margin", "max_joint_speed", "first_action_max_jump", "idle_timeout_s", "max_delta_per_step"}
    old = run._replace(data_control_hz=None, features=None)  # a checkpoint from before the rate was recorded
    assert run_info(old, SP.PROTOCOL)["control_hz_source"] == "sim.control_hz"
    fast = run._replace(data_control_hz=50.0)  # e.g. an import resampled at 50 Hz
    i50 = run_info(fast, SP.PROTOCOL)
    assert i50["control_hz"] == 50.0
    assert i50["safety"]["max_delta_per_step"] == pytest.approx(info["safety"]["max_delta_per_step"] / 5)
    cfg = get_config("tiny")
    assert data_control_hz(cfg, dataset) == cfg.sim.control_hz  # sim demos: the simulator's rate
    with_rates = lambda rates: dataclasses.replace(  # noqa: E731  (an import's episodes)
        dataset, meta=tuple({**m, "resample": {"control_hz": r}} for m, r in zip(dataset.meta, rates)))
    imported = with_rates([30.0] * len(dataset.meta))
    mixed = with_rates([30.0 + i for i in range(len(dataset.meta))])
    assert data_control_hz(cfg, imported) == 30.0
    with pytest.raises(ConfigError, match="different control rates"):
        data_control_hz(cfg, mixed)


def test_old_run_configs_without_the_serve_section_load_and_resume(tiny_run, tmp_path):
    saved = json.loads((tiny_run / "config.json").read_text())
    assert "serve" in saved
    old = {k: v for k, v in saved.items() if k != "serve"}
    cfg = config_lib.from_dict(config_lib.with_settings_added_later(old))
    assert cfg.serve == config_lib.ServeConfig()
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_run_settings(config_lib.from_dict(saved), tmp_path)  # a resume accepts the new section
    for bad in ("serve.action_margin=-1", "serve.first_action_max_jump=0", "serve.idle_timeout_s=nan"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            get_config("tiny", [bad])
