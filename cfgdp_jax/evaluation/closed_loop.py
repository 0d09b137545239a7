"""Closed-loop rollouts of a controller (a trained policy or the scripted demonstrator) in the
MJX task, vmapped over N environments (docs/evaluation.md).

    ctrl = policy_controller(load_run("runs/cfgdp-cpu-seed0"))       # or scripted_controller(env)
    res = closed_loop(env, ctrl, eval_seeds(100), record=(0, 1, 2))
    eps = rollout_episodes(res, env.sim_cfg, source="rollout:cfgdp")  # episode dicts of `record`

The loop, per policy call (every `exec_steps` control steps: T_a for chunk execution, 1 for
ACT's temporal ensembling):
  1. the observation window of every environment (the last T_o frames; at the start the first
     frame is repeated: policies/executor.py, as PolicyRunner) goes to the controller
     in ONE batched call -> actions [N, n, 7] (joint units) and lambda [N];
  2. one jitted control step (vmapped over environments; MJX substeps in lax.fori_loop)
     runs n times and returns every step's observation and render inputs;
  3. the host renders (BatchRenderer, EGL) the frames the next window needs, for the
     environments that are not done, plus every frame of the `record`ed environments.
It stops once every environment is done (rest in the end-zone, or timeout) or at max_steps.

Initial conditions: rollout i starts from PRNGKey(seed_i), split exactly as the scripted demos
split theirs (sim/scripted.init_episode: pose key, demonstrator key). Three closed-loop sets
(SEED_SETS), each a range of 10,000,000 seeds, disjoint from each other and from the demos'
data.seed * 100000 + i for data.seed < 100 (all below 10,000,000): test (EVAL_SEED_BASE + i,
30,000,000 on: every reported number), selection (SELECTION_SEED_BASE + i: every choice, e.g.
the lambda schedule and the films' initial conditions) and dev (DEV_SEED_BASE + i: the former
test range, seen while the project was developed; for debugging only).
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import distributed, tasks
from cfgdp_jax.config import ConfigError
from cfgdp_jax.policies import api, executor
from cfgdp_jax.sim import scripted
from cfgdp_jax.sim.env import Env
from cfgdp_jax.sim.render import get_renderer
from cfgdp_jax.sim.spec import CAMERA_NAMES

# The test set: rollout i of a reported evaluation starts from PRNGKey(EVAL_SEED_BASE + i).
# Nothing is chosen or debugged on it.
EVAL_SEED_BASE = 30_000_000
# The selection set: initial conditions for choices made on rollouts (the lambda schedule, which
# ones the report's films show), disjoint from the demos (< 10_000_000) and from the test range
# above; never used for a reported metric.
SELECTION_SEED_BASE = 20_000_000
# The dev set: the test range of the project's first evaluations (10_000_000 + i), looked at
# while it was developed (the normaliser, DDIM, ACT's T_o, the control's design). Results
# recorded on it stay readable (`cfgdp eval --set dev`); for debugging, never reported.
DEV_SEED_BASE = 10_000_000
SEED_RANGE = 10_000_000  # each set's seeds lie in [base, base + SEED_RANGE)

# Per-frame traces kept for every environment (frame t = the observation at S_t = t): every key
# of the task's env.observe (qpos, qvel, timestep, done, success and the task's fields).


def eval_seeds(n: int, offset: int = EVAL_SEED_BASE) -> list[int]:
    """The integer seeds of n held-out initial conditions: offset, offset + 1, ..."""
    return [int(offset) + i for i in range(int(n))]


def selection_seeds(n: int) -> list[int]:
    """The integer seeds of n selection initial conditions (SELECTION_SEED_BASE + i)."""
    return eval_seeds(n, SELECTION_SEED_BASE)


# The closed-loop sets of initial conditions: every setting that is chosen (lambda schedule,
# checkpoint, variant) is chosen on `selection`; `test` only reports; `dev` is for debugging.
SEED_SETS = {"test": EVAL_SEED_BASE, "selection": SELECTION_SEED_BASE, "dev": DEV_SEED_BASE}


def seed_set(name: str, n: int) -> list[int]:
    """The first n seeds of the named set (SEED_SETS); n may not run past its range."""
    if name not in SEED_SETS:
        raise ValueError(f"seed set {name!r}: unknown (choose from {', '.join(SEED_SETS)})")
    if int(n) > SEED_RANGE:
        raise ValueError(f"seed set {name!r}: {n} seeds run past its range of {SEED_RANGE:_}")
    return eval_seeds(n, SEED_SETS[name])


def dataset_seeds(dataset) -> list[int]:
    """The simulator seeds of a dataset's episodes (meta.seed; episodes without one, e.g. a
    robot's recordings, have none)."""
    return [int(m["seed"]) for m in dataset.meta if "seed" in m]


def check_disjoint(sets: dict) -> None:
    """Raise ValueError naming the two sets and a shared seed when any two of the named
    integer seed collections overlap (demos, selection and test must be disjoint)."""
    names = list(sets)
    as_sets = {k: set(int(x) for x in v) for k, v in sets.items()}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = as_sets[a] & as_sets[b]
            if common:
                raise ValueError(f"initial conditions: the {a} and {b} sets share {len(common)} "
                                 f"seed(s), e.g. {min(common)}")


class Controller(NamedTuple):
    """What closed_loop drives. `act` is a host-side callable (it may call jitted functions):

    act(ctrl_state, window, t, key) -> (ctrl_state, actions float32 [N, n, 7] joint units,
                                        lam float32 [N])
    window: head, wrist uint8 [N, T_o, H, W, 3] (None if needs_images is False); qpos float32
    [N, T_o, 7]; timestep float32 [N, T_o]. t: the current control step (int). init(N, keys)
    -> ctrl_state, with keys the rollouts' PRNG keys [N, 2].
    """

    name: str
    obs_horizon: int
    exec_steps: int
    needs_images: bool
    init: Callable[[int, jax.Array], Any]
    act: Callable[..., tuple]


class RolloutResult(NamedTuple):
    """Traces of N closed-loop rollouts over S frames (frame t: the observation at S_t = t).

    traces: the env.observe arrays [N, S, ...] plus action float32 [N, S, 7] (commanded after
    observing frame t), lam float32 [N, S] (guidance factor that produced that action) and
    latency_ms float32 [N, S] (batched policy-call wall time at the steps it was called, else
    0). Values after an environment is done repeat its frozen final state.
    images: {i: {camera: uint8 [S, H, W, 3]}} (the simulator's cameras) for the recorded rollouts.
    """

    seeds: np.ndarray  # int64 [N]
    pose: np.ndarray  # float32 [N, 3] workpiece x (m), y (m), yaw (rad)
    traces: dict
    images: dict
    timing: dict  # wall seconds: policy_s, physics_s, render_s, total_s; calls


# ----------------------------------------------------------------------------------------------
# Jitted environment functions (cached per Env and chunk length)
# ----------------------------------------------------------------------------------------------

_JIT: dict = {}


def _snapshot(env: Env, state) -> dict:
    return {**env.observe(state), **{"render_" + k: v for k, v in env.render_inputs(state).items()}}


def _env_fns(env: Env):
    """(init(keys [N, 2], params: EnvParams [N]) -> (state, snap), step(state, actions [N, 7]) ->
    (state, snap)), jitted.

    One compiled control step serves every controller (chunks of T_a steps are T_a calls: the
    dispatch costs far less than the physics), so DP, CFG-DP and ACT share one compile."""
    hit = _JIT.get(id(env))
    if hit is not None and hit[0] is env:
        return hit[1]

    def init_one(k, params):
        k_pose, _ = jax.random.split(k)  # as sim/scripted.init_episode
        s = env.reset(k_pose, params)
        return s, _snapshot(env, s)

    def step(state, actions):
        s2 = jax.vmap(env.step)(state, actions)
        return s2, jax.vmap(lambda x: _snapshot(env, x))(s2)

    fns = (jax.jit(jax.vmap(init_one)), jax.jit(step))
    _JIT[id(env)] = (env, fns)  # keeps env alive so its id is not reused
    return fns


# ----------------------------------------------------------------------------------------------
# Controllers
# ----------------------------------------------------------------------------------------------


def check_simulator_features(run) -> None:
    """ConfigError, naming the run and what differs, unless the run's training data have the
    simulator's features (its joints, actions, cameras and image sizes at the run's sim.*, and
    its control rate): the closed loop drives the simulated robot."""
    from cfgdp_jax.data.features import config_features

    diff = api.run_features(run).differences(config_features(run.cfg))
    if diff:
        raise ConfigError(f"{run.path}: trained on another robot's data ({'; '.join(diff)}; 'here' the "
                          f"run, 'there' the simulator): the closed loop in the simulator needs the "
                          f"simulator's features; serve this run to its robot (cfgdp serve)")


def policy_controller(run) -> Controller:
    """A trained policy (policies/api.LoadedRun) as a Controller: its execution over the N
    environments (policies/executor.make_step, whatever the run's execution mode: T_a actions a
    call for chunk execution, 1 for temporal ensembling), sampling with the run's guidance
    (run.guidance, an argument of the shared jitted function: runs that differ only in guidance
    values compile once) and returning the lambda the sampler used (0 for DP and ACT, which are
    unguided; 1 for cfgdp-nocfg).
    A run trained on another robot's data (features other than the simulator's) is refused
    (check_simulator_features).
    """
    check_simulator_features(run)
    pol = run.policy
    step = api.batched_step(run)

    def act(state, window, t, key):
        state, actions, lam = step.act(run.params, window, state, key, run.guidance)
        return state, np.asarray(actions), np.asarray(lam)

    return Controller(pol.name, pol.obs_horizon, step.exec_steps, True, lambda n, keys: step.init(n), act)


def scripted_controller(env: Env, exec_steps: int = 8, obs_horizon: int = 2) -> Controller:
    """The scripted demonstrator replayed inside the closed loop (validates the loop: from the
    same PRNGKey it must reproduce the scripted demo and succeed). Its plan comes from the
    rollout key exactly as sim/scripted.init_episode draws it; it ignores the images."""
    demo = tasks.of(env.sim_cfg).make_demo(env.sim_cfg)

    @jax.jit
    def plans(keys):
        def one(k):
            k_pose, k_demo = jax.random.split(k)
            return demo.plan(env.sample_pose(k_pose), k_demo)

        return jax.vmap(one)(keys)

    @jax.jit
    def actions(plan, t0):
        ts = t0 + jnp.arange(exec_steps)
        return jax.vmap(lambda p: jax.vmap(lambda t: demo.action(p, t))(ts))(plan)

    def act(plan, window, t, key):
        a = np.asarray(actions(plan, jnp.int32(t)))
        return plan, a, np.zeros(a.shape[0], np.float32)

    return Controller("scripted", obs_horizon, exec_steps, False, lambda n, keys: plans(keys), act)


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


def closed_loop(env: Env, ctrl: Controller, seeds: Sequence[int], *, max_steps: int | None = None,
                record: Sequence[int] = (), key: jax.Array | None = None, env_params=None,
                progress: bool = False, desc: str = "rollout", spread: bool = False) -> RolloutResult:
    """Roll `ctrl` out from the initial conditions PRNGKey(seed) for `seeds` (N rollouts, all
    vmapped together). Returns a RolloutResult over S = min(max_steps, last done step) + 1
    frames. `record`: rollout indices whose every frame is rendered (for MCAP / MP4).
    `key`: sampling key of the policy (call c uses fold_in(key, c)). env_params: the rollouts'
    task settings (the env's default_params type, e.g. tasks/screw/env.EnvParams, with a
    leading axis N, e.g. a clock perturbation that differs across them: traced, so it compiles
    nothing new; default: the env's own).
    spread: with several processes (cfgdp_jax/distributed.py; every process calls this alike),
    each steps the physics and renders for a contiguous share of the rollouts, and before each
    policy call the observation windows of all N are gathered, so every process samples the
    whole batch as one process would (a rollout does not depend on the batch it is in); every
    process returns the whole result (its timing is its own)."""
    seeds = np.asarray([int(s) for s in seeds], np.int64)
    N_all = len(seeds)
    spread = spread and distributed.process_count() > 1
    if spread and N_all < distributed.process_count():
        raise ValueError(f"closed_loop: {N_all} rollouts for {distributed.process_count()} processes")
    shares = np.array_split(np.arange(N_all), distributed.process_count() if spread else 1)
    mine = shares[distributed.process_index() if spread else 0]

    def gather(x):  # [len(mine), ...] of this process -> [N_all, ...] of all, in rollout order
        if not spread:
            return x
        x = np.asarray(x)
        width = max(len(sh) for sh in shares)
        pad = np.zeros((width - len(x), *x.shape[1:]), x.dtype)
        g = distributed.allgather(np.concatenate([x, pad]))
        return np.concatenate([g[p, :len(sh)] for p, sh in enumerate(shares)])

    keys_all = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds]) if spread else None
    record_all = sorted({int(i) for i in record if 0 <= int(i) < N_all})
    record = [i - int(mine[0]) for i in record_all if i in set(mine.tolist())] if spread else record
    seeds_all, seeds = seeds, seeds[mine]
    N = len(seeds)
    if N == 0:
        raise ValueError("closed_loop: no seeds")
    max_steps = int(max_steps or env.sim_cfg.max_steps)
    n, T_o = int(ctrl.exec_steps), int(ctrl.obs_horizon)
    if n < 1 or T_o < 1:
        raise ValueError(f"controller {ctrl.name}: exec_steps={n}, obs_horizon={T_o} must be >= 1")
    record = sorted({int(i) for i in record if 0 <= int(i) < N})
    key = jax.random.PRNGKey(0) if key is None else key
    init, step = _env_fns(env)
    H, W = env.sim_cfg.image_height, env.sim_cfg.image_width
    renderer = get_renderer(env.mj_model, H, W) if (ctrl.needs_images or record) else None
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    timing = {"policy_s": 0.0, "physics_s": 0.0, "render_s": 0.0, "calls": 0}
    t_start = time.perf_counter()

    if spread and env_params is not None:
        if any(np.shape(x)[:1] != (N_all,) for x in jax.tree_util.tree_leaves(env_params)):
            raise ValueError(f"closed_loop: env_params need a leading axis of {N_all} (one per seed)")
        env_params = jax.tree.map(lambda x: x[mine], env_params)  # this process's rollouts
    if env_params is None:
        env_params = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + jnp.shape(x)), env.default_params)
    elif any(np.shape(x)[:1] != (N,) for x in jax.tree_util.tree_leaves(env_params)):
        raise ValueError(f"closed_loop: env_params need a leading axis of {N} (one per seed)")
    state, snap0 = init(keys, env_params)
    snap0 = jax.device_get(snap0)
    fields = [k for k in snap0 if not k.startswith("render_")]
    frames = [{k: np.asarray(snap0[k]) for k in fields}]  # one dict [N, ...] per frame
    render_in = [{k: np.asarray(snap0["render_" + k]) for k in ("qpos", "mocap_pos", "mocap_quat")}]
    actions_l, lam_l, lat_l = [], [], []
    rec_imgs = {i: {c: [] for c in CAMERA_NAMES} for i in record}
    all_rows = np.arange(N)

    def render_frame(fi: int, prev: dict | None, live: np.ndarray) -> dict | None:
        rows = all_rows[live]
        if renderer is None:
            return None
        t0 = time.perf_counter()
        img = ({c: np.zeros((N, H, W, 3), np.uint8) for c in CAMERA_NAMES} if prev is None
               else {c: prev[c].copy() for c in prev})
        need = rows if ctrl.needs_images else np.asarray([r for r in rows if r in rec_imgs], np.int64)
        need = np.union1d(need, np.asarray(record, np.int64)).astype(np.int64)
        if need.size:
            out = renderer.render({k: v[need] for k, v in render_in[fi].items()})
            for c in CAMERA_NAMES:
                img[c][need] = out[c]
        for i in record:
            for c in CAMERA_NAMES:
                rec_imgs[i][c].append(img[c][i].copy())
        timing["render_s"] += time.perf_counter() - t0
        return img

    cur = render_frame(0, None, np.ones(N, bool))
    hist = [cur]  # the rendered frames the next window needs, the last one frame t
    bar = None
    if progress:
        from cfgdp_jax.progress import Progress
        bar = Progress(total=max_steps, desc=desc, file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
    ctrl_state = ctrl.init(N_all, keys_all) if spread else ctrl.init(N, keys)
    t = 0
    calls = 0
    while t < max_steps:
        done_now = gather(np.asarray(frames[t]["done"], bool))
        if done_now.all():
            break
        # 1. the observation window: frames t - T_o + 1 .. t (clipped at 0; policies/executor.py)
        window = {k: v.astype(np.float32) for k, v in
                  executor.stack_window(frames, T_o, ("qpos", "timestep"), axis=1).items()}
        if ctrl.needs_images:
            window.update(executor.stack_window(hist, T_o, CAMERA_NAMES, axis=1))
        if spread:
            window = {k: gather(v) for k, v in window.items()}
        t0 = time.perf_counter()
        ctrl_state, acts, lam = ctrl.act(ctrl_state, window, t, jax.random.fold_in(key, calls))
        acts = np.asarray(acts, np.float32)
        lat = (time.perf_counter() - t0) * 1e3
        timing["policy_s"] += lat / 1e3
        calls += 1
        if acts.shape != (N_all, n, acts.shape[-1]):
            raise ValueError(f"controller {ctrl.name}: returned actions {acts.shape}, expected [{N_all}, {n}, 7]")
        if spread:
            acts, lam = acts[mine], np.asarray(lam)[mine]
        # 2. n control steps of all environments
        t0 = time.perf_counter()
        for j in range(n):
            state, snap = step(state, jnp.asarray(acts[:, j]))
            snap = jax.device_get(snap)
            actions_l.append(acts[:, j])
            lam_l.append(np.asarray(lam, np.float32))
            lat_l.append(np.full(N, lat if j == 0 else 0.0, np.float32))
            frames.append({k: np.asarray(snap[k]) for k in fields})
            render_in.append({k: np.asarray(snap["render_" + k]) for k in ("qpos", "mocap_pos", "mocap_quat")})
        timing["physics_s"] += time.perf_counter() - t0
        # 3. render what the next window needs (live envs) and the recorded envs' frames
        for j in range(n):
            fi = t + 1 + j
            if fi > t + n - T_o and ctrl.needs_images:
                live = ~np.asarray(frames[fi - 1]["done"], bool)  # done envs keep their last image
                cur = render_frame(fi, cur, live)
                hist = (hist + [cur])[-T_o:]
            elif record:
                render_frame(fi, cur, np.zeros(N, bool))
        t += n
        if bar is not None:
            bar.update(min(n, max_steps - bar.n))
            bar.set_postfix(done=f"{int(np.sum(frames[t]['done']))}/{N}")
    if bar is not None:
        bar.close()
    S = min(t, max_steps) + 1
    frames = frames[:S]
    traces = {k: np.stack([f[k] for f in frames], 1) for k in fields}
    pad = S - len(actions_l)
    last = actions_l[-1] if actions_l else np.zeros((N, 7), np.float32)
    # the final frame has no action of its own: it repeats the last command (hold)
    traces["action"] = np.stack((actions_l + [last] * pad)[:S], 1).astype(np.float32)
    zeros = np.zeros(N, np.float32)
    traces["lam"] = np.stack((lam_l + [lam_l[-1] if lam_l else zeros] * pad)[:S], 1).astype(np.float32)
    traces["latency_ms"] = np.stack((lat_l + [zeros] * pad)[:S], 1).astype(np.float32)
    images = {i: {c: np.stack(v[c][:S]) for c in v} for i, v in rec_imgs.items()}
    pose = np.asarray(jax.device_get(state.pose), np.float32)
    timing["calls"] = calls
    timing["total_s"] = time.perf_counter() - t_start
    if spread:  # every process: the whole result
        traces = {k: gather(v) for k, v in traces.items()}
        pose = gather(pose)
        local = {i + int(mine[0]): v for i, v in images.items()}
        frame = (S, H, W, 3)
        images = {i: {c: distributed.allgather(local[i][c] if i in local else np.zeros(frame, np.uint8))[
            next(p for p, sh in enumerate(shares) if i in sh)] for c in CAMERA_NAMES} for i in record_all}
        seeds = seeds_all
    return RolloutResult(seeds, pose, traces, images, timing)


def rollout_metrics_of(res: RolloutResult, sim_cfg, max_steps: int | None = None):
    """The per-rollout results of a RolloutResult (its task's outcomes: arrays [N] by name;
    the screwing task's: tasks/screw/metrics.RolloutMetrics)."""
    return tasks.of(sim_cfg).outcomes(res.traces, sim_cfg, int(max_steps or sim_cfg.max_steps))


def episode_end(res: RolloutResult, i: int) -> int:
    """Number of frames of rollout i: up to and including the first `done` frame."""
    return scripted.episode_end(res.traces["done"][i])


def rollout_episodes(res: RolloutResult, sim_cfg, *, source: str, split: str = "eval") -> list[dict]:
    """Episode dicts (data/episode.py, with `policy`) of the recorded rollouts, cut after the
    first done frame like the scripted demos (sim/scripted.cut_episode)."""
    eps = []
    tr = res.traces
    scene_fields = tasks.of(sim_cfg).scene_names
    for i, imgs in res.images.items():
        ep = scripted.cut_episode(tr, i, sim_cfg, seed=int(res.seeds[i]), source=source, split=split,
                                     pose=res.pose[i])
        T = ep["meta"]["length"]
        if "rested" in tr:  # ended by the task's rule, not by the timeout
            ep["meta"]["rested"] = bool(tr["rested"][i, T - 1])
        ep.update({c: imgs[c][:T] for c in CAMERA_NAMES})
        ep["policy"] = {"lambda": tr["lam"][i, :T], "latency_ms": tr["latency_ms"][i, :T]}
        if scene_fields:
            ep["scene"] = {k: tr[k][i, :T] for k in scene_fields}
        eps.append(ep)
    return eps
