"""`cfgdp paper`: everything of the paper's experiment section, then reports/<config>/REPORT.md.

    cfgdp paper --config tiny --seeds 1 [--data data/screw] [--episodes 100]

For each seed k < --seeds and each policy of POLICIES it trains runs/<policy>-<config>-seed<k>
(training/train.train_run: resumes, so a finished run is reused), evaluates dp, act and cfgdp
in closed loop (`cfgdp eval`, reused when complete), runs the lambda_max ablation on the cfgdp
run of seed 0 and the conditional entropy of cfgdp-nocfg, cfgdp-nostep and cfgdp (seed 0),
draws Fig. 3 (wrist joint trajectories of closed-loop rollouts from the first validation
episodes' initial conditions, DP vs ACT vs CFG-DP, the demonstration overlaid) and Fig. 4 (the
termination-step histograms together), and writes REPORT.md with Table I: per metric the mean
over seeds and a 95 % interval over all rollouts of all seeds pooled (Wilson / bootstrap), plus
the range over seeds when there are several. Below it, rows beyond the paper (EXTRA_ROWS): the
two ablations in closed loop and cfgdp evaluated with a constant lambda.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import checkpoint, fileio
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.evaluation import ablate_lambda, entropy, film, metrics, rollout
from cfgdp_jax.evaluation.run_eval import evaluate, plot_termination_hist
from cfgdp_jax.evaluation.tables import format_value, markdown_table
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.policies.api import load_run
from cfgdp_jax.sim.rollout import cached_env
from cfgdp_jax.sim.spec import JOINT_NAMES
from cfgdp_jax.training.train import make_train, resolve_config, train_run

POLICIES = ("dp", "act", "cfgdp", "cfgdp-nocfg", "cfgdp-nostep")  # what the paper trains, in report order
TABLE_POLICIES = ("dp", "act", "cfgdp")
# Beyond the paper: Table I rows for the ablations and for the lambda schedule (label -> (run's
# policy, eval sub-directory, inference overrides)). With the paper's sigmoid and S_t0 = mean
# episode length, lambda ~ 0 until the end, so "cfgdp" acts as its unconditional branch early;
# constant lambda = lambda_max gives the step condition its weight at every step.
EXTRA_ROWS = {"cfgdp-nocfg": ("cfgdp-nocfg", "eval", ()),
              "cfgdp-nostep": ("cfgdp-nostep", "eval", ()),
              "cfgdp, constant lambda": ("cfgdp", "eval_lambda_constant", ("policy.lambda_mode=constant",))}
ENTROPY_POLICIES = ("cfgdp-nocfg", "cfgdp-nostep", "cfgdp")
CLOSED_LOOP_LAMBDAS = (0.0, 1.1, 3.0)  # constant-lambda closed-loop points of Fig. 6b
CLOSED_LOOP_EPISODES = 20
WRIST = (4, 5)  # wrist_pitch, wrist_roll (spec.JOINT_NAMES)


def run_dir(runs_root: Path, policy: str, config: str, seed: int) -> Path:
    return runs_root / f"{policy}-{config}-seed{seed}"


def pooled_table(evals: dict) -> dict:
    """policy -> {metric: {mean over seeds, lo, hi (pooled rollouts), seed_min, seed_max}}."""
    out = {}
    for pol, per_seed in evals.items():
        pr = [e["per_rollout"] for e in per_seed]
        pooled = metrics.RolloutMetrics(*[np.concatenate([np.asarray(p[k]) for p in pr])
                                          for k in metrics.RolloutMetrics._fields])
        pooled = pooled._replace(**{k: getattr(pooled, k).astype(bool) for k in
                                    ("success", "premature_stop", "timeout", "grasped_ever")})
        s = metrics.summarize(pooled)
        row = {}
        for k, v in s.items():
            vals = [e["summary"][k]["value"] for e in per_seed if e["summary"][k]["value"] is not None]
            row[k] = {"value": float(np.mean(vals)) if vals else None, "lo": v["lo"], "hi": v["hi"],
                      "seed_min": min(vals) if vals else None, "seed_max": max(vals) if vals else None,
                      "n": v["n"]}
        out[pol] = row
    return out


def table_md(table: dict, seeds: int) -> str:
    cols = [("success_rate", "success rate", True), ("repetitive_actions", "repetitive actions", False),
            ("completion_time_s", "completion time (s)", False), ("premature_stop_rate", "premature stops", True),
            ("timeout_rate", "timeouts", True), ("grasp_rate", "grasped", True),
            ("cycles", "cycles counted", False)]
    rows = []
    for pol, row in table.items():
        cells = []
        for k, _, pct in cols:
            v = row[k]
            if v["value"] is None:
                cells.append("n/a")
                continue
            f = lambda x: format_value(x, pct)  # noqa: E731
            c = f"{f(v['value'])} [{f(v['lo'])}, {f(v['hi'])}]"
            if seeds > 1:
                c += f" (seeds {f(v['seed_min'])}-{f(v['seed_max'])})"
            cells.append(c)
        rows.append([pol, *cells])
    return "\n".join(markdown_table(["policy", *(c[1] for c in cols)], rows)) + "\n"


def figure3(path: Path, runs: dict, dataset, *, n_init: int = 3, max_steps: int | None = None) -> dict:
    """Closed-loop rollouts of each run from the first n_init validation episodes' initial
    conditions (their seeds: the same workpiece pose), wrist joints against time, the demo
    overlaid. Returns {policy: {"seeds", "cycles", "length"}}."""
    val = dataset.val_episodes()[:n_init]
    seeds = [int(dataset.meta[e]["seed"]) for e in val]
    plt = pyplot()
    fig, axes = plt.subplots(len(WRIST), len(runs), figsize=(4 * len(runs), 5), squeeze=False, sharey="row")
    info = {}
    for j, (pol, run) in enumerate(runs.items()):
        env = cached_env(run.cfg.sim)
        res = rollout.closed_loop(env, rollout.policy_controller(run), seeds, max_steps=max_steps)
        info[pol] = {"seeds": seeds, "cycles": res.traces["cycles"][:, -1].tolist(),
                     "length": [rollout.episode_end(res, i) for i in range(len(seeds))]}
        for r, d in enumerate(WRIST):
            ax = axes[r][j]
            for i, e in enumerate(val):
                T = rollout.episode_end(res, i)
                demo = dataset.qpos[dataset.episode_slice(int(e)), d]
                ax.plot(np.arange(len(demo)), demo, color=f"C{i}", ls=":", lw=1)
                ax.plot(np.arange(T), res.traces["qpos"][i, :T, d], color=f"C{i}", lw=1.2,
                        label=f"seed {seeds[i]}: {int(res.traces['cycles'][i, T - 1])} cycles")
            if r == 0:
                ax.set_title(pol)
                ax.legend(fontsize=7)
            ax.set_xlabel("control step")
            if j == 0:
                ax.set_ylabel(f"{JOINT_NAMES[d]} (rad)")
            ax.grid(alpha=0.3)
    fig.suptitle("Fig. 3: wrist joints, closed loop (solid) vs demonstration (dotted)")
    fig.tight_layout()
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)
    return info


# How much work `cfgdp paper` does besides training, for the time estimate: closed-loop
# evaluations per seed (Table I and the rows beyond it), and sampled action chunks of the lambda
# sweeps (paper schedule + constant: lambdas x 10 trials x <= 256 windows each) and of the
# entropy curves (3 runs x 4 episodes x ~150 frames x 100 samples).
EVALS_PER_SEED = len(TABLE_POLICIES) + len(EXTRA_ROWS)
ABLATION_CHUNKS = 2 * 22 * 10 * 256
ENTROPY_CHUNKS = 3 * 4 * 150 * 100
FILM_ROWS, FILM_SEEDS = 5, 8  # films_section: rows rolled out from the selection seeds
FILM_RENDER_S = 75.0  # rendering + encoding the three films, measured on the 2-core CPU (docs/evaluation.md)
WARMUP_STEPS = 10


def estimate_seconds(todo: list, dataset, *, episodes: int, seeds: int, log=print) -> dict:
    """A short timed warm-up on this machine: what `cfgdp paper` will take, in seconds.

    todo: (resolved config, steps still to train) per run to train. Per distinct config it
    compiles the training step (kept in train.py's cache, so training reuses the compile) and
    times WARMUP_STEPS steps; the closed loop is timed by 8 control steps of `episodes` scripted
    rollouts with both cameras rendered (the compiled physics step is shared with the
    evaluations), worst case (every evaluation runs to the timeout); one CFG sampling call
    (batch `episodes`) prices the policy calls, the lambda sweeps and the entropy samples.
    Returns {'train_s', 'eval_s', 'other_s', 'total_s', 'train_step_s': {policy: s}}."""
    step_s: dict = {}
    train_s = 0.0
    for cfg, steps in todo:
        key = config_lib.to_json(cfg)
        if key not in step_s:
            fns = make_train(cfg, dataset)
            state = fns.init_state()
            state, m = fns.train_step(state, fns.data)  # compile
            jax.block_until_ready(m)
            t0 = time.perf_counter()
            for _ in range(WARMUP_STEPS):
                state, m = fns.train_step(state, fns.data)
            jax.block_until_ready(m)
            step_s[key] = (cfg.policy.name, (time.perf_counter() - t0) / WARMUP_STEPS)
            del state
        train_s += steps * step_s[key][1]
    cfg0 = next((c for c, _ in todo if c.policy.name == "cfgdp"), todo[0][0] if todo else None)
    if cfg0 is None:
        return {"train_s": 0.0, "eval_s": 0.0, "other_s": 0.0, "total_s": 0.0, "train_step_s": {}}
    env = cached_env(cfg0.sim)
    ctrl = rollout.scripted_controller(env)._replace(needs_images=True)
    seeds_ = rollout.eval_seeds(episodes)
    rollout.closed_loop(env, ctrl, seeds_, max_steps=2)  # compile
    res = rollout.closed_loop(env, ctrl, seeds_, max_steps=8)
    per_step = (res.timing["physics_s"] + res.timing["render_s"]) / 8
    fns = make_train(cfg0, dataset)
    policy, params = fns.policy, fns.init_state()["params"]
    obs = {"head": jnp.zeros((episodes, policy.obs_horizon, cfg0.sim.image_height, cfg0.sim.image_width, 3)),
           "qpos": jnp.zeros((episodes, policy.obs_horizon, 7)),
           "timestep": jnp.zeros((episodes, policy.obs_horizon))}
    obs["wrist"] = obs["head"]
    jax.block_until_ready(policy.sample(params, obs, jax.random.PRNGKey(0), fns.guidance))  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(policy.sample(params, obs, jax.random.PRNGKey(1), fns.guidance))
    call_s = time.perf_counter() - t0
    max_steps = cfg0.sim.max_steps
    one_eval = max_steps * per_step + (max_steps / cfg0.policy.action_horizon) * call_s
    eval_s = seeds * EVALS_PER_SEED * one_eval + len(CLOSED_LOOP_LAMBDAS) * one_eval * CLOSED_LOOP_EPISODES / episodes
    eval_s += FILM_ROWS * one_eval * FILM_SEEDS / episodes
    other_s = (ABLATION_CHUNKS + ENTROPY_CHUNKS) * call_s / episodes + FILM_RENDER_S
    total = train_s + eval_s + other_s
    log(f"time estimate on this machine (timed warm-up): training {train_s / 60:.1f} min ("
        + ", ".join(f"{n} {1e3 * s:.1f} ms/step" for n, s in step_s.values())
        + f"), closed-loop evaluations <= {eval_s / 60:.1f} min, lambda sweeps, entropy and films ~"
        f"{other_s / 60:.1f} min: about {total / 60:.0f} min in all")
    return {"train_s": train_s, "eval_s": eval_s, "other_s": other_s, "total_s": total,
            "train_step_s": {n: s for n, s in step_s.values()}}


def films_section(root: Path, config: str, rep: Path, *, progress: bool = True, log=print) -> list[str]:
    """Rollout films of DP | ACT | CFG-DP (+ constant lambda, nocfg) from three SELECTION initial
    conditions where their outcomes differ (evaluation/film.paper_films) -> rep/films/; returns
    the report's markdown lines (animated preview embedded, MP4s linked)."""
    rows = {p: (p, ()) for p in TABLE_POLICIES}
    rows.update({"cfgdp, constant lambda": ("cfgdp", EXTRA_ROWS["cfgdp, constant lambda"][2]),
                 "cfgdp-nocfg": ("cfgdp-nocfg", ())})
    runs = {label: load_run(run_dir(root, pol, config, 0), overrides=ov) for label, (pol, ov) in rows.items()
            if (run_dir(root, pol, config, 0) / "checkpoints").is_dir()}
    res = film.paper_films(runs, rep / "films", progress=progress, log=log)
    tm = res["timing"]
    lines = ["## Rollout films", "",
             f"Side by side, {' | '.join(runs)}, from the same initial condition: the three of "
             f"{len(res['seeds'])} selection initial conditions (PRNGKey(20_000_000 + i), disjoint from the "
             "test set above) where the outcomes differ most. Third-person view rendered after the fact "
             f"from the recorded states (`cfgdp video`), every {res['stride']}nd control step "
             "(2x real time). Preview (first film):", "",
             "![film preview](films/preview.webp)", "",
             "| initial condition | film | " + " | ".join(runs) + " |", "| --- | --- |" + " --- |" * len(runs)]
    for sd, f in zip(res["chosen"], res["films"]):
        lines.append(f"| seed {sd} | [MP4](films/{Path(f['path']).name}) ({f['codec']}) | "
                     + " | ".join(res["outcomes"][l][sd] for l in runs) + " |")
    lines += ["", f"Films: {tm['films_s']:.0f} s for {tm['rendered_views']} rendered 640x360 views "
              f"({tm['views_per_s']:.0f} views/s with encoding); the selection rollouts {tm['selection_rollouts_s']:.0f} s.", ""]
    fileio.write_json_atomic(rep / "films" / "films.json", res)
    return lines


def run_paper(config: str, seeds: int, data: str, *, episodes: int = 100, runs_root: str = "runs",
              reports_root: str = "reports", overrides=(), progress: bool = True, estimate: bool = True,
              log=print) -> Path:
    t_start = time.time()
    root = Path(runs_root)
    dataset = load_dataset(data)
    cmds = []
    plan = []  # (policy, seed, config, run dir, steps already trained)
    for k in range(seeds):
        for pol in POLICIES:
            cfg = config_lib.get_config(config, list(overrides) + [f"policy.name={pol}", f"train.seed={k}"])
            rd = run_dir(root, pol, config, k)
            done = checkpoint.list_checkpoints(rd / "checkpoints") if (rd / "checkpoints").is_dir() else []
            plan.append((pol, k, cfg, rd, done[-1][0] if done else 0))
    if estimate:
        estimate_seconds([(resolve_config(cfg, dataset), cfg.train.num_steps - done)
                          for _, _, cfg, _, done in plan if done < cfg.train.num_steps],
                         dataset, episodes=episodes, seeds=seeds, log=log)
    for pol, k, cfg, rd, done in plan:
        cmds.append(f"cfgdp train --policy {pol} --config {config} --data {data} --run {rd} --seed {k}")
        if done >= cfg.train.num_steps:
            log(f"{rd}: trained ({done} steps); reused")
            continue
        code = train_run(cfg, dataset, rd, progress=progress, log=log)
        if code != 0:
            raise SystemExit(code)
    def evaluate_rows(rows: dict) -> dict:
        """label -> [metrics.json dict per seed] for rows label -> (policy, eval dir, overrides)."""
        out: dict = {label: [] for label in rows}
        for k in range(seeds):
            for label, (pol, sub, ov) in rows.items():
                rd = run_dir(root, pol, config, k)
                cmds.append(f"cfgdp eval --run {rd} --episodes {episodes}"
                            + (f" --out {rd / sub} {' '.join(ov)}" if ov else ""))
                out[label].append(evaluate(load_run(rd, overrides=ov), rd / sub, episodes=episodes,
                                           overrides=ov, progress=progress, log=log))
        return out

    evals = evaluate_rows({p: (p, "eval", ()) for p in TABLE_POLICIES})
    extra = evaluate_rows(EXTRA_ROWS)
    rep = Path(reports_root) / config
    rep.mkdir(parents=True, exist_ok=True)
    table = pooled_table(evals)
    table_extra = pooled_table(extra)
    fileio.write_json_atomic(rep / "table1.json", {"paper": table, "beyond": table_extra})
    max_steps = load_run(run_dir(root, "cfgdp", config, 0)).cfg.sim.max_steps
    plot_termination_hist(rep / "fig4_termination.png",
                          {p: np.concatenate([e["per_rollout"]["termination_step"] for e in evals[p]])
                           for p in TABLE_POLICIES}, max_steps=max_steps,
                          s_t0=load_run(run_dir(root, "cfgdp", config, 0)).guidance.s_t0,
                          title="Fig. 4: termination steps")
    runs0 = {p: load_run(run_dir(root, p, config, 0)) for p in TABLE_POLICIES}
    fig3 = figure3(rep / "fig3_wrist.png", runs0, dataset)
    cfg_run = run_dir(root, "cfgdp", config, 0)
    cmds.append(f"cfgdp ablate-lambda --run {cfg_run} --data {data}")
    abl = ablate_lambda.run_ablation(load_run(cfg_run), dataset, cfg_run / "ablate_lambda", progress=progress, log=log)
    # beyond the paper: the same sweep with a constant lambda, plus closed-loop success points
    const = ("policy.lambda_mode=constant",)
    cmds.append(f"cfgdp ablate-lambda --run {cfg_run} --data {data} --out {cfg_run / 'ablate_lambda_constant'} "
                f"--closed-loop {','.join(f'{v:g}' for v in CLOSED_LOOP_LAMBDAS)} {' '.join(const)}")
    abl_c = ablate_lambda.run_ablation(load_run(cfg_run, overrides=const), dataset, cfg_run / "ablate_lambda_constant",
                                       closed_loop=CLOSED_LOOP_LAMBDAS, closed_loop_episodes=CLOSED_LOOP_EPISODES,
                                       overrides=const, progress=progress, log=log)
    ent_runs = [run_dir(root, p, config, 0) for p in ENTROPY_POLICIES]
    cmds.append(f"cfgdp entropy --runs {' '.join(map(str, ent_runs))} --data {data} --out {rep / 'entropy'}")
    ent = entropy.run_entropy([load_run(r) for r in ent_runs], dataset, rep / "entropy",
                         labels=list(ENTROPY_POLICIES), log=log)
    for src, dst in ((cfg_run / "ablate_lambda" / "ablate_lambda.png", rep / "fig6_lambda_max.png"),
                     (cfg_run / "ablate_lambda_constant" / "ablate_lambda.png", rep / "fig6b_lambda_max_constant.png"),
                     (rep / "entropy" / "entropy.png", rep / "fig5_entropy.png")):
        dst.write_bytes(src.read_bytes())
    text = [f"# CFG-DP reproduction: config `{config}`, {seeds} seed(s)", "",
            f"Data: `{data}` ({dataset.num_episodes} episodes, {len(dataset.val_episodes())} validation). "
            f"Closed loop: {episodes} rollouts per run from held-out initial conditions "
            "(PRNGKey(10_000_000 + i)). Intervals: 95 %, over all rollouts of all seeds pooled "
            "(Wilson for rates, bootstrap for means); the value is the mean over seeds.", "",
            "## Table I", "", table_md(table, seeds),
            "Beyond the paper: the ablations in closed loop, and cfgdp with a constant lambda = "
            "lambda_max (the same trained run, `policy.lambda_mode=constant` at evaluation).", "",
            table_md(table_extra, seeds),
            "## Fig. 3: wrist joint trajectories (closed loop from validation initial conditions)", "",
            "![fig3](fig3_wrist.png)", "", "```", json.dumps(fig3), "```", "",
            "## Fig. 4: termination-step distribution", "", "![fig4](fig4_termination.png)", "",
            "## Fig. 5: conditional entropy H(A_t | O_t) (sum over the 7 dimensions)", "",
            "![fig5](fig5_entropy.png)", "", "| run | mean H_sum (nats) | last 10 steps |", "| --- | --- | --- |"]
    text += [f"| {k} | {v['mean_H_sum']:.3f} | {v['mean_H_sum_last10']:.3f} |" for k, v in ent["runs"].items()]
    text += ["", "## Fig. 6: validation MSE against lambda_max", "", "![fig6](fig6_lambda_max.png)", "",
             f"argmin lambda_max (executed actions): {abl['argmin_lambda_max']:.2f} "
             f"(MSE {abl['argmin_mse_exec']:.4f}); whole horizon: {abl['argmin_lambda_max_horizon']:.2f}.", "",
             "Beyond the paper, the same sweep with a constant lambda (every step guided), with "
             f"closed-loop success ({CLOSED_LOOP_EPISODES} rollouts) at lambda_max = "
             f"{', '.join(f'{v:g}' for v in CLOSED_LOOP_LAMBDAS)}:", "",
             "![fig6b](fig6b_lambda_max_constant.png)", "",
             f"argmin lambda_max (executed actions): {abl_c['argmin_lambda_max']:.2f} "
             f"(MSE {abl_c['argmin_mse_exec']:.4f}); whole horizon: {abl_c['argmin_lambda_max_horizon']:.2f}; "
             "closed-loop success: " + ", ".join(
                 f"{k}: {100 * v['value']:.0f} % [{100 * v['lo']:.0f}, {100 * v['hi']:.0f}]"
                 for k, v in abl_c["closed_loop_success"].items()) + ".", "",
             *films_section(root, config, rep, progress=progress, log=log),
             "## Commands", "", "```", *cmds, "```", "",
             f"Total wall time of this `cfgdp paper` call: {time.time() - t_start:.0f} s.", ""]
    fileio.write_text_atomic(rep / "REPORT.md", "\n".join(text))
    log(f"report -> {rep / 'REPORT.md'}")
    return rep / "REPORT.md"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=1, help="training seeds per policy")
    p.add_argument("--data", default="data/screw")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop rollouts per run")
    p.add_argument("--runs-root", default="runs")
    p.add_argument("--reports-root", default="reports")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-estimate", action="store_true",
                   help="skip the timed warm-up that prints how long the whole job will take")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise ConfigError(f"--seeds={args.seeds}: must be >= 1")
    run_paper(args.config, args.seeds, args.data, episodes=args.episodes, runs_root=args.runs_root,
              reports_root=args.reports_root, overrides=args.overrides, progress=not args.no_progress,
              estimate=not args.no_estimate)
    return 0
