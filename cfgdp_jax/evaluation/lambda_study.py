"""`cfgdp lambda-study`: the paper's guidance schedule over a grid of its settings, in closed
loop on the SELECTION initial conditions and by validation MSE (docs/evaluation.md).

    cfgdp lambda-study --run runs/cfgdp-cpu-seed0 --data data/screw [--episodes 30]

The paper's formula, lambda(S_t) = lambda_max * sigmoid((S_t - S_t0) / tau) (eq. 2: tau = 1 and
S_t0 = the mean episode length), over
  S_t0 in {0, the earliest cycle-1 end, the mean cycle-1 end, the mean last-cycle end, the mean
           episode length} (from the TRAIN demos; a cycle "ends" at the frame its count is
           made, the tightening stroke passing 45 deg),
  tau in {1, 5, 10, 20} steps, lambda_max in {0.5, 1, 1.1, 1.5, 2, 3};
plus the reading where S_t is the normalised count S_t / L (L the mean episode length) with
S_t0 = 1 and tau = 1 in those units (= S_t0 = L, tau = L in steps), and the constant lambda_max.

Closed loop: every setting from the same `--episodes` selection initial conditions
(PRNGKey(20_000_000 + i)), all settings' environments batched into closed loops of at most
`--batch-envs` environments, one compile for the whole grid: the settings are arrays, one
entry per environment, so nothing is reloaded or recompiled per setting. Validation MSE of the
executed actions (the paper's Fig. 6 metric) for every setting, with the same sampling keys
for all settings (common random numbers). Resumable: study.json is rewritten after every
closed-loop batch and a rerun continues with the settings not yet done.

The cycle ends and decisions are the task's (Task.decision_steps: for the screwing task the
first frame the handle is held and the strokes' counts, for the press task the first touch of
the cap and the presses' counts).

Dynamic or constant-like: each setting's lambda at the task's decisions in S_t (the train
demos' mean first decision, e.g. the grasp, and their mean cycle ends; `decision_steps`). A
schedule counts as dynamic only if lambda at the first decision (the grasp) is at most
DYNAMIC_FRACTION x lambda_max; otherwise it is constant-like, however its
formula reads: the schedule S_t0 = 0, tau = 1 is lambda_max / 2 at S_t = 0 and lambda_max from a
few steps on, so every decision is taken at lambda_max (`classify_schedule`).

Several processes (cfgdp_jax/distributed.py; `cfgdp lambda-study --processes N`, or SLURM):
process p takes every P-th closed-loop batch (the same batches, seeds and sampling key as one
process) and a contiguous share of the settings' validation MSE; the results are gathered
after every round of P batches and process 0 writes the files. study.json is the one process's.

Writes RUN/lambda_study/ (or --out): study.json, heatmap.png (success and MSE per S_t0 panel,
tau x lambda_max), table.md.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import distributed, fileio, tasks
from cfgdp_jax.config import ConfigError
from cfgdp_jax.diffusion.guidance import Guidance
from cfgdp_jax.evaluation import closed_loop, metrics
from cfgdp_jax.evaluation.ablate_lambda import validation_windows
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.policies.executor import executed_slice
from cfgdp_jax.sim.scripted import cached_env

_log = logging.getLogger(__name__)

STUDY_VERSION = 1
LAMBDA_MAX = (0.5, 1.0, 1.1, 1.5, 2.0, 3.0)
TAUS = (1.0, 5.0, 10.0, 20.0)
S_T0_NAMES = ("zero", "earliest cycle-1 end", "mean cycle-1 end", "mean last-cycle end", "mean episode length")


class Settings(NamedTuple):
    """P guidance settings as arrays [P] (one per setting; broadcast to environments)."""

    label: list  # str [P]
    family: list  # "sigmoid" | "normalised" | "constant"
    lambda_max: np.ndarray
    s_t0: np.ndarray  # steps
    tau: np.ndarray  # steps
    constant: np.ndarray  # bool


def task_decisions(dataset, required_cycles: int):
    """(task, [(first, cycle_ends, length)] per train episode): the dataset's task's
    Task.decision_steps of each train episode (ConfigError for a task that declares none)."""
    task = tasks.get(dataset.task)
    if task.decision_steps is None:
        raise ConfigError(f"sim.task={task.name!r}: declares no decision_steps (Task.decision_steps), "
                          "which the lambda study's S_t0 candidates and decisions are")
    out = []
    for e in dataset.train_episodes():
        sl = dataset.episode_slice(int(e))
        first, k = task.decision_steps({n: np.asarray(v[sl]) for n, v in dataset.trace.items()}, required_cycles)
        out.append((int(first), np.asarray(k, np.int64), sl.stop - sl.start))
    return task, out


def s_t0_candidates(dataset, required_cycles: int) -> dict:
    """The five S_t0 values (steps) of the grid, from the train episodes that reach K cycles
    (the task's cycle ends, Task.decision_steps: for the screwing task the frame the count is
    made, tasks/screw/stats.cycle_end_steps)."""
    if len(dataset.train_episodes()) == 0:
        raise ConfigError("dataset: has no train episodes to take S_t0 candidates from")
    ends, length = [], []
    for _, k, n in task_decisions(dataset, required_cycles)[1]:
        if (k >= 0).all():
            ends.append(k)
            length.append(n)
    if not ends:
        raise ConfigError(f"dataset: no train episode reaches {required_cycles} cycles (sim.cycles?)")
    ends = np.stack(ends)
    return dict(zip(S_T0_NAMES, (0.0, float(ends[:, 0].min()), float(ends[:, 0].mean()),
                                 float(ends[:, -1].mean()), float(np.mean(length)))))


def decision_steps(dataset, required_cycles: int) -> dict:
    """Where the task's decisions fall in S_t (Task.decision_steps), from the train episodes
    that reach their first decision and K cycles: {NAME: the mean first decision (NAME the
    task's decision_name, spaces as "_"; the screwing task's "grasp": the first frame with the
    handle held, where a policy first chooses between a stroke and the release), NAME_min,
    NAME_max, "cycle ends": the mean S_t of each cycle end k = 1..K, "first": the mean first
    decision}."""
    task, per = task_decisions(dataset, required_cycles)
    grasp, ends = [], []
    for first, k, _ in per:
        if (k >= 0).all() and first >= 0:
            grasp.append(float(first))
            ends.append(k)
    name = decision_key(task)
    if not grasp:
        raise ConfigError(f"dataset: no train episode reaches its {task.decision_name} and {required_cycles} "
                          "cycles (sim.cycles?)")
    g = np.asarray(grasp)
    return {name: float(g.mean()), f"{name}_min": float(g.min()), f"{name}_max": float(g.max()),
            "cycle ends": [float(v) for v in np.stack(ends).mean(axis=0)], "first": float(g.mean())}


def decision_key(task) -> str:
    """The key of the task's first decision in decision_steps' dict ("grasp": the screwing task)."""
    return task.decision_name.replace(" ", "_")


# the closed-loop summaries a study row keeps (those the task declares; STUDY_DECISION: the task's decision_metric)
STUDY_DECISION = "grasp_rate"
STUDY_METRICS = ("success_rate", STUDY_DECISION, "repetitive_actions", "repetitive_rotation", "premature_stop_rate",
                 "timeout_rate", "completion_time_s")


def study_metric_keys(task) -> tuple[str, ...]:
    """The summary keys a study row keeps: STUDY_METRICS with the task's decision_metric for
    STUDY_DECISION, those the task declares."""
    declared = {m.key for m in task.metrics}
    keys = [task.decision_metric if k == STUDY_DECISION else k for k in STUDY_METRICS]
    return tuple(dict.fromkeys(k for k in keys if k in declared))


# A schedule is dynamic only if lambda at the first decision is at most this fraction of lambda_max.
DYNAMIC_FRACTION = 0.9


def schedule_lambda(s_t, lambda_max: float, s_t0: float, tau: float, constant: bool) -> np.ndarray:
    """lambda(S_t) of one setting (float64; the formula of diffusion/guidance.guidance_lambda)."""
    s = np.asarray(s_t, np.float64)
    if constant:
        return np.full(s.shape, float(lambda_max))
    return float(lambda_max) / (1.0 + np.exp(-(s - float(s_t0)) / float(tau)))


def classify_schedule(lam_first: float, lambda_max: float, fraction: float = DYNAMIC_FRACTION) -> str:
    """"dynamic" if lambda at the first decision is at most `fraction` x lambda_max (and
    lambda_max > 0), else "constant-like"."""
    return "dynamic" if lambda_max > 0 and lam_first <= fraction * lambda_max + 1e-12 else "constant-like"


def schedule_at_decisions(lambda_max: float, s_t0: float, tau: float, constant: bool, decisions: dict) -> dict:
    """{"lambda_at_grasp" (at the first decision, the screwing task's grasp; the key for every
    task), "lambda_at_cycle_ends": [K], "schedule_class"} of one setting."""
    lam = schedule_lambda([decisions["first"], *decisions["cycle ends"]], lambda_max, s_t0, tau, constant)
    return {"lambda_at_grasp": float(lam[0]), "lambda_at_cycle_ends": [float(v) for v in lam[1:]],
            "schedule_class": classify_schedule(float(lam[0]), float(lambda_max))}


def grid(s_t0: dict, *, lambda_max: Sequence[float] = LAMBDA_MAX, taus: Sequence[float] = TAUS) -> Settings:
    rows = []
    for name, s0 in s_t0.items():
        for tau in taus:
            for lm in lambda_max:
                rows.append((f"sigmoid S_t0={name} ({s0:.1f}) tau={tau:g} lambda_max={lm:g}", "sigmoid",
                             lm, s0, tau, False))
    L = s_t0["mean episode length"]
    for lm in lambda_max:
        rows.append((f"normalised S_t/L, S_t0=1, tau=1 (L={L:.1f}) lambda_max={lm:g}", "normalised",
                     lm, L, L, False))
    for lm in lambda_max:
        rows.append((f"constant lambda_max={lm:g}", "constant", lm, 0.0, 1.0, True))
    lab, fam, lm, s0, tau, const = zip(*rows)
    return Settings(list(lab), list(fam), np.asarray(lm, np.float32), np.asarray(s0, np.float32),
                    np.asarray(tau, np.float32), np.asarray(const, bool))


# A constant lambda_max is the sigmoid with S_t0 far below any S_t (sigmoid(+1e9) = 1 exactly in
# float32), so the whole grid is ONE Guidance in sigmoid mode with one setting per row.
CONSTANT_S_T0 = -1e9


def guidance_of(settings: Settings) -> Guidance:
    """The settings as one Guidance of arrays [P] (sigmoid mode; constants as CONSTANT_S_T0)."""
    s0 = np.where(settings.constant, np.float32(CONSTANT_S_T0), settings.s_t0).astype(np.float32)
    return Guidance(jnp.asarray(settings.lambda_max, jnp.float32), jnp.asarray(s0), jnp.asarray(settings.tau, jnp.float32),
                    "sigmoid")


def grid_controller(run, per_env: Settings) -> closed_loop.Controller:
    """The run's closed-loop Controller with environment i sampling under setting per_env[i]:
    the run's own jitted act, given a Guidance of per-environment arrays (no recompile)."""
    if run.policy.sample_lambda is None:
        raise ConfigError(f"policy.name={run.policy.name!r}: has no guidance factor to study")
    return closed_loop.policy_controller(run._replace(guidance=guidance_of(per_env)))


def validation_mse(run, dataset, settings: Settings, *, trials: int = 2, max_windows: int = 256,
                   seed: int = 0) -> np.ndarray:
    """MSE [P, trials] of the executed actions over validation windows, per setting; the same
    sampling keys for every setting. One jitted lax.map over the settings."""
    obs, target = validation_windows(run, dataset, max_windows=max_windows)
    pol = run.policy
    ex = executed_slice(pol.obs_horizon, pol.action_horizon)
    tgt = jnp.asarray(target[:, ex])

    @jax.jit
    def fn(params, keys, grid: Guidance):
        def one(g):
            g = Guidance(g[0], g[1], g[2], "sigmoid")
            return jax.vmap(lambda k: jnp.mean(jnp.square(pol.sample(params, obs, k, g)[0][:, ex] - tgt)))(keys)
        return jax.lax.map(one, jnp.stack([grid.lambda_max, grid.s_t0, grid.tau], 1))

    keys = jax.random.split(jax.random.PRNGKey(seed), trials)
    return np.asarray(fn(run.params, keys, guidance_of(settings)), np.float64)


def _take(s: Settings, idx) -> Settings:
    idx = np.asarray(idx)
    return Settings([s.label[i] for i in idx], [s.family[i] for i in idx], s.lambda_max[idx], s.s_t0[idx],
                    s.tau[idx], s.constant[idx])


def selected(labels: Sequence[str], only: Sequence[str] = ()) -> list[int]:
    """Indices of the settings whose label matches one of the shell-style patterns `only`
    (fnmatch, case-sensitive; all settings when `only` is empty)."""
    if not only:
        return list(range(len(labels)))
    idx = [i for i, lab in enumerate(labels) if any(fnmatch.fnmatchcase(lab, pat) for pat in only)]
    if not idx:
        raise ConfigError(f"--only {' '.join(only)!s}: matches none of the {len(labels)} settings "
                          f"(labels look like {labels[0]!r})")
    return idx


def run_study(run, dataset, out_dir, *, episodes: int = 30, batch_envs: int = 600, max_steps: int = 300,
              trials: int = 2, max_windows: int = 256, sample_seed: int = 0, force: bool = False,
              lambda_max: Sequence[float] = LAMBDA_MAX, taus: Sequence[float] = TAUS,
              only: Sequence[str] = (), progress: bool = True, log=_log.info) -> dict:
    """The grid in closed loop (selection set) and by validation MSE into out_dir. `only`:
    label patterns (`selected`) of the settings to roll out in this call; the others keep
    their validation MSE and are rolled out by a later call into the same study.json."""
    if episodes < 1 or batch_envs < episodes:
        raise ConfigError(f"--episodes={episodes}, --batch-envs={batch_envs}: need 1 <= episodes <= batch-envs")
    if not taus or not all(np.isfinite(t) and t > 0 for t in taus):
        raise ConfigError(f"--taus={' '.join(map(str, taus))}: need one or more finite values > 0 (steps)")
    if not lambda_max or not all(np.isfinite(v) and v >= 0 for v in lambda_max):
        raise ConfigError(f"--lambda-max={' '.join(map(str, lambda_max))}: need one or more finite values >= 0")
    out_dir = Path(out_dir)
    cfg = run.cfg
    cand = s_t0_candidates(dataset, cfg.sim.cycles)
    decisions = decision_steps(dataset, cfg.sim.cycles)
    settings = grid(cand, lambda_max=lambda_max, taus=taus)
    P = len(settings.label)
    seeds = closed_loop.seed_set("selection", episodes)
    closed_loop.check_disjoint({"demos": closed_loop.dataset_seeds(dataset),
                             "selection": seeds, "test": closed_loop.seed_set("test", 1000)})
    study_settings = {"version": STUDY_VERSION, "checkpoint": run.path.name, "step": int(run.step),
                      "episodes": int(episodes), "max_steps": int(max_steps), "sample_seed": int(sample_seed),
                      "trials": int(trials), "max_windows": int(max_windows), "s_t0_candidates": cand,
                      "lambda_max": [float(v) for v in lambda_max], "taus": [float(v) for v in taus],
                      "seed_set": "selection", "first_seed": seeds[0]}
    jpath = out_dir / "study.json"
    done: dict = {}
    if jpath.exists() and not force:
        try:
            old = json.loads(jpath.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{jpath}: not a study file ({e}); pass --force to overwrite it") from None
        if old.get("settings") != study_settings:
            raise ConfigError(f"{jpath}: holds a study with other settings; pass --force to overwrite it "
                              "(or --out for another directory)")
        done = {r["label"]: r for r in old["rows"]}
    if distributed.is_writer():
        out_dir.mkdir(parents=True, exist_ok=True)
    todo = [i for i in selected(settings.label, only)
            if settings.label[i] not in done or "success_rate" not in done[settings.label[i]]]
    mse = None
    writer, n_proc, me = distributed.is_writer(), distributed.process_count(), distributed.process_index()
    if not writer:
        log = lambda *a, **k: None  # noqa: E731
    if any("mse_exec" not in done.get(lab, {}) for lab in settings.label):
        t0 = time.perf_counter()
        share = np.array_split(np.arange(P), n_proc)[me]  # settings are independent (lax.map)
        part = (validation_mse(run, dataset, _take(settings, share), trials=trials, max_windows=max_windows,
                               seed=sample_seed).tolist() if len(share) else [])
        mse = np.asarray([row for got in distributed.allgather_json(part) for row in got], np.float64)
        log(f"validation MSE of {P} settings x {trials} trials: {time.perf_counter() - t0:.0f} s")
    rows = {lab: dict(done.get(lab, {"label": lab})) for lab in settings.label}
    for i, lab in enumerate(settings.label):
        rows[lab].update(family=settings.family[i], lambda_max=float(settings.lambda_max[i]),
                         s_t0=float(settings.s_t0[i]), tau=float(settings.tau[i]),
                         constant=bool(settings.constant[i]))
        rows[lab].update(schedule_at_decisions(float(settings.lambda_max[i]), float(settings.s_t0[i]),
                                               float(settings.tau[i]), bool(settings.constant[i]), decisions))
        if mse is not None:
            rows[lab].update(mse_exec=float(mse[i].mean()), mse_exec_std=float(mse[i].std()))

    def save():
        if writer:
            fileio.write_json_atomic(jpath, {"settings": study_settings, "decisions": decisions,
                                             "rows": [rows[lab] for lab in settings.label]})

    save()
    env = cached_env(cfg.sim)
    per_batch = max(1, batch_envs // episodes)
    batches = [todo[b0:b0 + per_batch] for b0 in range(0, len(todo), per_batch)]
    for r0 in range(0, len(batches), n_proc):  # a round: batch r0 + p on process p
        t0 = time.perf_counter()
        got = {}
        if r0 + me < len(batches):
            idx = batches[r0 + me]
            sub = _take(settings, np.repeat(idx, episodes))
            res = closed_loop.closed_loop(env, grid_controller(run, sub), seeds * len(idx), max_steps=max_steps,
                                       key=jax.random.PRNGKey(sample_seed), progress=progress and writer,
                                       desc=f"lambda study {sum(map(len, batches[:r0 + me + 1]))}/{len(todo)}")
            m = closed_loop.rollout_metrics_of(res, cfg.sim, max_steps)
            for j, i in enumerate(idx):
                sl = slice(j * episodes, (j + 1) * episodes)
                s = metrics.summarize(metrics.select(m, sl), tasks.of(cfg.sim))
                got[settings.label[i]] = {k: s[k] for k in study_metric_keys(tasks.of(cfg.sim))}
        for part in distributed.allgather_json(got):
            for lab, v in part.items():
                rows[lab].update(v)
        save()
        n_done = sum(map(len, batches[:r0 + n_proc]))
        log(f"lambda study: {n_done}/{len(todo)} settings, "
            f"{sum(map(len, batches[r0:r0 + n_proc])) * episodes} rollouts in {time.perf_counter() - t0:.0f} s")
    out = {"settings": study_settings, "decisions": decisions, "rows": [rows[lab] for lab in settings.label]}
    if writer:
        heatmap(out_dir / "heatmap.png", out,
                title=f"{run.policy.name} ({run.path.parent.parent.name}, step {run.step})")
        fileio.write_text_atomic(out_dir / "table.md", table_markdown(out, tasks.of(cfg.sim)))
    return out


def best_rows(study: dict, k: int = 5) -> list[dict]:
    """The k settings of highest closed-loop success (ties: lower validation MSE first)."""
    rows = [r for r in study["rows"] if "success_rate" in r]
    return sorted(rows, key=lambda r: (-r["success_rate"]["value"], r.get("mse_exec", np.inf)))[:k]


def choose_schedule(study: dict) -> tuple[dict, dict]:
    """(chosen, best): `best` is the non-constant setting (sigmoid or normalised reading) of
    highest selection success (best_rows' order); `chosen` is the first of them that is truly
    dynamic (schedule_class), or `best` itself when none is (then constant-like)."""
    ranked = [r for r in best_rows(study, k=len(study["rows"])) if not r["constant"]]
    if not ranked:
        raise ConfigError("lambda study: no sigmoid or normalised setting was rolled out")
    dynamic = [r for r in ranked if r.get("schedule_class") == "dynamic"]
    return (dynamic or ranked)[0], ranked[0]


def table_markdown(study: dict, task=None) -> str:
    """The study's rows (task: whose decision metric and first decision name the columns; None:
    the default task)."""
    task = task or tasks.get(tasks.DEFAULT)
    dm = task.metric(task.decision_metric)
    st = study["settings"]
    lines = [f"Closed loop: {st['episodes']} selection rollouts per setting (max {st['max_steps']} steps); "
             f"validation MSE of the executed actions, {st['trials']} trials. S_t0 candidates (steps): "
             + ", ".join(f"{k} {v:.1f}" for k, v in st["s_t0_candidates"].items()), "",
             f"| setting | success | {dm.column} | repetitive | premature stops | val MSE | "
             f"lambda at the {task.decision_name} | class |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in study["rows"]:
        if "success_rate" not in r:
            continue
        sr, g = r["success_rate"], r[dm.key]
        lines.append(f"| {r['label']} | {100 * sr['value']:.0f} % [{100 * sr['lo']:.0f}, {100 * sr['hi']:.0f}] | "
                     f"{100 * g['value']:.0f} % | {r['repetitive_actions']['value']:.2f} | "
                     f"{100 * r['premature_stop_rate']['value']:.0f} % | {r.get('mse_exec', float('nan')):.4f} | "
                     f"{r.get('lambda_at_grasp', float('nan')):.2f} | {r.get('schedule_class', 'n/a')} |")
    return "\n".join(lines) + "\n"


def heatmap(path, study: dict, *, title: str = "") -> None:
    """Success (top) and validation MSE (bottom): one panel per S_t0 candidate (tau x
    lambda_max), then one panel of the normalised reading and the constant (rows x lambda_max)."""
    plt = pyplot()
    rows = study["rows"]
    cand = study["settings"]["s_t0_candidates"]
    lms = sorted({r["lambda_max"] for r in rows})
    taus = sorted({r["tau"] for r in rows if r["family"] == "sigmoid"})
    panels = sorted(cand.items(), key=lambda kv: kv[1]) + [("other", None)]  # by S_t0 (JSON may sort keys)
    fig, axes = plt.subplots(2, len(panels), figsize=(3.3 * len(panels), 6.4), squeeze=False,
                             gridspec_kw={"wspace": 0.45})
    for row_i, (key, cmap, vmin, vmax) in enumerate((("success", "viridis", 0.0, 1.0), ("mse", "magma_r", None, None))):
        vals_all = [r.get("mse_exec") for r in rows if r.get("mse_exec") is not None]
        lo, hi = (vmin, vmax) if key == "success" else ((min(vals_all), max(vals_all)) if vals_all else (0, 1))
        for j, (name, s0) in enumerate(panels):
            if s0 is None:
                fams = [("normalised", "S_t/L"), ("constant", "const")]
                ylab = [f for _, f in fams]
                sel = lambda fam, lm: [r for r in rows if r["family"] == fam and r["lambda_max"] == lm]
                cells = [[sel(f, lm) for lm in lms] for f, _ in fams]
            else:
                ylab = [f"tau {t:g}" for t in taus]
                cells = [[[r for r in rows if r["family"] == "sigmoid" and r["s_t0"] == np.float32(s0)
                           and r["tau"] == t and r["lambda_max"] == lm] for lm in lms] for t in taus]
            grid_v = np.full((len(cells), len(lms)), np.nan)
            for a, line in enumerate(cells):
                for b, rs in enumerate(line):
                    if rs:
                        v = rs[0].get("success_rate", {}).get("value") if key == "success" else rs[0].get("mse_exec")
                        grid_v[a, b] = np.nan if v is None else v
            ax = axes[row_i][j]
            im = ax.imshow(grid_v, cmap=cmap, vmin=lo, vmax=hi, aspect="auto")
            for a in range(grid_v.shape[0]):
                for b in range(grid_v.shape[1]):
                    if np.isfinite(grid_v[a, b]):
                        txt = f"{100 * grid_v[a, b]:.0f}" if key == "success" else f"{1e3 * grid_v[a, b]:.1f}"
                        r_, g_, b_, _ = im.cmap(im.norm(grid_v[a, b]))
                        ax.text(b, a, txt, ha="center", va="center", fontsize=6.5,
                                color="k" if 0.299 * r_ + 0.587 * g_ + 0.114 * b_ > 0.5 else "w")
            ax.set_xticks(range(len(lms)), [f"{v:g}" for v in lms], fontsize=7)
            ax.set_yticks(range(len(ylab)), ylab, fontsize=7)
            ax.set_title((f"S_t0 = {name}\n({s0:.1f} steps)" if s0 is not None else "other readings")
                         if row_i == 0 else "", fontsize=8)
            if row_i == 1:
                ax.set_xlabel("lambda_max", fontsize=8)
        fig.colorbar(im, ax=list(axes[row_i]), shrink=0.8,
                     label="success (% in cells)" if key == "success" else "val MSE, executed actions (x 1e-3 in cells)")
    fig.suptitle(title or "lambda study", fontsize=9)
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)
