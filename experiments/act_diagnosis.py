"""Why ACT does not grasp: a diagnosis from trained runs and their evaluations (docs/act.md).

    python experiments/act_diagnosis.py --data data/screw --out /tmp/act-diagnosis \
        --runs runs/act-cpu-seed0 runs/dp-cpu-seed0 runs/cfgdp-nocfg-cpu-seed0 \
        --evals runs/act-cpu-seed0/eval runs/dp-cpu-seed0/eval

(a) Teacher-forced action error along the validation demos: at every frame the policy's chunk
    from the demo's own observation window (T_o frames, the first frame repeated at the start)
    against the demo's actions, per demonstrator segment (reach, descend, close, screw, retract,
    rest; reconstructed from each episode's seed by the demonstrator's plan). Errors in joint
    units: the first executed action (index T_o - 1) and the mean over the T_a = 8 executed
    steps; the hand joint separately (m). Also the actions that ensembling with k = 0.01 and
    k = 1/16 makes of the SAME per-frame chunks, and chunked execution (a chunk every 8
    frames), replayed along the demo; and at the look-alike states (the hand open above the
    handle before the descent, during and after the lift) the grip-site displacement the chunk
    commands against the demo's (`aliasing_probe`).
(b) Closed-loop traces of the first grasp attempt, from evaluations' traces.npz: the grip
    site (MuJoCo forward kinematics of qpos with the task's model) against the handle's grip
    point of each rollout's workpiece pose: the closest approach in the first 150 steps, its
    height above the handle, when the hand is first commanded to close and where the grip site
    is then, and whether it grasps.
Reads only: the dataset's existing cache (never writes next to the data), checkpoints and
traces. Writes --out/diagnosis.json.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from cfgdp_jax.runtime import setup_environment

setup_environment()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.data import dataset as dataset_lib  # noqa: E402
from cfgdp_jax.policies import api  # noqa: E402
from cfgdp_jax.policies import normalizer as nz  # noqa: E402
from cfgdp_jax.tasks.screw import demonstrator, scene  # noqa: E402

# demonstrator segments (plan_demo's order for K = 2): reach, pause, descend, pause, close,
# pause, 4 strokes, open, pause, lift, pause, move, rest
SEGMENT_PHASE = ["reach", "reach", "descend", "descend", "close"]
PHASE_NAMES = ("reach", "descend", "close", "screw", "retract", "rest")
T_A = 8


def segment_phases(cycles: int) -> list[str]:
    return SEGMENT_PHASE + ["screw"] * (1 + 2 * cycles) + ["retract"] * 5 + ["rest"]


def load_cached_dataset(directory: Path):
    """The dataset from its existing cache only (load_dataset would write a missing one)."""
    files = dataset_lib.episode_files(directory)
    path = directory / dataset_lib.CACHE_DIRNAME / f"dataset-{dataset_lib._cache_key(files)}.npz"
    loaded = dataset_lib._load_cache(path)
    if loaded is None:
        sys.exit(f"{path}: no valid cache; load the dataset once with cfgdp first")
    return loaded[0]


def workpiece_pose(meta) -> np.ndarray:
    p = meta["workpiece_pose"]
    return np.asarray([p["x"], p["y"], p["yaw"]], np.float32)


def demo_phases(ds, sim_cfg) -> np.ndarray:
    """Per-frame fine phase index (PHASE_NAMES) from each episode's demonstrator plan."""
    demo = demonstrator.make_demo(sim_cfg)
    names = segment_phases(sim_cfg.cycles)
    out = np.zeros(ds.num_frames, np.int32)
    max_dev = 0.0
    for e in range(ds.num_episodes):
        sl = ds.episode_slice(e)
        meta = ds.meta[e]
        k_pose, k_demo = jax.random.split(jax.random.PRNGKey(int(meta["seed"])))
        pose = jnp.asarray(workpiece_pose(meta), jnp.float32)
        plan = demo.plan(pose, k_demo)
        t = np.arange(sl.stop - sl.start)
        seg = np.minimum(np.searchsorted(np.asarray(plan.seg_end), t, side="right"), len(names) - 1)
        out[sl] = [PHASE_NAMES.index(names[s]) for s in seg]
        acts = np.asarray(jax.vmap(lambda tt: demo.action(plan, tt))(jnp.asarray(t)))
        max_dev = max(max_dev, float(np.abs(acts - ds.action[sl]).max()))
    return out, max_dev


def chunks_along_demos(run, ds, episodes, batch=128):
    """Per frame of `episodes`: the run's chunk [K, 7] (joint units) from the demo's window."""
    pol, norm = run.policy, run.normalizer
    t_o = pol.obs_horizon
    rows = []
    for e in episodes:
        sl = ds.episode_slice(e)
        for i in range(sl.stop - sl.start):
            rows.append([sl.start + max(0, i - t_o + 1 + j) for j in range(t_o)])
    rows = np.asarray(rows)

    @jax.jit
    def f(params, w, key):
        c, _ = pol.sample(params, nz.normalize_batch(norm, w), key, run.guidance)
        return nz.unnormalize_action(norm, c)

    out = []
    key = jax.random.PRNGKey(0)
    for b0 in range(0, len(rows), batch):
        r = rows[b0:b0 + batch]
        n = len(r)
        if n < batch:  # keep one compiled shape
            r = np.concatenate([r, np.repeat(r[-1:], batch - n, 0)])
        w = {"head": ds.head[r], "wrist": ds.wrist[r], "qpos": ds.qpos[r],
             "timestep": ds.timestep[r].astype(np.float32)}
        out.append(np.asarray(f(run.params, w, jax.random.fold_in(key, b0)))[:n])
    return np.concatenate(out)  # [frames, K, 7]


def replay_executions(chunks, lengths, t0, k_values):
    """Actions executed along each demo when the per-frame chunks (current-frame index t0) are
    run (i) with temporal ensembling for each k, (ii) chunked (a chunk every T_A frames).
    Returns {name: actions [frames, 7]}."""
    out = {f"ensemble k={k:g}": [] for k in k_values}
    out["chunked T_a=8"] = []
    start = 0
    for n in lengths:
        c = chunks[start:start + n, t0:]  # [n, K', 7] from the current frame on
        kk = c.shape[1]
        for k in k_values:
            acts = np.zeros((n, 7))
            for t in range(n):
                ages = np.arange(max(0, t - kk + 1), t + 1)  # chunks predicted at t' covering t
                w = np.exp(-k * np.arange(len(ages)))  # oldest first
                acts[t] = (w[:, None] * c[ages, t - ages]).sum(0) / w.sum()
            out[f"ensemble k={k:g}"].append(acts)
        acts = np.zeros((n, 7))
        for t in range(n):
            q = (t // T_A) * T_A
            acts[t] = c[q, t - q]
        out["chunked T_a=8"].append(acts)
        start += n
    return {k: np.concatenate(v) for k, v in out.items()}


def teacher_forced(run, ds, val, phases):
    chunks = chunks_along_demos(run, ds, val)
    t0 = run.policy.obs_horizon - 1
    frames = np.concatenate([np.arange(ds.episode_slice(e).start, ds.episode_slice(e).stop) for e in val])
    ends = np.concatenate([np.full(ds.episode_slice(e).stop - ds.episode_slice(e).start,
                                   ds.episode_slice(e).stop - 1) for e in val])
    fut = np.minimum(frames[:, None] + np.arange(T_A)[None], ends[:, None])
    target = ds.action[fut]  # [F, T_A, 7], the last action repeated past the end
    pred = chunks[:, t0:t0 + T_A]
    err = np.abs(pred - target)
    ph = phases[frames]
    res = {}
    for i, name in enumerate(PHASE_NAMES):
        m = ph == i
        if not m.any():
            continue
        res[name] = {"frames": int(m.sum()),
                     "arm_first_rad": float(err[m, 0, :6].mean()),
                     "arm_8_rad": float(err[m, :, :6].mean()),
                     "hand_first_mm": float(1e3 * err[m, 0, 6].mean()),
                     "hand_8_mm": float(1e3 * err[m, :, 6].mean())}
    res["all"] = {"frames": int(len(frames)), "arm_first_rad": float(err[:, 0, :6].mean()),
                  "arm_8_rad": float(err[:, :, :6].mean()), "hand_first_mm": float(1e3 * err[:, 0, 6].mean()),
                  "hand_8_mm": float(1e3 * err[:, :, 6].mean())}
    # close phase: does the chunk command the grip to close? (demo: 0 -> 25 mm)
    m = ph == PHASE_NAMES.index("close")
    res["close_hand_pred_vs_demo_mm"] = [float(1e3 * pred[m, 0, 6].mean()), float(1e3 * target[m, 0, 6].mean())]
    lengths = [ds.episode_slice(e).stop - ds.episode_slice(e).start for e in val]
    execs = replay_executions(chunks, lengths, t0, (0.01, 1.0 / 16))
    res["executed"] = {}
    for name, acts in execs.items():
        e = np.abs(acts - ds.action[frames])
        res["executed"][name] = {p: {"arm_rad": float(e[ph == i, :6].mean()), "hand_mm": float(1e3 * e[ph == i, 6].mean())}
                                 for i, p in enumerate(PHASE_NAMES) if (ph == i).any()}
        res["executed"][name]["all"] = {"arm_rad": float(e[:, :6].mean()), "hand_mm": float(1e3 * e[:, 6].mean())}
    return res, chunks


def aliasing_probe(run, ds, val, sim_cfg, horizon=T_A):
    """At the two look-alike states of the demos, the hand open above the handle before the
    descent (pre-grasp: the last reach frame to the first descend frame) and after the lift
    (the last lift frame to the first move frame): the grip-site displacement over `horizon`
    steps that the policy's chunk commands (forward kinematics of chunk[T_o - 1 + horizon - 1]
    minus that of the current qpos) against the demo's. Returns medians (mm) of the downward
    and the horizontal displacement."""
    demo = demonstrator.make_demo(sim_cfg)
    rows, kind = [], []
    for e in val:
        sl = ds.episode_slice(e)
        k_pose, k_demo = jax.random.split(jax.random.PRNGKey(int(ds.meta[e]["seed"])))
        plan = demo.plan(jnp.asarray(workpiece_pose(ds.meta[e])), k_demo)
        ends = np.asarray(plan.seg_end)
        n = sl.stop - sl.start
        pre = range(int(math.floor(ends[0])), int(math.ceil(ends[1])) + 2)  # reach end .. descend start
        lift = range(int(math.ceil(ends[-5])), int(math.floor(ends[-4])))  # during the lift
        post = range(int(math.floor(ends[-4])), int(math.ceil(ends[-3])) + 2)  # lift end .. move start
        for name, frames in (("pre_grasp", pre), ("lifting", lift), ("after_lift", post)):
            for t in frames:
                if 0 <= t < n - horizon:
                    rows.append(sl.start + t)
                    kind.append(name)
    rows, kind = np.asarray(rows), np.asarray(kind)
    sub = [ds.episode_slice(e) for e in val]
    t_o = run.policy.obs_horizon
    win = np.stack([np.maximum(rows - t_o + 1 + j, [next(s.start for s in sub if s.start <= r < s.stop) for r in rows])
                    for j in range(t_o)], 1)
    w = {"head": ds.head[win], "wrist": ds.wrist[win], "qpos": ds.qpos[win], "timestep": ds.timestep[win].astype(np.float32)}
    c, _ = run.policy.sample(run.params, nz.normalize_batch(run.normalizer, w), jax.random.PRNGKey(0), run.guidance)
    c = np.asarray(nz.unnormalize_action(run.normalizer, c))
    now = grip_positions(sim_cfg, ds.qpos[rows])
    pred = grip_positions(sim_cfg, c[:, t_o - 1 + horizon - 1]) - now
    demo_d = grip_positions(sim_cfg, ds.action[rows + horizon - 1]) - now
    out = {}
    for name in ("pre_grasp", "lifting", "after_lift"):
        m = kind == name
        f = lambda d: [float(1e3 * np.median(-d[m, 2])), float(1e3 * np.median(np.linalg.norm(d[m, :2], axis=-1)))]  # noqa: E731
        out[name] = {"frames": int(m.sum()), "policy_down_horiz_mm": f(pred), "demo_down_horiz_mm": f(demo_d),
                     "policy_down_gt_20mm": int((-pred[m, 2] > 0.02).sum()),
                     "policy_horiz_gt_20mm": int((np.linalg.norm(pred[m, :2], axis=-1) > 0.02).sum())}
    return out


# ----------------------------------------------------------------------------------------------
# (b) closed-loop traces
# ----------------------------------------------------------------------------------------------


def grip_positions(sim_cfg, qpos):
    """World grip-site positions [..., 3] for arm+hand qpos [..., 7] (MuJoCo kinematics)."""
    import mujoco

    model = scene.load_model(sim_cfg)
    data = mujoco.MjData(model)
    from cfgdp_jax.sim.spec import JOINT_NAMES
    adr = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in JOINT_NAMES]
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "grip")
    flat = qpos.reshape(-1, 7)
    out = np.zeros((len(flat), 3))
    for i, q in enumerate(flat):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        out[i] = data.site_xpos[site]
    return out.reshape(qpos.shape[:-1] + (3,))


def first_attempts(traces_path, sim_cfg, window=150):
    z = np.load(traces_path)
    qpos, act, grasped = z["qpos"][:, :window], z["action"][:, :window], z["grasped"][:, :window]
    pose = z["pose"]
    n = len(qpos)
    grasp_pt, _ = demonstrator.handle_grip_pose(jnp.asarray(pose), jnp.zeros(n))
    grasp_pt = np.asarray(grasp_pt)  # [N, 3] the handle grip point at wrench angle 0
    grip = grip_positions(sim_cfg, qpos)  # [N, S, 3]
    d = grip - grasp_pt[:, None]
    dist = np.linalg.norm(d, axis=-1)
    half = 0.5 * (scene.HAND_OPEN + scene.HAND_CLOSED)
    rows = []
    for i in range(n):
        s = min(window, int(z["episode_length"][i]) if "episode_length" in z.files else window)
        j = int(np.argmin(dist[i, :s]))
        close = np.flatnonzero(act[i, :s, 6] > half)
        c = int(close[0]) if close.size else -1
        rows.append({"min_dist_mm": 1e3 * dist[i, j], "min_dist_step": j, "height_at_min_mm": 1e3 * d[i, j, 2],
                     "horiz_at_min_mm": 1e3 * float(np.linalg.norm(d[i, j, :2])),
                     "close_step": c, "dist_at_close_mm": 1e3 * dist[i, c] if c >= 0 else math.nan,
                     "height_at_close_mm": 1e3 * d[i, c, 2] if c >= 0 else math.nan,
                     "grasped": bool(grasped[i, :s].any()),
                     "max_hand_cmd_mm": 1e3 * float(act[i, :s, 6].max())})
    def med(key, sel=None):
        v = np.asarray([r[key] for r in rows if (sel is None or sel(r))], float)
        v = v[np.isfinite(v)]
        return None if not v.size else [float(np.percentile(v, 25)), float(np.median(v)), float(np.percentile(v, 75))]
    j = np.asarray([r["min_dist_step"] for r in rows])
    off = d[np.arange(n), j]  # grip site - grip point at the closest approach [N, 3]
    at = grip[np.arange(n), j]
    fit = {}
    for a, name in enumerate("xy"):  # does the closest point follow the workpiece?
        slope = np.polyfit(grasp_pt[:, a], at[:, a], 1)[0]
        fit[name] = [float(slope), float(np.corrcoef(grasp_pt[:, a], at[:, a])[0, 1])]
    traj = {int(t): {"above_mm": float(1e3 * np.median(d[:, t, 2])),
                     "beside_mm": float(1e3 * np.median(np.linalg.norm(d[:, t, :2], axis=-1))),
                     "in_end_zone": int(z["in_end_zone"][:, t].sum()), "grasped": int(grasped[:, t].sum())}
            for t in range(0, min(window, qpos.shape[1]), 10)}
    summary = {
        "mean_offset_at_closest_mm": [float(v) for v in 1e3 * off.mean(0)],
        "sd_offset_at_closest_mm": [float(v) for v in 1e3 * off.std(0)],
        "closest_vs_handle_slope_r": fit,
        "median_trajectory": traj,
        "rollouts": n,
        "grasped": int(sum(r["grasped"] for r in rows)),
        "closes_hand": int(sum(r["close_step"] >= 0 for r in rows)),
        "min_dist_mm_q25_med_q75": med("min_dist_mm"),
        "height_at_min_mm": med("height_at_min_mm"),
        "horiz_at_min_mm": med("horiz_at_min_mm"),
        "min_dist_step": med("min_dist_step"),
        "within_20mm": int(sum(r["min_dist_mm"] < 20 for r in rows)),
        "within_40mm": int(sum(r["min_dist_mm"] < 40 for r in rows)),
        "close_step": med("close_step", lambda r: r["close_step"] >= 0),
        "dist_at_close_mm": med("dist_at_close_mm", lambda r: r["close_step"] >= 0),
        "height_at_close_mm": med("height_at_close_mm", lambda r: r["close_step"] >= 0),
        "max_hand_cmd_mm": med("max_hand_cmd_mm"),
    }
    return summary, rows


def demo_reference(ds, sim_cfg, episodes):
    """The same numbers for the demos themselves (grip site vs handle, when the hand closes)."""
    demo_close, demo_height = [], []
    for e in episodes:
        sl = ds.episode_slice(e)
        act = ds.action[sl]
        c = int(np.flatnonzero(act[:, 6] > 0.5 * (scene.HAND_OPEN + scene.HAND_CLOSED))[0])
        pose = workpiece_pose(ds.meta[e])
        gp, _ = demonstrator.handle_grip_pose(jnp.asarray(pose), jnp.float32(0.0))
        g = grip_positions(sim_cfg, ds.qpos[sl][c])
        demo_close.append(c)
        demo_height.append(1e3 * (g[2] - float(gp[2])))
    return {"close_step_q25_med_q75": [float(np.percentile(demo_close, q)) for q in (25, 50, 75)],
            "height_at_close_mm_med": float(np.median(demo_height))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--runs", nargs="+", required=True)
    p.add_argument("--evals", nargs="*", default=[], help="evaluation directories (traces.npz)")
    p.add_argument("--out", required=True)
    p.add_argument("--max-val", type=int, default=40, help="validation episodes used (a)")
    p.add_argument("--probe-only", action="store_true", help="only the look-alike-state probe of (a)")
    p.add_argument("--evals-only", action="store_true", help="only (b), the evaluations' traces")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_cached_dataset(Path(a.data))
    first = api.load_run(a.runs[0])
    sim_cfg = first.cfg.sim
    phases, dev = demo_phases(ds, sim_cfg)
    val = ds.val_episodes()[:a.max_val]
    report = {"plan_vs_recorded_action_max_abs": dev, "val_episodes": len(val),
              "phase_frames": {n: int((phases[np.concatenate([np.arange(ds.episode_slice(e).start, ds.episode_slice(e).stop) for e in val])] == i).sum())
                               for i, n in enumerate(PHASE_NAMES)},
              "teacher_forced": {}, "closed_loop": {}}
    print(f"plan reconstruction: max |plan action - recorded action| = {dev:.2e}", flush=True)
    report["aliasing_probe"] = {}
    for r in ([] if a.evals_only else a.runs):
        run = api.load_run(r)
        report["aliasing_probe"][Path(r).name] = aliasing_probe(run, ds, val, sim_cfg)
        print(Path(r).name, "probe", json.dumps(report["aliasing_probe"][Path(r).name]), flush=True)
        if a.probe_only:
            continue
        res, _ = teacher_forced(run, ds, val, phases)
        report["teacher_forced"][Path(r).name] = res
        print(Path(r).name, json.dumps({k: v for k, v in res.items() if k != "executed"}), flush=True)
        print("  executed:", json.dumps(res["executed"]), flush=True)
    if not a.probe_only:
        report["demo_reference"] = demo_reference(ds, sim_cfg, val)
    for ev in ([] if a.probe_only else a.evals):
        s, rows = first_attempts(Path(ev) / "traces.npz", sim_cfg)
        report["closed_loop"][str(ev)] = s
        print(ev, json.dumps(s), flush=True)
    fileio.write_json_atomic(out / "diagnosis.json", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
