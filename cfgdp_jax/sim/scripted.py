"""Scripted rollouts: jitted, vmapped over episodes, lax.scan over control steps -> episodes.

    traj = scripted_rollout(env, demo, keys)                 # batched numpy trajectories
                                                             # (demo=None: make_demo(env.sim_cfg))
    eps = generate_episodes(sim_cfg, seeds, render=True)    # episode dicts (data/episode.py)

(The demos' statistics are the task's: Task.dataset_stats, e.g. tasks/screw/stats.py.)

Episode i's randomness comes only from PRNGKey(seed_i): split into a workpiece-pose key and a
demonstrator key. XLA's CPU code can differ by an ulp between batch widths and lane positions
(measured: up to 5e-7 rad), so `generate_episodes` runs a fixed width with seed s always in
lane s % batch_size: for a given batch_size an episode is bitwise the same whatever other
seeds share its batch (tested).
Frame t holds the observation at S_t = t and the action sent after it; the episode is cut
after the first frame whose observation is `done` (that frame is kept, phase 'done').
"""

from __future__ import annotations

import functools
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import tasks
from cfgdp_jax.sim.env import Demo, Env
from cfgdp_jax.sim.render import get_renderer

CHUNK = 32  # control steps per scan call; Python stops once every episode is done


def episode_keys(seeds: Sequence[int]) -> jax.Array:
    """[N, 2] PRNG keys, PRNGKey(seed) per episode."""
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


_COMPILED: dict = {}


def init_episode(env: Env, demo: Demo, key: jax.Array):
    """(state, plan) of the episode drawn from `key` (= PRNGKey(seed)); pure, vmappable."""
    k_pose, k_demo = jax.random.split(key)
    state = env.reset(k_pose)
    return state, demo.plan(state.pose, k_demo)


def _compiled(env: Env, demo: Demo):
    """(init(keys) -> (state, plan), chunk(state, plan) -> (state, traj)) jitted for env, demo."""
    hit = _COMPILED.get((id(env), id(demo)))
    if hit is not None and hit[0] is env and hit[1] is demo:
        return hit[2]

    def init_one(key):
        state, plan = init_episode(env, demo, key)
        return state, plan

    def step_one(state, plan):
        obs = env.observe(state)
        action = demo.action(plan, state.timestep)
        rin = env.render_inputs(state)
        return env.step(state, action), {**obs, "action": action, **{"render_" + k: v for k, v in rin.items()}}

    def chunk(state, plan):
        def body(s, _):
            return jax.vmap(step_one)(s, plan)

        return jax.lax.scan(body, state, None, length=CHUNK)

    fns = (jax.jit(jax.vmap(init_one)), jax.jit(chunk))
    _COMPILED[(id(env), id(demo))] = (env, demo, fns)  # keeps them alive: ids are not reused
    return fns


def scripted_rollout(env: Env, demo: Demo | None = None, keys: jax.Array | None = None,
                     max_steps: int | None = None, batch_size: int | None = None,
                     plans=None) -> dict:
    """Roll the demonstrator out for keys [N, 2]; returns numpy arrays [N, S, ...] (S steps,
    S >= every episode's done step unless max_steps cuts it) plus 'pose' [N, 3] and
    'speed' [N]. Runs in batches of `batch_size` (default N), padding the last one.
    `plans` (a demonstrator plan batched over N, e.g. an edited plan_demo output) replaces the
    demonstrator's own plans; the workpiece poses still come from the keys.
    `scripted_rollout(env, keys, ...)` (keys in the demo slot) is accepted too."""
    if keys is None and demo is not None and not isinstance(demo, Demo):
        demo, keys = None, demo  # called as scripted_rollout(env, keys, ...)
    if keys is None:
        raise ValueError("scripted_rollout: keys [N, 2] are required")
    keys = jnp.asarray(keys)
    N = int(keys.shape[0])
    B = N if batch_size is None else int(batch_size)
    task = tasks.of(env.sim_cfg)
    limit = int(max_steps or max(env.sim_cfg.max_steps, task.max_demo_steps(env.sim_cfg)))
    limit = min(limit, env.sim_cfg.max_steps + 1)
    demo = task.make_demo(env.sim_cfg) if demo is None else demo
    init, chunk = _compiled(env, demo)
    outs = []
    for b0 in range(0, N, B):
        kb = keys[b0:b0 + B]
        n = int(kb.shape[0])
        if n < B:
            kb = jnp.concatenate([kb, jnp.broadcast_to(kb[-1:], (B - n, 2))])
        state, plan = init(kb)
        if plans is not None:
            pb = jax.tree.map(lambda x: jnp.asarray(x)[b0:b0 + B], plans)
            if n < B:
                pb = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], B - n, 0)]), pb)
            plan = pb
        parts = []
        steps = 0
        while steps < limit:
            state, traj = chunk(state, plan)
            parts.append(jax.device_get(traj))
            steps += CHUNK
            # stop once every episode's done frame is recorded (an episode done by the chunk's
            # last step has its done observation in the next chunk)
            if bool(np.all(np.asarray(parts[-1]["done"])[-1, :n])):
                break
        traj = {k: np.concatenate([np.swapaxes(p[k], 0, 1) for p in parts], 1)[:n] for k in parts[0]}
        traj["pose"] = np.asarray(state.pose)[:n]
        traj["speed"] = np.asarray(plan.speed)[:n]
        outs.append(traj)
    S = max(o["timestep"].shape[1] for o in outs)
    out = {}
    for k in outs[0]:
        arrs = []
        for o in outs:
            a = o[k]
            if a.ndim >= 2 and k not in ("pose",) and a.shape[1] < S:  # pad with the last (frozen) step
                a = np.concatenate([a, np.repeat(a[:, -1:], S - a.shape[1], 1)], 1)
            arrs.append(a)
        out[k] = np.concatenate(arrs, 0)
    return out


# The per-frame fields of every episode (data/episode.py) and their dtypes; the task's trace
# fields (tasks/base.Task.trace_fields) follow them.
BASE_FIELDS = {"qpos": np.float32, "qvel": np.float32, "action": np.float32, "timestep": np.int32}


def episode_fields(task) -> dict:
    """{name: dtype} of the per-frame arrays of an episode of `task`."""
    return {**BASE_FIELDS, **task.field_dtypes}


def episode_end(done: np.ndarray) -> int:
    """Number of frames of an episode whose per-frame `done` flags are `done` [S]: up to and
    including the first done frame (all S if none is)."""
    done = np.asarray(done)
    return int(np.argmax(done)) + 1 if done.any() else int(done.shape[0])


def cut_episode(traj: dict, i: int, sim_cfg, *, seed: int, source: str, split: str | None,
                pose) -> dict:
    """Row i of batched trajectories [N, S, ...] (episode_fields, done, success) as an episode
    dict (data/episode.py, without images), cut after the first done frame. The one episode
    cutter: scripted demos here, closed-loop rollouts in evaluation/closed_loop.py."""
    task = tasks.of(sim_cfg)
    T = episode_end(traj["done"][i])
    ep = {k: np.asarray(traj[k][i, :T]).astype(dtype) for k, dtype in episode_fields(task).items()}
    ep["meta"] = {"seed": int(seed), **task.pose_meta(pose), **task.episode_meta(sim_cfg), "length": T,
                  "success": bool(traj["success"][i, T - 1]), "split": split, "source": source,
                  "task": task.name}
    return ep


def episodes_from_rollout(traj: dict, seeds: Sequence[int], sim_cfg, env: Env | None = None,
                          render: bool = True, source: str = "scripted") -> list[dict]:
    """Cut the batched trajectories into episode dicts of the data/episode.py contract."""
    eps = []
    renderer = get_renderer(env.mj_model, sim_cfg.image_height, sim_cfg.image_width) if render else None
    for i, seed in enumerate(seeds):
        ep = cut_episode(traj, i, sim_cfg, seed=seed, source=source, split=None, pose=traj["pose"][i])
        T = ep["meta"]["length"]
        if renderer is not None:
            imgs = renderer.render({k: traj["render_" + k][i, :T] for k in ("qpos", "mocap_pos", "mocap_quat")})
            ep["head"], ep["wrist"] = imgs["head"], imgs["wrist"]
        else:  # placeholders of the right rank, no pixels
            ep["head"] = np.zeros((T, 0, 0, 3), np.uint8)
            ep["wrist"] = np.zeros((T, 0, 0, 3), np.uint8)
        eps.append(ep)
    return eps


@functools.lru_cache(maxsize=8)
def cached_env(sim_cfg) -> Env:
    """The environment of sim_cfg's task (tasks.of(sim_cfg).make_env), cached on the (frozen,
    hashable) config."""
    return tasks.of(sim_cfg).make_env(sim_cfg)


def lane_batches(seeds: Sequence[int], batch_size: int) -> list[list[int | None]]:
    """Group seeds into batches of width `batch_size` where seed s always sits in lane
    s % batch_size (None = an empty lane, padded). Consecutive seeds fill whole batches."""
    pending: dict[int, list[int]] = {}
    for s in seeds:
        pending.setdefault(s % batch_size, []).append(s)
    batches = []
    while any(pending.values()):
        batches.append([pending[lane].pop(0) if pending.get(lane) else None for lane in range(batch_size)])
    return batches


def generate_episodes(sim_cfg, seeds: Sequence[int], render: bool = True, batch_size: int | None = 32,
                      timing: dict | None = None) -> list[dict]:
    """Scripted episodes for `seeds` (episode i from PRNGKey(seeds[i]) only), cut at done,
    in the order of `seeds`.

    XLA's CPU code may differ by an ulp between batch widths and lane positions, so the
    simulation runs at the fixed width `batch_size` with seed s in lane s % batch_size (see
    `lane_batches`): for a given batch_size an episode is bitwise the same whatever other
    seeds are generated with it. With render=False the image fields are placeholders of shape
    [T, 0, 0, 3]. batch_size=None means 32. If `timing` is a dict, the wall times (s) of the
    two stages are added to timing["simulate_s"] (jitted rollout, compile included) and
    timing["render_s"] (cutting episodes + rendering)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        return []
    batch_size = 32 if batch_size is None else int(batch_size)
    if batch_size < 1:
        raise ValueError(f"generate_episodes: batch_size={batch_size} must be >= 1")
    env = cached_env(sim_cfg)
    by_seed: dict[int, dict] = {}
    for lanes in lane_batches(sorted(set(seeds)), batch_size):
        filler = next(s for s in lanes if s is not None)
        keys = episode_keys([filler if s is None else s for s in lanes])
        t0 = time.perf_counter()
        traj = scripted_rollout(env, None, keys, batch_size=batch_size)
        t1 = time.perf_counter()
        idx = [i for i, s in enumerate(lanes) if s is not None]
        sub = {k: v[idx] for k, v in traj.items()}
        for ep in episodes_from_rollout(sub, [lanes[i] for i in idx], sim_cfg, env, render=render):
            by_seed[ep["meta"]["seed"]] = ep
        if timing is not None:
            timing["simulate_s"] = timing.get("simulate_s", 0.0) + (t1 - t0)
            timing["render_s"] = timing.get("render_s", 0.0) + (time.perf_counter() - t1)
    return [by_seed[s] for s in seeds]

