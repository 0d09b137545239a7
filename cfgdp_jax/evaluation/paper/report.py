"""REPORT.md's parts: Table I and the paired differences, the schedules' lambda at the
decisions, the protocol, the answer, the ceiling, Fig. 3 and the films' section."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from cfgdp_jax import fileio, tasks
from cfgdp_jax.evaluation import closed_loop, film, lambda_study, metrics
from cfgdp_jax.evaluation.tables import markdown_table, metrics_table
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.policies.api import load_run
from cfgdp_jax.sim.scripted import cached_env
from cfgdp_jax.sim.spec import JOINT_NAMES
from cfgdp_jax.evaluation.paper.scope import (POLICIES, CONSTANT_ROW, REFERENCE_ROWS, WRIST, Scope, FULL,
    run_dir, film_rows)

_log = logging.getLogger(__name__)


def metrics_of(e: dict) -> dict:
    """The task's per-rollout results of one metrics.json dict (its per-rollout arrays)."""
    return {k: np.asarray(v, np.float64 if k == "extra_rotation" else None) for k, v in e["per_rollout"].items()}


def pooled_table(evals: dict, task=None) -> dict:
    """label -> {metric: mean over seeds, 95 % interval over seeds and rollouts, seed range}
    (metrics.summarize_seeds of the task's metrics; None: the default task) for evals: label ->
    [metrics.json dict per training seed]."""
    return {label: metrics.summarize_seeds([metrics_of(e) for e in per_seed], task)
            for label, per_seed in evals.items()}


def per_seed_summaries(evals: dict, task=None) -> dict:
    """label -> [metrics.summarize of each training seed's evaluation] (the appendix rows)."""
    return {label: [metrics.summarize(metrics_of(e), task) for e in per_seed] for label, per_seed in evals.items()}


def table_md(table: dict, seeds: int, task=None) -> str:
    """Table I: a column per metric the task declares for it (Metric.table)."""
    return "\n".join(metrics_table(table, metrics.declared(task), seeds)) + "\n"


# the success metrics paired_table compares (per_rollout field, column name)
PAIRED_METRICS = (("success", "exactly K"), ("success_at_least", "at least K"))


def paired_table(evals: dict, refs=REFERENCE_ROWS) -> dict:
    """label -> {ref: {metric: metrics.paired_difference}} for every row of evals (label ->
    [metrics.json dict per training seed]) against each reference row present (dp, cfgdp-nocfg):
    the difference in success on the same test poses, paired by rollout seed."""
    out = {}
    for label, per_seed in evals.items():
        row = {}
        for ref in refs:
            if ref not in evals or ref == label or len(evals[ref]) != len(per_seed):
                continue
            row[ref] = {k: metrics.paired_difference(
                [e["per_rollout"]["seed"] for e in per_seed], [np.asarray(e["per_rollout"][k], np.float64) for e in per_seed],
                [e["per_rollout"]["seed"] for e in evals[ref]],
                [np.asarray(e["per_rollout"][k], np.float64) for e in evals[ref]]) for k, _ in PAIRED_METRICS}
        out[label] = row
    return out


def paired_md(paired: dict, seeds: int) -> str:
    """The paired differences as a markdown table (points of success, 95 % intervals)."""
    refs = [r for r in REFERENCE_ROWS if any(r in v for v in paired.values())]
    header = ["row"] + [f"vs {r} ({name})" for r in refs for _, name in PAIRED_METRICS]
    rows = []
    for label, row in paired.items():
        cells = [label]
        for r in refs:
            for k, _ in PAIRED_METRICS:
                d = row.get(r, {}).get(k)
                if d is None:
                    cells.append("-")
                    continue
                c = f"{100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
                if seeds > 1 and d["t_lo"] is not None:
                    c += f" t [{100 * d['t_lo']:+.1f}, {100 * d['t_hi']:+.1f}]"
                cells.append(c)
        rows.append(cells)
    return "\n".join(markdown_table(header, rows)) + "\n"


def schedule_lines(runs: dict, decisions: dict, chosen: dict, best: dict, task=None) -> list[str]:
    """Each cfgdp row's lambda at the decisions (the task's first decision, e.g. the grasp, and
    the cycle ends; task None: the default task) and its class (lambda_study.classify_schedule),
    and how the chosen schedule was picked."""
    task = task or tasks.get(tasks.DEFAULT)
    first, g = task.decision_name, lambda_study.decision_key(task)
    lines = [f"Where the decisions fall (train demos, means): the {first} at S_t = {decisions[g]:.1f} "
             f"({decisions[g + '_min']:.0f}-{decisions[g + '_max']:.0f}), the cycle ends at "
             + ", ".join(f"{v:.1f}" for v in decisions["cycle ends"])
             + f". A schedule counts as dynamic only if lambda at the first decision (the {first}) is "
             f"<= {lambda_study.DYNAMIC_FRACTION:g} lambda_max; otherwise it is constant-like.", "",
             f"| row | schedule | lambda at the {first} | lambda at the cycle ends | class |",
             "| --- | --- | --- | --- | --- |"]
    for label, run in runs.items():
        g = run.guidance
        const = g.mode == "constant"
        at = lambda_study.schedule_at_decisions(float(g.lambda_max), float(g.s_t0), float(g.tau), const, decisions)
        sched = (f"constant {float(g.lambda_max):g}" if const else
                 f"lambda_max {float(g.lambda_max):g}, S_t0 {float(g.s_t0):.1f}, tau {float(g.tau):g}")
        lines.append(f"| {label} | {sched} | {at['lambda_at_grasp']:.2f} | "
                     + ", ".join(f"{v:.2f}" for v in at["lambda_at_cycle_ends"]) + f" | {at['schedule_class']} |")
    lines.append("")
    if chosen is not best:
        lines += [f"The best schedule on the selection set by its formula, **{best['label']}** "
                  f"({100 * best['success_rate']['value']:.0f} %), is constant-like (lambda {best['lambda_at_grasp']:.2f} "
                  f"at the {first}): the chosen row is the best truly dynamic one.", ""]
    elif chosen.get("schedule_class") != "dynamic":
        lines += ["No schedule of the study is truly dynamic: the chosen row is constant-like.", ""]
    return lines


def figure3(path: Path, runs: dict, dataset, *, n_init: int = 3, max_steps: int | None = None,
            width: int | None = None) -> dict:
    """Closed-loop rollouts of each run from the first n_init validation episodes' initial
    conditions (their seeds: the same workpiece pose), wrist joints against time, the demo
    overlaid. width: roll out that many environments (the last seed repeated, its copies not
    shown), so that the closed loop's compiled functions are those of evaluations of `width`
    rollouts. Returns {policy: {"seeds", "cycles", "length"}}."""
    val = dataset.val_episodes()[:n_init]
    seeds = [int(dataset.meta[e]["seed"]) for e in val]
    loop_seeds = seeds + seeds[-1:] * max(0, (width or 0) - len(seeds))
    plt = pyplot()
    fig, axes = plt.subplots(len(WRIST), len(runs), figsize=(4 * len(runs), 5), squeeze=False, sharey="row")
    info = {}
    for j, (pol, run) in enumerate(runs.items()):
        env = cached_env(run.cfg.sim)
        res = closed_loop.closed_loop(env, closed_loop.policy_controller(run), loop_seeds, max_steps=max_steps)
        info[pol] = {"seeds": seeds, "cycles": res.traces["cycles"][:, -1].tolist(),
                     "length": [closed_loop.episode_end(res, i) for i in range(len(seeds))]}
        for r, d in enumerate(WRIST):
            ax = axes[r][j]
            for i, e in enumerate(val):
                T = closed_loop.episode_end(res, i)
                demo = dataset.qpos[dataset.episode_slice(int(e)), d]
                ax.plot(np.arange(len(demo)), demo, color=f"C{i}", ls=":", lw=1)
                ax.plot(np.arange(T), res.traces["qpos"][i, :T, d], color=f"C{i}", lw=1.2,
                        label=f"seed {seeds[i]}: {int(res.traces['cycles'][i, T - 1])} cycles")
            if r == 0:
                ax.set_title(pol, fontsize=9)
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


def films_section(root: Path, config: str, rep: Path, chosen_ov: tuple = (), *, scope: Scope = FULL,
                  progress: bool = True, log=_log.info) -> list[str]:
    """Rollout films of film_rows(scope) from scope.films of scope.film_seeds SELECTION initial
    conditions where their outcomes differ (evaluation/film.paper_films; its first three rows
    rank them) -> rep/films/; returns the report's markdown lines (animated preview embedded,
    MP4s linked)."""
    runs = {label: load_run(run_dir(root, pol, config, 0), overrides=ov)
            for label, (pol, ov) in film_rows(scope, chosen_ov).items()
            if (run_dir(root, pol, config, 0) / "checkpoints").is_dir()}
    res = film.paper_films(runs, rep / "films", n_select=scope.film_seeds, n_films=scope.films,
                           stride=scope.film_stride, progress=progress, log=log)
    tm, k = res["timing"], res["stride"]
    which = {1: "the one", 2: "the two", 3: "the three"}.get(len(res["chosen"]), f"the {len(res['chosen'])}")
    lines = ["## Rollout films", "",
             f"Side by side, {' | '.join(runs)}, from the same initial condition: {which} of "
             f"{len(res['seeds'])} selection initial conditions (PRNGKey(20_000_000 + i), disjoint from the "
             "test set above) where the outcomes differ most. Third-person view rendered after the fact "
             f"from the recorded states (`cfgdp video`), every {k}{ {1: 'st', 2: 'nd', 3: 'rd'}.get(k, 'th')} "
             f"control step ({k}x real time). Preview (first film):", "",
             "![film preview](films/preview.webp)", "",
             "| initial condition | film | " + " | ".join(runs) + " |", "| --- | --- |" + " --- |" * len(runs)]
    for sd, f in zip(res["chosen"], res["films"]):
        lines.append(f"| seed {sd} | [MP4](films/{Path(f['path']).name}) ({f['codec']}) | "
                     + " | ".join(res["outcomes"][l][sd] for l in runs) + " |")
    lines += ["", f"Films: {tm['films_s']:.0f} s for {tm['rendered_views']} rendered 640x360 views "
              f"({tm['views_per_s']:.0f} views/s with encoding); the selection rollouts {tm['selection_rollouts_s']:.0f} s.", ""]
    fileio.write_json_atomic(rep / "films" / "films.json", res)
    return lines


def protocol(dataset, episodes: int, selection_episodes: int) -> dict:
    seeds = closed_loop.dataset_seeds(dataset)
    return {"demos": {"episodes": dataset.num_episodes, "seed_min": min(seeds) if seeds else None,
                      "seed_max": max(seeds) if seeds else None},
            "selection": {"first_seed": closed_loop.SEED_SETS["selection"], "per_setting": selection_episodes},
            "test": {"first_seed": closed_loop.SEED_SETS["test"], "per_run": episodes},
            "dev": {"first_seed": closed_loop.SEED_SETS["dev"], "used": False}}


def protocol_lines(dataset, data: str, episodes: int, selection_episodes: int, seeds: int,
                   timeout_s: float = 60.0, task: str = tasks.DEFAULT) -> list[str]:
    pr = protocol(dataset, episodes, selection_episodes)
    d = pr["demos"]
    return ["Protocol: three disjoint sets of initial conditions (checked at the start of the run).", "",
            f"- demos (train/validation): `{data}`, {d['episodes']} episodes "
            f"({len(dataset.val_episodes())} validation), simulator seeds {d['seed_min']}-{d['seed_max']};",
            f"- selection: PRNGKey({pr['selection']['first_seed']:_} + i); every setting that is chosen "
            f"(here the lambda schedule, {selection_episodes} rollouts per setting; the films' initial "
            "conditions) is chosen on it;",
            f"- test: PRNGKey({pr['test']['first_seed']:_} + i), {episodes} rollouts per trained run; "
            "only reported, nothing is chosen on it (a fresh range: the former test range "
            f"PRNGKey({closed_loop.DEV_SEED_BASE:_} + i), looked at while the project was developed, is now the "
            "dev set and plays no part here).", "",
            f"Table cells: the mean over {seeds} training seed(s) and a 95 % interval "
            + ("over seeds and rollouts (two-stage bootstrap: seeds, then rollouts; "
               "metrics.hierarchical_bootstrap), then `t [..]`, the Student-t interval over the per-seed "
               "values (the seeds as the only unit), and the range over seeds in brackets" if seeds > 1 else
               "over rollouts (Wilson for rates, percentile bootstrap for means)")
            + ". Success counts exactly K cycles (the paper's), and also at least K cycles, then released "
            f"and retracted. Completion time is over ALL rollouts, a timeout counted at the limit ({timeout_s:g} s) "
            "and the timeouts listed apart, and over the successes alone"
            + ("; 'extra rotation' is the bolt turned beyond K strokes / 60 deg, so "
               "strokes that stop short of the 45 deg count show (a demo of the default task scores ~0, "
               "of the `legacy` task ~0.06: its strokes turn the bolt ~61.8 deg)." if task == tasks.DEFAULT else
               f" (task `{task}`: a cycle is one counted repetition of its action, docs/{task}.md)."), ""]


def answer_lines(table: dict, extra: dict, chosen: dict, seeds: int, paired: dict | None = None) -> str:
    """The paper's comparison, answered from the test set: does CFG-DP with the schedule chosen
    on the selection set beat cfgdp-nocfg and DP, the paper's schedule and the constant at its
    lambda_max? paired: row -> {other row: {"success": metrics.paired_difference}} of the chosen
    row (paired_table, plus the paper's schedule and the constant); where a pair is there the
    verdict reads its interval (on the same poses), else the rows' own intervals."""
    def sr(row):
        v = row["success_rate"]
        return v["value"], v["lo"], v["hi"]

    a = sr(table["cfgdp (schedule chosen on selection)"])
    mine = (paired or {}).get("cfgdp (schedule chosen on selection)", {})
    lines = []
    for name, row in (("dp", table.get("dp")), ("cfgdp-nocfg", extra.get("cfgdp-nocfg")),
                      ("cfgdp (paper's schedule)", table["cfgdp (paper's schedule)"]),
                      (CONSTANT_ROW, extra.get(CONSTANT_ROW))):
        if row is None:  # not trained in this scope
            continue
        b = sr(row)
        d = mine.get(name, {}).get("success")
        if d is not None:
            verdict = ("higher (paired interval above 0)" if d["lo"] > 0 else "lower (paired interval below 0)"
                       if d["hi"] < 0 else "not distinguishable (the paired interval holds 0)")
            diff = f"{100 * d['diff']:+.1f} points, paired [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
        else:
            verdict = ("higher, intervals apart" if a[1] > b[2] else "lower, intervals apart" if a[2] < b[1]
                       else "not distinguishable (intervals overlap)")
            diff = f"{100 * (a[0] - b[0]):+.1f} points"
        lines.append(f"{name} {100 * b[0]:.1f} % [{100 * b[1]:.1f}, {100 * b[2]:.1f}]: {verdict} ({diff})")
    return ("**The paper's comparison on the test set.** CFG-DP with the schedule chosen on the "
            f"selection set ({chosen['label']}, {chosen.get('schedule_class', 'dynamic')}): "
            f"{100 * a[0]:.1f} % [{100 * a[1]:.1f}, {100 * a[2]:.1f}] "
            "success, against " + "; ".join(lines) + ".\n")


def ceiling_lines(ceiling: float | None, k: int, dp_row: dict | None) -> list[str]:
    """The memoryless ceiling beside DP (Task.memoryless_ceiling; the screwing task with the
    return stroke, where the K + 1 decision states look alike)."""
    if ceiling is None:
        return []
    line = (f"**The memoryless ceiling** (K = {k}): a policy without memory or S_t that must choose \"again or "
            f"stop\" at K + 1 look-alike states succeeds at most K^K / (K+1)^(K+1) = {100 * ceiling:.1f} %")
    if dp_row is not None:
        v = dp_row["success_rate"]
        line += f"; dp: {100 * v['value']:.1f} % [{100 * v['lo']:.1f}, {100 * v['hi']:.1f}]"
    return [line + ".", ""]


def beyond_sentence(extra: dict, chosen: dict) -> str:
    """What the rows beyond the paper are."""
    parts = []
    ablations = [label for label in extra if label in POLICIES]
    if ablations:
        parts.append(f"the ablations ({', '.join(ablations)}) in closed loop")
    if CONSTANT_ROW in extra:
        parts.append(f"cfgdp with a constant lambda = {chosen['lambda_max']:g}, the chosen schedule's lambda_max "
                     "(the same trained run, `policy.lambda_mode=constant`): dynamic against constant at the same "
                     "lambda_max")
    if "act + S_t (act-step)" in extra:
        parts.append("ACT with S_t as an input token (`act.step_token=true`, its own training)")
    if "act (z ~ prior)" in extra:
        parts.append("the act run with z drawn from the prior N(0, I) at every call (`act.z_mode=prior`): "
                     "stochastic where act (z = 0) is deterministic")
    return "; ".join(parts) + "."


def per_seed_lines(per_seed: dict, task=None) -> list[str]:
    """The appendix: a row per training seed of each row, a column per Table I metric."""
    cols = [d for d in metrics.declared(task) if d.table]
    f = lambda e, pct=False: "n/a" if e["value"] is None else (f"{100 * e['value']:.1f} %" if pct else f"{e['value']:.2f}")  # noqa: E731
    lines = ["| row | seed | " + " | ".join(d.column for d in cols) + " |", "|" + " --- |" * (len(cols) + 2)]
    for label, rows in per_seed.items():
        for k, r in enumerate(rows):
            lines.append(f"| {label} | {k} | " + " | ".join(f(r[d.key], d.is_rate) for d in cols) + " |")
    return lines + [""]
