"""`cfgdp serve` and the client: the wire format, sessions, bad input, the token, the size limit,
concurrent clients, a fuzz test, and the closed loop over the wire against the same loop in
process (same seeds -> the same actions, bit for bit). One tiny cfgdp run (test_evaluation's
fixture) served on loopback by a server thread of this process."""

import os


import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from cfgdp_jax import cli
from cfgdp_client import HandshakeError, PolicyClient, ServerError
from cfgdp_jax.policies.api import load_run
from cfgdp_jax.serving import loop as L
from cfgdp_jax.serving import protocol as P
from cfgdp_jax.serving.server import BackgroundServer, warm_up
from cfgdp_jax.serving.session import Session
from cfgdp_jax.sim.spec import JOINT_NAMES
from test_evaluation import MAX_STEPS, N_ENVS, dataset, env, tiny_run  # noqa: F401  (fixtures: shared compiles)


@pytest.fixture(scope="module")
def run(tiny_run):
    r = load_run(tiny_run)
    warm_up(r)  # compiled before it is served, as `cfgdp serve` does: a client's timeout is for replies
    return r


@pytest.fixture(scope="module")
def server(run):
    lines = []
    with BackgroundServer(run, log=lines.append) as srv:
        srv.lines = lines
        yield srv


def observations(run, n, seed):
    """n random raw observations of the run's sizes (S_t = 0, 1, ...)."""
    rng = np.random.default_rng(seed)
    H, W = run.normalizer.image_height, run.normalizer.image_width
    return [{"head": rng.integers(0, 256, (H, W, 3), np.uint8), "wrist": rng.integers(0, 256, (H, W, 3), np.uint8),
             "qpos": rng.uniform(-1, 1, 7).astype(np.float32), "timestep": t} for t in range(n)]


def drive(s, obs, seed):
    """reset(seed) (random qpos: the first action may jump), then act / observe alternately;
    the act calls' actions and lambdas."""
    s.reset(seed=seed, allow_jump=True)
    out = []
    for i, o in enumerate(obs):
        if i % 2:
            s.observe(o)
        else:
            out.append((s.act(o), s.last["lambda"]))
    return out


def assert_same(got, ref):
    assert len(got) == len(ref)
    for (a, la), (b, lb) in zip(got, ref):
        np.testing.assert_array_equal(a, b)  # same computation, same key: bit for bit
        assert la == lb


def test_client_imports_without_jax_or_mujoco():
    code = ("import sys\nfor m in ('jax', 'jaxlib', 'mujoco', 'mujoco.mjx'): sys.modules[m] = None\n"
            "import cfgdp_client\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'mujoco') and sys.modules[m]]\n"
            "assert not bad, bad\nprint('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_array_record_round_trips_and_bad_records_are_refused():
    rng = np.random.default_rng(0)
    msg = {"u8": rng.integers(0, 256, (4, 5, 3), np.uint8), "f4": rng.normal(size=(8, 7)).astype(np.float32),
           "f8be": rng.normal(size=3).astype(">f8"), "i8": np.arange(-3, 3), "b": np.array([True, False]),
           "empty": np.zeros((0, 7), np.float32), "nested": [{"x": np.float32(1.5)}], "n": np.int64(7)}
    back = P.unpack(P.pack(msg))
    for k in ("u8", "f4", "f8be", "i8", "b", "empty"):
        assert back[k].shape == msg[k].shape and back[k].dtype == msg[k].dtype.newbyteorder("<")
        np.testing.assert_array_equal(back[k], msg[k])
    assert back["nested"][0]["x"] == 1.5 and back["n"] == 7
    rec = msgpack.unpackb(P.pack({"a": np.zeros(3, np.float32)}))["a"]
    for bad, match in [({**rec, "data": rec["data"][:-1]}, "needs 12"), ({**rec, "dtype": "|O"}, "dtype"),
                       ({**rec, "shape": [-3]}, "shape"), ({**rec, "shape": [3.0]}, "shape"),
                       ({**rec, "extra": 1}, "keys"), ({**rec, "data": "abc"}, "bytes")]:
        with pytest.raises(P.ProtocolError, match=match):
            P.unpack(msgpack.packb({"a": bad}))
    with pytest.raises(P.ProtocolError, match="limit"):
        P.unpack(b"\x80" * 20, max_bytes=10)
    with pytest.raises(TypeError, match="object"):
        P.pack({"a": np.array([None])})


def test_info_and_act_over_the_wire_equal_the_in_process_session(server, run):
    obs = observations(run, 6, seed=1)
    with PolicyClient(server.url) as c:
        info = c.info()
        assert (info["image_height"], info["image_width"]) == (32, 40)
        assert info["obs_horizon"] == run.policy.obs_horizon and info["action_horizon"] == run.policy.action_horizon
        assert info["joint_names"] == list(JOINT_NAMES) and info["control_hz"] == run.cfg.sim.control_hz
        assert info["control_hz_source"] == "data"  # the sim demos' rate, recorded at training
        assert info["config"]["policy"]["name"] == "cfgdp"
        got = drive(c, obs, seed=5)
        assert c.last["timestep"] == 4 and c.last["latency_ms"] > 0 and c.last["policy_ms"] > 0
    ref = drive(Session(run), obs, seed=5)
    assert_same(got, ref)
    assert got[0][0].shape == (run.policy.action_horizon, 7) and got[0][0].dtype == np.float32
    other = drive(Session(run), obs, seed=6)  # the seed is the sampling key
    assert not np.array_equal(other[0][0], ref[0][0])


def bad_messages(run):
    H, W = run.normalizer.image_height, run.normalizer.image_width
    good = observations(run, 1, seed=2)[0]
    act = lambda **kw: P.pack({"type": "act", "obs": {**good, **kw}})
    no_q = {k: v for k, v in good.items() if k != "qpos"}
    return [(b"\xc1\xff garbage", "not a msgpack"), (P.pack({"type": "fly"}), "type"),
            (msgpack.packb([1, 2]), "map"), (P.pack({"type": "act"}), "obs: missing"),
            (P.pack({"type": "act", "obs": no_q}), "missing key qpos"),
            (P.pack({"type": "act", "obs": [1]}), "expected a map"),
            (act(head=np.zeros((H + 1, W, 3), np.uint8)), "obs.head"),
            (act(wrist=np.zeros((H, W, 4), np.uint8)), "obs.wrist: shape"),
            (act(head=good["head"].astype(np.float32)), "obs.head: dtype float32"),
            (act(qpos=np.array([0, 0, np.nan, 0, 0, 0, 0], np.float32)), "non-finite value for joint upper_arm_roll"),
            (act(qpos=np.zeros(6, np.float32)), "obs.qpos: shape"), (act(qpos="abc"), "obs.qpos"),
            (act(timestep=-1), "obs.timestep"), (act(timestep=float("nan")), "obs.timestep"),
            (act(speed=3), "unknown key speed"), (P.pack({"type": "reset", "seed": -1}), "seed"),
            (P.pack({"type": "reset", "seed": "x"}), "seed"),
            (P.pack({"type": "reset", "seed": 1, "allow_jump": "yes"}), "allow_jump"), (P.pack({"type": "info", "id": [1]}), "id"),
            (msgpack.packb({"type": "act", "obs": {**{k: v for k, v in good.items() if k != "head"},
                                                   "head": {"__ndarray__": True, "dtype": "|u1", "shape": [H, W, 3],
                                                            "data": b"x"}}}, default=P._default), "data bytes")]


def test_every_bad_input_gets_an_error_reply_and_the_session_goes_on(server, run):
    obs = observations(run, 4, seed=3)
    with connect(server.url) as ws:
        ws.send(P.pack({"type": "reset", "seed": 9, "allow_jump": True}))
        assert P.unpack(ws.recv(10))["type"] == "reset"
        ws.send(P.pack({"type": "act", "obs": obs[0], "id": 1}))
        first = P.unpack(ws.recv(10))
        assert first["type"] == "act" and first["id"] == 1
        for data, match in bad_messages(run):
            ws.send(data)
            r = P.unpack(ws.recv(10))
            assert r["type"] == "error" and r["error"] == "bad_request", (match, r)
            assert match in r["message"], (match, r["message"])
        ws.send("a text frame")
        r = P.unpack(ws.recv(10))
        assert r["type"] == "error" and "text frame" in r["message"]
        got = [(first["actions"], first["lambda"])]
        for o in obs[1:]:
            ws.send(P.pack({"type": "act", "obs": o}))
            r = P.unpack(ws.recv(10))
            got.append((r["actions"], r["lambda"]))
    ref = Session(run)
    ref.reset(9, allow_jump=True)
    assert_same(got, [(ref.act(o), ref.last["lambda"]) for o in obs])  # bad input left no trace


def test_oversized_message_closes_only_that_connection(run):
    with BackgroundServer(run, max_message_bytes=64 * 1024, log=lambda s: None) as srv:
        ws = connect(srv.url, max_size=None, legacy=True)
        ws.send(b"\x00" * (100 * 1024))
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(10)
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
        with PolicyClient(srv.url) as c:  # the server goes on
            c.reset(0, allow_jump=True)
            assert c.act(observations(run, 1, 0)[0]).shape == (run.policy.action_horizon, 7)


def test_token_is_checked_on_connect(run, monkeypatch):
    lines = []
    with BackgroundServer(run, token="s3cret", log=lines.append) as srv:
        for token in (None, "wrong"):
            with pytest.raises(HandshakeError) as e:
                PolicyClient(srv.url, token=token)
            assert e.value.status_code == 401
        assert sum("refused (missing or wrong token)" in s for s in lines) == 2
        with PolicyClient(srv.url, token="s3cret") as c:
            assert c.info()["policy"] == "cfgdp"
        monkeypatch.setenv(P.TOKEN_ENV, "s3cret")
        with PolicyClient(srv.url) as c:
            assert c.info()["policy"] == "cfgdp"


def test_client_that_disconnects_mid_call_leaves_the_server_serving(server, run):
    n0 = len(server.lines)
    for _ in range(3):
        ws = connect(server.url, legacy=True)
        ws.send(P.pack({"type": "act", "obs": observations(run, 1, 4)[0]}))
        ws.socket.close()  # gone before the reply, without a close frame
        ws.close()
    obs = observations(run, 4, seed=4)
    with PolicyClient(server.url) as c:
        got = drive(c, obs, seed=2)
    assert_same(got, drive(Session(run), obs, seed=2))
    deadline = time.time() + 10
    while len(server.lines) < n0 + 4 and time.time() < deadline:
        time.sleep(0.05)
    new = server.lines[n0:]
    assert len(new) == 4 and all(" session " in s for s in new)  # one log line per connection


def test_four_concurrent_clients_do_not_share_histories(server, run):
    streams = {i: observations(run, 8, seed=100 + i) for i in range(4)}
    got, errors = {}, []
    barrier = threading.Barrier(4)

    def client(i):
        try:
            with PolicyClient(server.url) as c:
                barrier.wait(10)
                got[i] = drive(c, streams[i], seed=i)
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    for i in range(4):
        assert_same(got[i], drive(Session(run), streams[i], seed=i))


def _random_structure(rng, depth=0):
    r = rng.integers(0, 9 if depth < 3 else 6)
    if r == 0:
        return int(rng.integers(-2**40, 2**40))
    if r == 1:
        return float(rng.normal() * 1e3) if rng.random() < 0.9 else float("nan")
    if r == 2:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FF, rng.integers(0, 12)))
    if r == 3:
        return rng.bytes(int(rng.integers(0, 40)))
    if r == 4:
        return None if rng.random() < 0.5 else bool(rng.random() < 0.5)
    if r == 5:
        return {"__ndarray__": True, "dtype": str(rng.choice(["|u1", "<f4", "<f8", "|O", "x"])),
                "shape": [int(v) for v in rng.integers(-1, 40, rng.integers(0, 4))], "data": rng.bytes(int(rng.integers(0, 64)))}
    if r == 6:
        return [_random_structure(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    keys = ["type", "obs", "seed", "id", "head", "wrist", "qpos", "timestep", "x"]
    d = {str(rng.choice(keys)): _random_structure(rng, depth + 1) for _ in range(rng.integers(0, 5))}
    if rng.random() < 0.7:
        d["type"] = str(rng.choice(list(P.REQUESTS) + ["oops"]))
    return d


def test_fuzz_random_bytes_and_structures_then_a_good_client_is_served(server, run):
    rng = np.random.default_rng(1234)
    sent = replies = 0
    with connect(server.url) as ws:
        for i in range(1200):
            if i % 2:
                data = rng.bytes(int(rng.integers(0, 200)))
            else:
                try:
                    data = msgpack.packb(_random_structure(rng), use_bin_type=True)
                except (OverflowError, ValueError):
                    continue
            ws.send(data)
            sent += 1
            r = P.unpack(ws.recv(10))
            replies += 1
            assert r["type"] in P.REQUESTS + ("error",)
    assert sent >= 1000 and replies == sent
    obs = observations(run, 4, seed=5)
    with PolicyClient(server.url) as c:
        assert_same(drive(c, obs, seed=3), drive(Session(run), obs, seed=3))


def test_closed_loop_over_the_wire_equals_the_same_loop_in_process(server, run, env):
    assert env.sim_cfg == run.cfg.sim  # the fixture env of test_evaluation: its compiles are shared
    seeds = [3, 4, 5, 6][:N_ENVS]
    kw = dict(obs_horizon=run.policy.obs_horizon, exec_steps=run.policy.action_horizon, max_steps=MAX_STEPS)
    clients = [PolicyClient(server.url) for _ in seeds]
    try:
        wire = L.run_sessions(env, clients, seeds, allow_jump=True, **kw)
    finally:
        for c in clients:
            c.close()
    windows = []

    class Recording(Session):  # the S_t of the window each act call sampled from
        def act(self, obs):
            a = super().act(obs)
            windows.append([float(t) for t in self.runner.window()["timestep"]])
            return a

    local = L.run_sessions(env, [Recording(run) for _ in seeds], seeds, allow_jump=True, **kw)
    cmp = L.compare(wire, local)
    assert cmp["same_actions"] and cmp["same_success"] and cmp["same_termination"] and cmp["max_action_diff"] == 0
    assert wire[0].traces["action"].shape == (len(seeds), MAX_STEPS + 1, 7)
    # the window is T_o consecutive frames (as in training), not the act calls' frames T_a apart
    T_a, T_o = run.policy.action_horizon, run.policy.obs_horizon
    expect = [[float(max(0, c * T_a - T_o + 1 + j)) for j in range(T_o)] for c in range(MAX_STEPS // T_a)]
    assert windows == [w for w in expect for _ in seeds]


def test_serve_refuses_bad_settings_with_exit_code_2(tiny_run, capsys):
    assert cli.main(["serve", "--run", str(tiny_run), "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    assert cli.main(["serve", "--run", str(tiny_run), "bogus_key=1"]) == 2
    assert "bogus_key" in capsys.readouterr().err
