"""`cfgdp paper`'s run: the trainings, the study, the evaluations, the figures and the report,
in that order (the commands of its steps, run in processes when asked)."""

from __future__ import annotations

import dataclasses
import json
import logging
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from cfgdp_jax import checkpoint, distributed, fileio, tasks, tracking
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.data.demos import make_demos
from cfgdp_jax.evaluation import ablate_lambda, closed_loop, entropy, lambda_study
from cfgdp_jax.evaluation.evaluate import evaluate, plot_termination_hist
from cfgdp_jax.policies.api import load_run, with_overrides
from cfgdp_jax.training.train import check_run_data, check_run_settings, resolve_config, train_run
from cfgdp_jax.evaluation.paper.scope import (policy_settings, train_flags, CONSTANT_ROW, ENTROPY_POLICIES,
    ENTROPY_CHOSEN, Scope, FULL, run_dir, CONTROL_OVERRIDES, CONTROL_NAME, control_data_dir,
    selected_overrides, for_config, scope_lines, CONTROL_TASKS, control_skipped_line, data_settings,
    runs_name)
from cfgdp_jax.evaluation.paper.estimate import STUDY_MAX_STEPS, finished_work, estimate_seconds
from cfgdp_jax.evaluation.paper.report import (pooled_table, per_seed_summaries, table_md, paired_table,
    paired_md, schedule_lines, figure3, films_section, protocol, protocol_lines, answer_lines, ceiling_lines,
    beyond_sentence, per_seed_lines)

_log = logging.getLogger(__name__)


def study_command(scope: Scope, cfg_run: Path, data: str, selection_episodes: int,
                  max_steps: int = STUDY_MAX_STEPS) -> str:
    """The `cfgdp lambda-study` command that reproduces the scope's study: with --max-steps and
    --trials where they are not the command's defaults, --out, --taus and --lambda-max where its
    directory or grid is not."""
    cmd = f"cfgdp lambda-study --run {cfg_run} --data {data} --episodes {selection_episodes}"
    cmd += f" --max-steps {max_steps}" if max_steps != STUDY_MAX_STEPS else ""
    cmd += f" --trials {scope.study_trials}" if scope.study_trials != FULL.study_trials else ""
    batch = max(scope.study_batch_envs, selection_episodes)
    cmd += f" --batch-envs {batch}" if batch != FULL.study_batch_envs else ""
    if (scope.sub("lambda_study"), scope.study_taus, scope.study_lambda_max) == (
            "lambda_study", lambda_study.TAUS, lambda_study.LAMBDA_MAX):
        return cmd
    return (f"{cmd} --out {cfg_run / scope.sub('lambda_study')} --taus "
            f"{' '.join(f'{t:g}' for t in scope.study_taus)} --lambda-max "
            f"{' '.join(f'{v:g}' for v in scope.study_lambda_max)}")


def eval_argv(run: Path, out: Path, episodes: int, record: int, overrides=()) -> list[str]:
    """The `cfgdp eval` command line of one of the report's test evaluations (what
    evaluate.evaluate(load_run(run, overrides), out, episodes=..., record=...) computes)."""
    return ["eval", "--run", str(run), "--out", str(out), "--episodes", str(episodes), "--set", "test",
            "--record", str(record), "--no-progress", *overrides]


def study_argv(scope: Scope, cfg_run: Path, data: str, selection_episodes: int, max_steps: int) -> list[str]:
    """The `cfgdp lambda-study` command line of the report's study (study_command, its --out
    always given)."""
    argv = shlex.split(study_command(scope, cfg_run, data, selection_episodes, max_steps=max_steps))[1:]
    if "--out" not in argv:
        argv += ["--out", str(cfg_run / scope.sub("lambda_study"))]
    return argv + ["--no-progress"]


def _in_processes(argv: list[str], processes: int, result: Path) -> str:
    """`cfgdp <argv>` over `processes` local processes (distributed.launch_local, which split
    its rollouts); the text of the result file it wrote. A failure raises, naming the command."""
    code = distributed.launch_local(argv, processes)
    if code != 0 or not result.exists():
        raise RuntimeError(f"cfgdp {' '.join(argv)} over {processes} processes: exit code {code}"
                           + ("" if result.exists() else f", no {result}"))
    return result.read_text()


def train_side_by_side(jobs: list, parallel: int, *, log=_log.info, command=None) -> None:
    """Run `jobs` ((cfgdp argv, log file) each: a `cfgdp train` command line without the
    program) as processes, at most `parallel` at a time, each one's output appended to its log
    file (its directory made). A small policy leaves the cores (or a GPU) partly idle,
    so trainings side by side finish sooner than one after another. A failed one stops the
    launch of those not yet started; the running ones finish (their checkpoints count on a
    rerun), then SystemExit names every failed run and its log. command: argv -> the process's
    full command line (default: this Python's `-m cfgdp_jax.cli`)."""
    if parallel < 1:
        raise ConfigError(f"--train-parallel={parallel}: must be >= 1")
    command = command or (lambda argv: [sys.executable, "-m", "cfgdp_jax.cli", *argv])
    failed: list[str] = []
    lock = threading.Lock()

    def one(job):
        argv, log_file = job
        with lock:
            if failed:
                return
        log_file = Path(log_file)
        log_file.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        log(f"training: {' '.join(argv)} (output: {log_file})")
        with open(log_file, "a") as f:  # a resumed training's output follows the first attempt's
            rc = subprocess.run(command(argv), stdout=f, stderr=subprocess.STDOUT).returncode
        log(f"training: exit {rc} after {time.time() - t0:.0f} s (output: {log_file})")
        if rc != 0:
            with lock:
                failed.append(f"{' '.join(argv)} (exit {rc}; its output: {log_file})")

    with ThreadPoolExecutor(parallel) as pool:
        list(pool.map(one, jobs))
    if failed:
        raise SystemExit("training failed: " + "; ".join(failed))


def run_paper(config: str, seeds: int, data: str, *, runs_root: str = "runs",
              reports_root: str = "reports", overrides=(), progress: bool = True, estimate: bool = True,
              selection_episodes: int | None = None, control_episodes: int | None = None,
              scope: Scope = FULL, eval_processes: int = 1, task: str | None = None, train_parallel: int = 1,
              log=_log.info) -> Path:
    """Everything of the experiment section that `scope` holds (its policies, its TEST
    rollouts per trained run, whether it has the control, ...); see the module docstring.
    The scope is for_config(scope, config): a preset of PRESET_SCOPES runs its own scope in
    place of FULL. selection_episodes (selection rollouts per setting of the lambda study) and
    control_episodes (test rollouts per control run) replace the scope's when given.
    eval_processes > 1: every test evaluation and the lambda study run as their own commands
    (`cfgdp eval`, `cfgdp lambda-study`) over that many local processes, which split the
    rollouts (docs/distributed.md; the results are those of one process); training stays in
    this process, one run after another, unless train_parallel > 1: then the runs still to train
    are `cfgdp train` processes, that many at a time (train_side_by_side; each one's output in
    its run directory's train.log). task: the task the data must be of (None: the data's); the data's task and K
    (data_settings) are settings of every training, and a task other than the screwing task
    names its runs and report after the data directory, as `cfgdp train` does
    (runs/<policy>-<config>-<data dir>-seed<k>, reports/<config>-<data dir>[-<scope>])."""
    t_start = time.time()
    if eval_processes < 1:
        raise ConfigError(f"--eval-processes={eval_processes}: must be >= 1")
    if train_parallel < 1:
        raise ConfigError(f"--train-parallel={train_parallel}: must be >= 1")
    scope = for_config(scope, config, selection_episodes=selection_episodes, control_episodes=control_episodes)
    episodes, selection_episodes, control_episodes = scope.episodes, scope.selection_episodes, scope.control_episodes
    root = Path(runs_root)
    dataset = load_dataset(data)
    overrides = [*data_settings(config, dataset, data, overrides, task), *overrides]
    the_task = tasks.get(dataset.task)
    config_runs = runs_name(config, data, the_task.name)  # the <config> part of run and report names
    if scope.control and the_task.name not in CONTROL_TASKS:
        scope = dataclasses.replace(scope, control=False, note=f"{scope.note} {control_skipped_line(the_task.name)}")
    # the protocol: demos, selection and test initial conditions never overlap
    closed_loop.check_disjoint({"demos": closed_loop.dataset_seeds(dataset),
                            "selection": closed_loop.seed_set("selection", max(selection_episodes, scope.film_seeds)),
                            "test": closed_loop.seed_set("test", max(episodes, control_episodes)),
                            "dev": closed_loop.seed_set("dev", max(episodes, control_episodes))})
    cmds = []
    plan = []  # (policy, seed, config, run dir, steps already trained, dataset, its dir, overrides)

    def add_plan(pol, k, ov, rd, ds, ds_dir):
        cfg = config_lib.get_config(config, list(overrides) + list(ov) + [*policy_settings(pol), f"train.seed={k}"])
        done = checkpoint.list_checkpoints(rd / "checkpoints") if (rd / "checkpoints").is_dir() else []
        if done:  # a run trained on other data is refused before anything is estimated or trained
            check_run_data(rd, ds.fingerprint)
        plan.append((pol, k, cfg, rd, done[-1][0] if done else 0, ds, ds_dir, ov))

    for k in range(seeds):
        for pol in scope.policies:
            add_plan(pol, k, (), run_dir(root, pol, config_runs, k), dataset, data)
    control_ds = None
    control_config = f"{config}-{CONTROL_NAME}"  # the control's runs: runs/<policy>-<config>-control-seed0
    if scope.control_policies():
        cdata = control_data_dir(data)
        ccfg = config_lib.get_config(config, list(overrides) + list(CONTROL_OVERRIDES))
        cmds.append(f"cfgdp demos --config {config} --data {cdata} {' '.join(CONTROL_OVERRIDES)}")
        make_demos(ccfg, cdata, progress=progress, log=log)
        control_ds = load_dataset(cdata)
        for pol in scope.control_policies():
            add_plan(pol, 0, CONTROL_OVERRIDES, run_dir(root, pol, control_config, 0), control_ds, cdata)
    if estimate:
        estimate_seconds([(resolve_config(cfg, ds), cfg.train.num_steps - done, ds)
                          for _, _, cfg, _, done, ds, _, _ in plan if done < cfg.train.num_steps],
                         dataset, episodes=episodes, seeds=seeds, selection_episodes=selection_episodes,
                         control_episodes=control_episodes, scope=scope,
                         finished=finished_work(root, config_runs, seeds, scope, episodes=episodes,
                                                control_episodes=control_episodes, reports_root=reports_root),
                         eval_config=next((resolve_config(cfg, ds) for pol, _, cfg, _, _, ds, _, _ in plan
                                           if pol == "cfgdp"), None), log=log)
        if train_parallel > 1:
            log(f"the estimate's training time is for one run after another; {train_parallel} side by side "
                f"(--train-parallel) share the machine and finish sooner")
    pending = []  # (the training command, its config, dataset, run dir)
    for pol, k, cfg, rd, done, ds, ds_dir, ov in plan:
        cmds.append(f"cfgdp train {train_flags(pol)} --config {config} --data {ds_dir} "
                    f"--run {rd} --seed {k}" + "".join(f" {o}" for o in (*overrides, *ov)))
        if done >= cfg.train.num_steps:
            check_run_settings(resolve_config(cfg, ds), rd, dataset=ds)  # other settings or data: refused, not reused
            log(f"{rd}: trained ({done} steps); reused")
            continue
        pending.append((cmds[-1], cfg, ds, rd))
    if train_parallel > 1 and len(pending) > 1:
        train_side_by_side([(shlex.split(cmd)[1:] + ["--no-progress"], rd / "train.log") for cmd, _, _, rd in pending],
                           train_parallel, log=log)
    else:
        for _, cfg, ds, rd in pending:
            code = train_run(cfg, ds, rd, progress=progress, log=log)
            if code != 0:
                raise SystemExit(code)

    loaded: dict = {}

    def trained(rd: Path, ov=()):
        """The run of rd loaded once; rows that differ in inference settings only (the lambda
        schedule) are in-memory overrides of it, sharing its compiled functions."""
        if rd not in loaded:
            loaded[rd] = load_run(rd)
        return with_overrides(loaded[rd], ov) if ov else loaded[rd]

    # selection: the lambda study on the SELECTION set (seed 0's cfgdp run); the best truly
    # dynamic schedule (sigmoid or normalised reading whose lambda at the first decision is at
    # most 0.9 lambda_max; the best constant-like one if none is) becomes a Table I row
    cfg_run = run_dir(root, "cfgdp", config_runs, 0)
    study_dir = cfg_run / scope.sub("lambda_study")
    study_max_steps = min(STUDY_MAX_STEPS, trained(cfg_run).cfg.sim.max_steps)
    cmds.append(study_command(scope, cfg_run, data, selection_episodes, max_steps=study_max_steps))
    if eval_processes > 1:
        argv = study_argv(scope, cfg_run, data, selection_episodes, study_max_steps)
        study = json.loads(_in_processes(argv, eval_processes, study_dir / "study.json"))
    else:
        study = lambda_study.run_study(trained(cfg_run), dataset, study_dir, episodes=selection_episodes,
                                       taus=scope.study_taus, lambda_max=scope.study_lambda_max,
                                       trials=scope.study_trials, max_steps=study_max_steps,
                                       batch_envs=max(scope.study_batch_envs, selection_episodes),
                                       progress=progress, log=log)
    chosen, best = lambda_study.choose_schedule(study)
    chosen_ov = selected_overrides(chosen)
    log(f"selected on the selection set: {chosen['label']} ({chosen['schedule_class']}; "
        f"{100 * chosen['success_rate']['value']:.0f} % of {selection_episodes})")
    table_rows = scope.table_rows(chosen_ov)

    def evaluate_rows(rows: dict, cfg_name: str = config_runs, n_seeds: int = seeds, n_episodes: int = episodes) -> dict:
        """label -> [metrics.json dict per seed] for rows label -> (policy, eval dir, overrides)."""
        out: dict = {label: [] for label in rows}
        for k in range(n_seeds):
            for label, (pol, sub, ov) in rows.items():
                rd = run_dir(root, pol, cfg_name, k)
                cmds.append(f"cfgdp eval --run {rd} --episodes {n_episodes} --set test"
                            + (f" --out {rd / sub}" if sub != "eval" else "")
                            + (f" --record {scope.record}" if scope.record != FULL.record else "")
                            + "".join(f" {o}" for o in ov))
                if eval_processes > 1:
                    argv = eval_argv(rd, rd / sub, n_episodes, scope.record, ov)
                    out[label].append(json.loads(_in_processes(argv, eval_processes, rd / sub / "metrics.json")))
                    continue
                out[label].append(evaluate(trained(rd, ov), rd / sub, episodes=n_episodes, record=scope.record,
                                           overrides=ov, progress=progress, log=log))
        return out

    evals = evaluate_rows(table_rows)
    for label, (pol, _, _) in table_rows.items():  # each seed's Table I row, to its run's tracker
        for k, e in enumerate(evals[label]):
            tracking.log_run_summary(run_dir(root, pol, config_runs, k), e["summary"], f"table1/{label}",
                                     step=e["settings"]["checkpoint_step"])
    extra = evaluate_rows(scope.extra_rows(chosen_ov))
    ctrl_rows = {p: (p, scope.sub("eval"), ()) for p in scope.control_policies()}
    ctrl_evals = evaluate_rows(ctrl_rows, control_config, 1, control_episodes) if ctrl_rows else {}
    rep = scope.report_dir(reports_root, config_runs)
    rep.mkdir(parents=True, exist_ok=True)
    task = tasks.of(trained(cfg_run).cfg.sim)
    table = pooled_table(evals, task)
    table_extra = pooled_table(extra, task)
    table_ctrl = pooled_table(ctrl_evals, task)
    per_seed = per_seed_summaries({**evals, **extra}, task)
    paired = paired_table({**evals, **extra})
    chosen_label = "cfgdp (schedule chosen on selection)"
    # the chosen schedule against the paper's and the constant at its lambda_max, on the same poses
    vs_schedules = paired_table({k: v for k, v in {**evals, **extra}.items()
                                 if k in (chosen_label, "cfgdp (paper's schedule)", CONSTANT_ROW)},
                                refs=("cfgdp (paper's schedule)", CONSTANT_ROW)).get(chosen_label, {})
    K = trained(cfg_run).cfg.sim.cycles
    ceiling = task.memoryless_ceiling(trained(cfg_run).cfg.sim)
    fileio.write_json_atomic(rep / "table1.json", {"paper": table, "beyond": table_extra, "control": table_ctrl,
                                                   "per_seed": per_seed, "paired": paired,
                                                   "paired_schedules": vs_schedules,
                                                   "memoryless_ceiling": ceiling, "selected": chosen,
                                                   "best_by_formula": best, "decisions": study["decisions"],
                                                   "protocol": protocol(dataset, episodes, selection_episodes),
                                                   "scope": dataclasses.asdict(scope)})
    max_steps = trained(cfg_run).cfg.sim.max_steps
    plot_termination_hist(rep / "fig4_termination.png",
                            {p: np.concatenate([e["per_rollout"]["termination_step"] for e in evals[p]])
                             for p in table_rows}, max_steps=max_steps,
                            s_t0=trained(cfg_run).guidance.s_t0,
                            title=f"Fig. 4: termination steps (test set, all rollouts of {seeds} seed(s))")
    runs0 = {label: trained(run_dir(root, pol, config_runs, 0), ov) for label, (pol, _, ov) in table_rows.items()}
    fig3 = figure3(rep / "fig3_wrist.png", runs0, dataset, n_init=scope.fig3_inits, width=scope.fig3_width)
    figures = [(study_dir / "heatmap.png", rep / "fig7_lambda_study.png")]
    abl = ent = None
    if scope.lambda_sweep:
        cmds.append(f"cfgdp ablate-lambda --run {cfg_run} --data {data}"
                    + ("" if (scope.sweep_trials, scope.sweep_windows) == (FULL.sweep_trials, FULL.sweep_windows)
                       else f" --trials {scope.sweep_trials} --windows {scope.sweep_windows}"))
        abl = ablate_lambda.run_ablation(trained(cfg_run), dataset, cfg_run / "ablate_lambda",
                                         trials=scope.sweep_trials, max_windows=scope.sweep_windows,
                                         progress=progress, log=log)
        figures.append((cfg_run / "ablate_lambda" / "ablate_lambda.png", rep / "fig6_lambda_max.png"))
    if scope.entropy():
        ent_runs = [run_dir(root, p, config_runs, 0) for p in ENTROPY_POLICIES]
        sizes = ("" if (scope.entropy_episodes, scope.entropy_samples) == (FULL.entropy_episodes, FULL.entropy_samples)
                 else f" --episodes {scope.entropy_episodes} --samples {scope.entropy_samples}")
        cmds.append(f"cfgdp entropy --runs {' '.join(map(str, ent_runs))} --data {data} --out {rep / 'entropy'}" + sizes)
        # and cfgdp under the chosen schedule (the same numbers as in the one call below)
        cmds.append(f"cfgdp entropy --runs {cfg_run} --data {data} --out {rep / 'entropy_chosen'}" + sizes
                    + "".join(f" {o}" for o in chosen_ov))
        ent = entropy.run_entropy([trained(r) for r in ent_runs] + [trained(cfg_run, chosen_ov)], dataset,
                                  rep / "entropy", episodes=scope.entropy_episodes, samples=scope.entropy_samples,
                                  labels=list(ENTROPY_POLICIES) + [ENTROPY_CHOSEN], log=log)
        figures.append((rep / "entropy" / "entropy.png", rep / "fig5_entropy.png"))
    for src, dst in figures:
        dst.write_bytes(src.read_bytes())
    title = (f"# CFG-DP reproduction: config `{config}`" + (f", task `{task.name}`" if task.name != tasks.DEFAULT else "")
             + f", {seeds} training seed(s)")
    text = [title + (f", the `{scope.report}` scope" if scope.report else ""), "",
            *scope_lines(scope),
            *protocol_lines(dataset, data, episodes, selection_episodes, seeds,
                            timeout_s=max_steps / trained(cfg_run).cfg.sim.control_hz, task=task.name),
            "## Table I (test set)", "", table_md(table, seeds, task),
            *ceiling_lines(ceiling, K, table.get("dp")),
            answer_lines(table, table_extra, chosen, seeds,
                         {chosen_label: {**paired.get(chosen_label, {}), **vs_schedules}})]
    if table_extra:
        text += ["Beyond the paper (test set): " + beyond_sentence(table_extra, chosen), "",
                 table_md(table_extra, seeds, task)]
    if any(paired.values()):
        text += ["### Paired differences (test set)", "",
                 "Each row minus dp and minus cfgdp-nocfg in success (points), on the same test poses (paired "
                 "by rollout seed; training seed k of one row against training seed k of the other); 95 % "
                 "percentile bootstrap over the poses" + (" and the training seeds, then the t interval over "
                                                          "the per-seed differences" if seeds > 1 else "")
                 + " (metrics.paired_difference).", "", paired_md(paired, seeds)]
    sched_runs = {label: trained(run_dir(root, pol, config_runs, 0), ov)
                  for label, (pol, _, ov) in {**table_rows, **scope.extra_rows(chosen_ov)}.items() if pol == "cfgdp"}
    text += ["### The schedules at the decisions", "",
             *schedule_lines(sched_runs, study["decisions"], chosen, best, task)]
    if ctrl_evals:
        text += ["## The control (one cycle, nothing to count; test set, seed 0)", "",
                 f"The same recipe trained on demos with `{' '.join(CONTROL_OVERRIDES)}` "
                 f"(`{control_data_dir(data)}`: one tighten stroke, released at its top), "
                 f"{control_episodes} test rollouts each. Every policy should succeed here: a policy that "
                 "fails the control has a bug or cannot do the task at all, not an aliasing problem.", "",
                 table_md(table_ctrl, 1, task)]
    text += ["## The lambda schedule on the selection set", "",
             f"The paper's formula lambda = lambda_max * sigmoid((S_t - S_t0) / tau) over S_t0 x tau x "
             f"lambda_max (tau in {{{', '.join(f'{t:g}' for t in scope.study_taus)}}}, lambda_max in "
             f"{{{', '.join(f'{v:g}' for v in scope.study_lambda_max)}}}), the normalised reading "
             f"(S_t / L against 1) and the constant; "
             f"{selection_episodes} selection rollouts per setting (max {study['settings']['max_steps']} "
             f"steps), cfgdp seed 0 (`cfgdp lambda-study`). Chosen (best selection success among the "
             f"truly dynamic schedules, lambda at the {task.decision_name} <= {lambda_study.DYNAMIC_FRACTION:g} lambda_max; "
             f"ties by validation MSE): **{chosen['label']}** ({chosen['schedule_class']}), "
             f"{100 * chosen['success_rate']['value']:.0f} % [{100 * chosen['success_rate']['lo']:.0f}, "
             f"{100 * chosen['success_rate']['hi']:.0f}] on the selection set.", "",
             "![fig7](fig7_lambda_study.png)", "", "Best five settings (selection set):", "",
             f"| setting | success | {task.metric(task.decision_metric).column} | val MSE | lambda at the "
             f"{task.decision_name} | class |",
             "| --- | --- | --- | --- | --- | --- |",
             *[f"| {r['label']} | {100 * r['success_rate']['value']:.0f} % | {100 * r[task.decision_metric]['value']:.0f} % | "
               f"{r.get('mse_exec', float('nan')):.4f} | {r['lambda_at_grasp']:.2f} | {r['schedule_class']} |"
               for r in lambda_study.best_rows(study)],
             "", f"The whole grid: `{study_dir / 'table.md'}`.", "",
             "## Fig. 3: wrist joint trajectories (closed loop from validation initial conditions)", "",
             "![fig3](fig3_wrist.png)", "", "```", json.dumps(fig3), "```", "",
             "## Fig. 4: termination-step distribution (test set, all rollouts of all seeds)", "",
             "![fig4](fig4_termination.png)", ""]
    if ent is not None:
        text += ["## Fig. 5: conditional entropy H(A_t | O_t) (sum over the 7 dimensions)", "",
                 f"Estimator: {ent['estimator']}; {len(ent['episodes'])} validation episodes, every "
                 f"{ent['stride']}th frame.", "",
                 "![fig5](fig5_entropy.png)", "",
                 "| run | mean H_sum, first action (nats) | last 10 steps | executed chunk | last 10 steps |",
                 "| --- | --- | --- | --- | --- |"]
        text += [f"| {k} | {v['mean_H_sum']:.3f} | {v['mean_H_sum_last10']:.3f} | {v['mean_H_chunk_sum']:.3f} | "
                 f"{v['mean_H_chunk_sum_last10']:.3f} |" for k, v in ent["runs"].items()]
        text += [""]
    if abl is not None:
        text += ["## Fig. 6: validation MSE against lambda_max (the paper's schedule)", "",
                 "![fig6](fig6_lambda_max.png)", "",
                 f"argmin lambda_max (executed actions): {abl['argmin_lambda_max']:.2f} "
                 f"(MSE {abl['argmin_mse_exec']:.4f}); whole horizon: {abl['argmin_lambda_max_horizon']:.2f}.", ""]
    text += [*films_section(root, config_runs, rep, chosen_ov, scope=scope, progress=progress, log=log),
             "## Appendix: per-seed rows (test set)", "", *per_seed_lines(per_seed, task),
             "## Commands", "", "```", *cmds, "```", "",
             f"Total wall time of this `cfgdp paper` call: {time.time() - t_start:.0f} s.", ""]
    fileio.write_text_atomic(rep / "REPORT.md", "\n".join(text))
    log(f"report -> {rep / 'REPORT.md'}")
    return rep / "REPORT.md"
