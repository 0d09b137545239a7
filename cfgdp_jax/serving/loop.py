"""The closed loop through sessions (docs/serving.md): the simulator driven by PolicyClients over
the wire, or by in-process Sessions, with evaluation's machinery (evaluation/closed_loop.closed_loop).

    python -m cfgdp_jax.serving.loop --url ws://127.0.0.1:8765 --episodes 100 [--compare RUN] [--out F.json]
    python -m cfgdp_jax.serving.loop --url ws://127.0.0.1:8765 --latency 300 --compare RUN
    python -m cfgdp_jax.serving.loop --url ws://127.0.0.1:8765 --chunks 200 --step-ms 20 --prefetch 2

Environment i is driven by its own session (one connection each), reset with seed = its rollout
seed. Each policy call sends the frames since the previous call: observe() for the older of the
window's new frames, act() for the newest, so the session's history is the window evaluation
builds (the last T_o consecutive frames). With --compare RUN the same loop runs in process with
Sessions of RUN and the per-seed outcomes and action traces are compared. --latency N times
client.act against the in-process act on the same observations, interleaved (p50 / p99).
--chunks N times a fixed-rate robot loop (chunk_timing) with synchronous act calls against
act_async (the next chunk asked for --prefetch steps early).
"""

from __future__ import annotations

from cfgdp_jax.runtime import setup_environment

setup_environment()  # an entry point (python -m): before jax and mujoco start

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Sequence  # noqa: E402

import numpy as np  # noqa: E402

from cfgdp_jax import config as config_lib  # noqa: E402
from cfgdp_jax.benchmarks.timing import summarize_ms  # noqa: E402
from cfgdp_client import ChunkRunner, PolicyClient, blank_observation  # noqa: E402
from cfgdp_jax.evaluation import closed_loop  # noqa: E402
from cfgdp_jax.fileio import write_json_atomic  # noqa: E402
from cfgdp_jax.policies.api import load_run  # noqa: E402
from cfgdp_jax.serving.session import Session  # noqa: E402
from cfgdp_jax.sim.scripted import cached_env  # noqa: E402
from cfgdp_jax.sim.spec import NUM_JOINTS  # noqa: E402


def session_controller(sessions: Sequence, *, obs_horizon: int, exec_steps: int, name: str = "sessions"):
    """An evaluation Controller whose environment i is driven by sessions[i] (a PolicyClient or a
    session.Session: reset(seed), observe(obs), act(obs) -> [n, 7], .last["lambda"]). A session
    whose environment stopped (S_t no longer advances) is not called again."""
    T_o, n = int(obs_horizon), int(exec_steps)
    new = min(n, T_o)  # frames of the window that the session has not seen yet

    def init(N, keys):
        if N != len(sessions):
            raise ValueError(f"{name}: {N} environments, {len(sessions)} sessions")
        # the simulator's actions: this loop drives the simulated robot
        return {"last_t": np.full(N, -1.0), "actions": np.zeros((N, n, NUM_JOINTS), np.float32),
                "lam": np.zeros(N, np.float32)}

    def act(st, window, t, key):
        for i, s in enumerate(sessions):
            ts = window["timestep"][i]
            if ts[-1] <= st["last_t"][i]:
                continue  # done: the frozen state repeats
            frame = lambda j: {**{k: v[i, j] for k, v in window.items() if k != "timestep"},
                               "timestep": int(ts[j])}
            if t > 0:
                for j in range(T_o - new, T_o - 1):
                    s.observe(frame(j))
            st["actions"][i] = s.act(frame(T_o - 1))
            lam = s.last.get("lambda")
            st["lam"][i] = 0.0 if lam is None else lam
            st["last_t"][i] = ts[-1]
        return st, st["actions"].copy(), st["lam"].copy()

    return closed_loop.Controller(name, T_o, n, True, init, act)


def run_sessions(env, sessions: Sequence, seeds: Sequence[int], *, obs_horizon: int, exec_steps: int,
                 max_steps: int | None = None, progress: bool = False, desc: str = "sessions",
                 allow_jump: bool = False):
    """closed_loop of env with environment i driven by sessions[i], reset with seeds[i] (and
    allow_jump: the first action may jump from qpos) first. Returns (RolloutResult,
    the task's outcomes, for the screwing task tasks/screw/metrics.RolloutMetrics)."""
    for s, seed in zip(sessions, seeds):
        s.reset(seed=int(seed), allow_jump=allow_jump)
    ctrl = session_controller(sessions, obs_horizon=obs_horizon, exec_steps=exec_steps, name=desc)
    res = closed_loop.closed_loop(env, ctrl, seeds, max_steps=max_steps, progress=progress, desc=desc)
    return res, closed_loop.rollout_metrics_of(res, env.sim_cfg, max_steps)


def compare(a, b) -> dict:
    """Per-seed agreement of two (RolloutResult, outcomes) pairs of the same seeds."""
    (ra, ma), (rb, mb) = a, b
    same_actions = ra.traces["action"].shape == rb.traces["action"].shape and bool(
        np.array_equal(ra.traces["action"], rb.traces["action"]))
    return {"episodes": int(len(ra.seeds)), "success_a": int(np.sum(ma.success)), "success_b": int(np.sum(mb.success)),
            "same_success": bool(np.array_equal(ma.success, mb.success)),
            "same_cycles": bool(np.array_equal(ma.cycles, mb.cycles)),
            "same_termination": bool(np.array_equal(ma.termination_step, mb.termination_step)),
            "same_actions": same_actions,
            "max_action_diff": float(np.max(np.abs(ra.traces["action"] - rb.traces["action"])))
            if ra.traces["action"].shape == rb.traces["action"].shape else None}


def latency(client, session, obs: dict, calls: int, warmup: int = 10) -> dict:
    """p50 / p99 of client.act and of the in-process session.act on the same observation,
    interleaved call by call (so both see the same machine load)."""
    wire, local, server = [], [], []
    for i in range(warmup + calls):
        t = time.perf_counter()
        client.act(obs)
        t1 = time.perf_counter()
        session.act(obs)
        t2 = time.perf_counter()
        if i >= warmup:
            wire.append(t1 - t)
            local.append(t2 - t1)
            server.append(client.last["latency_ms"] / 1e3)
    w, l, s = summarize_ms(wire), summarize_ms(local), summarize_ms(server)
    return {"client_act": w, "in_process_act": l, "server_side": s,
            "wire_adds_p50_ms": round(w["p50_ms"] - l["p50_ms"], 4),
            "wire_adds_p99_ms": round(w["p99_ms"] - l["p99_ms"], 4)}


def chunk_timing(client, obs: dict, *, steps: int, step_ms: float, prefetch: int) -> dict:
    """A robot at a fixed control rate through a ChunkRunner (cfgdp_client/chunks.py): each of
    `steps` control steps takes its action (waiting for a reply when the chunk ran out before
    one came), then executes it for step_ms. prefetch 0: synchronous act calls; k > 0: the next
    chunk asked for k steps before the current one ends. Returns the step times (p50 / p99 /
    mean ms), the time spent waiting for replies, the steps that waited (stalls), the act calls."""
    client.reset(0, allow_jump=True)
    runner = ChunkRunner(client, prefetch)
    times, waits = [], []
    for t in range(steps):
        t0 = time.perf_counter()
        runner.step({**obs, "timestep": t})
        t1 = time.perf_counter()
        time.sleep(step_ms / 1e3)  # the motion of one step
        times.append(time.perf_counter() - t0)
        waits.append(t1 - t0)
    s = summarize_ms(times)
    return {"prefetch": prefetch, "steps": steps, "step_ms": step_ms, "step_p50_ms": s["p50_ms"],
            "step_p99_ms": s["p99_ms"], "step_mean_ms": round(float(np.mean(times) * 1e3), 3),
            "wait_total_ms": round(float(np.sum(waits) * 1e3), 3), "stalls": runner.stalls,
            "requests": runner.requests, "skipped_actions": runner.skipped}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cfgdp_jax.serving.loop", description=__doc__.split("\n")[0])
    p.add_argument("--url", default="ws://127.0.0.1:8765")
    p.add_argument("--token", default=None, help="default $CFGDP_SERVE_TOKEN")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-offset", type=int, default=closed_loop.DEV_SEED_BASE,
                   help="rollout i starts from PRNGKey(offset + i) (default: the dev set, 10_000_000 + i)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--compare", default=None, metavar="RUN", help="run in process too and compare")
    p.add_argument("--latency", type=int, default=0, metavar="N", help="time N act calls instead")
    p.add_argument("--chunks", type=int, default=0, metavar="STEPS",
                   help="time a fixed-rate robot loop of STEPS steps, synchronous and with act_async, instead")
    p.add_argument("--step-ms", type=float, default=100.0, help="--chunks: one control step's motion (ms)")
    p.add_argument("--prefetch", type=int, default=2, help="--chunks: steps before a chunk's end to ask for the next")
    p.add_argument("--allow-jump", action="store_true", help="reset with allow_jump (an untrained run's first action)")
    p.add_argument("--out", default=None, help="write the result as JSON")
    a = p.parse_args(argv)
    first = PolicyClient(a.url, token=a.token)
    info = first.info()
    cfg = config_lib.from_dict(info["config"])
    out: dict = {"url": a.url, "policy": info["policy"], "step": info["step"]}
    if a.chunks:
        obs = blank_observation(info, rng=np.random.default_rng(0))
        del obs["timestep"]
        chunk_timing(first, obs, steps=2 * info["action_horizon"], step_ms=a.step_ms, prefetch=0)  # warm
        out["chunks"] = [chunk_timing(first, obs, steps=a.chunks, step_ms=a.step_ms, prefetch=k)
                         for k in (0, a.prefetch, 0, a.prefetch)]  # interleaved: the same load
        for r in out["chunks"]:
            print(r)
    elif a.latency:
        if not a.compare:
            p.error("--latency needs --compare RUN (the in-process reference)")
        rng = np.random.default_rng(0)
        obs = blank_observation(info, timestep=40, rng=rng)
        obs["qpos"] = rng.uniform(-1, 1, info["qpos_dim"]).astype(np.float32)
        local = Session(load_run(a.compare))
        first.reset(0)
        out["latency"] = latency(first, local, obs, a.latency)
        print(out["latency"])
    else:
        seeds = closed_loop.eval_seeds(a.episodes, a.seed_offset)
        env = cached_env(cfg.sim)
        kw = dict(obs_horizon=info["obs_horizon"], exec_steps=info["action_horizon"], max_steps=a.max_steps,
                  progress=True, allow_jump=a.allow_jump)
        clients = [first] + [PolicyClient(a.url, token=a.token) for _ in seeds[1:]]
        t = time.perf_counter()
        wire = run_sessions(env, clients, seeds, desc="over the wire", **kw)
        out["wire"] = {"seconds": time.perf_counter() - t, "success": wire[1].success, "cycles": wire[1].cycles,
                       "termination_step": wire[1].termination_step, "seeds": seeds}
        for c in clients[1:]:
            c.close()
        if a.compare:
            run_ = load_run(a.compare)
            t = time.perf_counter()
            local = run_sessions(env, [Session(run_) for _ in seeds], seeds, desc="in process", **kw)
            out["in_process_seconds"] = time.perf_counter() - t
            out["compare"] = compare(wire, local)
        print({k: v for k, v in out.items() if k != "wire"} | {"wire_success": int(np.sum(wire[1].success))})
    first.close()
    if a.out:
        write_json_atomic(a.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
