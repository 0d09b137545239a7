"""`cfgdp paper`: everything of the paper's experiment section, then reports/<config>/REPORT.md.

    cfgdp paper --config tiny --seeds 1 [--data data/screw] [--episodes 300]
                [--selection-episodes 30] [--control-episodes 100 | --no-control]
                [--quick] [--policies dp,cfgdp,...]

--quick (Scope QUICK): the shortest job that shows Table I's effect, DP against CFG-DP with the
schedule chosen on the selection set (no ACT, ablations, control, Fig. 5 or 6; a lambda study of
14 settings; 100 test rollouts a row) -> reports/<config>-quick/REPORT.md. Its trainings are the
whole paper's, so a later `cfgdp paper` reuses them.

--config tiny (Scope TINY, PRESET_SCOPES): the smoke test, every section of the whole paper at
small sizes (20 test rollouts a row, a 14-setting study, one film, ...; docs/evaluation.md,
"The tiny smoke scope") -> reports/tiny/REPORT.md.

The protocol: three disjoint sets of initial conditions (checked at the start, with the dev
set): the demos (train/validation), the SELECTION set (PRNGKey(20_000_000 + i)), on which every
choice is made, and the TEST set (PRNGKey(30_000_000 + i)), which only reports. The dev set
(PRNGKey(10_000_000 + i), the former test range, seen while the project was developed) plays
no part in it.

1. Trains, for each seed k < --seeds and each policy of POLICIES, runs/<policy>-<config>-seed<k>
   (training/train.train_run: resumes, so a finished run is reused when its settings are the
   ones it would train, and refused, exit 2 naming the fields, when not); with the control (default)
   also dp, act and cfgdp on the one-cycle control (CONTROL_OVERRIDES: one tighten stroke, released
   at its top, so no decision state looks like another; demos in <data>-control, written if
   missing) as runs/<policy>-<config>-control-seed0.
2. Selection: the lambda study (evaluation/lambda_study.py) of the cfgdp run of seed 0 on the
   selection set; the truly dynamic schedule (sigmoid or normalised reading, lambda at the
   first decision <= 0.9 lambda_max: lambda_study.choose_schedule) with the best selection
   success becomes the Table I row "cfgdp (schedule chosen on selection)", and a constant
   lambda at its lambda_max a row beyond the paper.
3. Test: `cfgdp eval` (reused when complete) of every Table I row and of the rows beyond it
   (EXTRA_ROWS) for every seed, --episodes test rollouts each; the control runs.
4. Figures: Fig. 3 (wrist joints of closed-loop rollouts from validation initial conditions,
   the demonstration overlaid), Fig. 4 (termination steps of all test rollouts of all seeds),
   Fig. 5 (conditional entropy of cfgdp-nocfg, cfgdp-nostep and cfgdp, seed 0, first action and
   executed chunk, bootstrap bands), Fig. 6 (validation MSE against lambda_max, the paper's
   schedule), the lambda-study heat-map, the films (selection initial conditions).
5. REPORT.md: the protocol, Table I (per metric the mean over seeds and a 95 % interval over
   seeds and rollouts, metrics.summarize_seeds; with several seeds the over-seed t interval
   too), success exactly K and at least K, completion time over all rollouts and over the
   successes, the memoryless ceiling beside DP, the answer to the paper's comparison, the rows
   beyond the paper, paired differences of every row against dp and cfgdp-nocfg on the same
   test poses, each schedule's lambda at the decisions, the control, per-seed rows in an
   appendix, the commands.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shlex
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import checkpoint, distributed, fileio, tasks, tracking
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.data.demos import make_demos
from cfgdp_jax.evaluation import ablate_lambda, closed_loop, entropy, film, lambda_study, metrics
from cfgdp_jax.evaluation.evaluate import EVAL_VERSION, evaluate, plot_termination_hist
from cfgdp_jax.evaluation.tables import markdown_table, metrics_table
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.policies.api import LoadedRun, batched_act, inference_params, load_run, with_overrides
from cfgdp_jax.policies.base import spec_cameras
from cfgdp_jax.sim.rollout import cached_env
from cfgdp_jax.sim.spec import JOINT_NAMES
from cfgdp_jax.training.train import check_run_data, check_run_settings, make_train, resolve_config, train_run

_log = logging.getLogger(__name__)

# what the paper trains, in report order (act-step beyond the paper: ACT with S_t as an input token)
POLICIES = ("dp", "act", "act-step", "cfgdp", "cfgdp-nocfg", "cfgdp-nostep")
TABLE_POLICIES = ("dp", "act", "cfgdp")


def policy_settings(pol: str) -> tuple[str, ...]:
    """The key=value settings that train the paper's policy `pol` (its policy.name, and for a
    variant such as act-step its settings: config.policy_settings)."""
    return config_lib.policy_settings(pol)


def train_flags(pol: str) -> str:
    """`--policy NAME[ settings]` of the `cfgdp train` command that trains the paper's `pol`."""
    sets = policy_settings(pol)
    name = next(o.split("=", 1)[1] for o in sets if o.startswith("policy.name="))
    return f"--policy {name}" + "".join(f" {o}" for o in sets if not o.startswith("policy.name="))


# Beyond the paper: Table I rows for the ablations, the lambda schedule and ACT (label -> (run's
# policy, eval sub-directory, inference overrides)). With the paper's sigmoid and S_t0 = mean
# episode length, lambda ~ 0 until the end, so "cfgdp" acts as its unconditional branch early;
# a constant lambda at the chosen schedule's lambda_max (Scope.extra_rows adds it) gives the step
# condition that weight at every step: dynamic against constant at the same lambda_max. ACT + S_t
# and ACT with z drawn from the prior tell ACT's failure from its determinism.
CONSTANT_ROW = "cfgdp, constant lambda (chosen lambda_max)"
EXTRA_ROWS = {"cfgdp-nocfg": ("cfgdp-nocfg", "eval", ()),
              "cfgdp-nostep": ("cfgdp-nostep", "eval", ()),
              CONSTANT_ROW: ("cfgdp", "eval_lambda_constant", ("policy.lambda_mode=constant",)),
              "act + S_t (act-step)": ("act-step", "eval", ()),
              "act (z ~ prior)": ("act", "eval_z_prior", ("act.z_mode=prior",))}
# the rows paired differences are taken against (paired_table)
REFERENCE_ROWS = ("dp", "cfgdp-nocfg")
ENTROPY_POLICIES = ("cfgdp-nocfg", "cfgdp-nostep", "cfgdp")
ENTROPY_CHOSEN = "cfgdp (chosen schedule)"  # Fig. 5's fourth curve: the cfgdp run under the chosen schedule
WRIST = (4, 5)  # wrist_pitch, wrist_roll (spec.JOINT_NAMES)


@dataclasses.dataclass(frozen=True)
class Scope:
    """What one `cfgdp paper` trains, studies and reports.

    name: "" for the whole paper; otherwise the suffix of its lambda study
    (RUN/lambda_study_<name>) and of its test evaluations (RUN/eval_<name>, ...), so that a
    scope's results never clash with another's (e.g. 100 test rollouts against the whole paper's
    300) while the trainings are shared. report: the suffix of its report directory
    (reports/<config>-<report>; "" for reports/<config>). policies: the trained policies (a
    subset of POLICIES, with cfgdp: the lambda study and the chosen schedule's row need it);
    the rows, the control, Fig. 5 and the films keep those of them they need; control_rows:
    the policies the control trains (of TABLE_POLICIES, those in `policies`); skip_rows: rows
    beyond the paper (EXTRA_ROWS) left out although their run is trained. study_taus / study_lambda_max: the lambda study's grid (lambda_study.grid,
    over all five S_t0 candidates, plus the normalised reading and the constant).
    lambda_sweep: Fig. 6 (validation MSE against lambda_max). episodes: TEST rollouts per row
    (`cfgdp paper --episodes` replaces it); selection_episodes: SELECTION rollouts per setting of
    the lambda study; control_episodes: test rollouts per control run; record: the first
    rollouts of each evaluation kept as MCAP + MP4.
    The sizes of the rest: study_trials sampling trials for the study's validation MSE, its
    closed loops of at most study_batch_envs environments; sweep_trials for Fig. 6's over at
    most sweep_windows validation windows; Fig. 5 over entropy_episodes validation episodes,
    entropy_samples sampled chunks a frame; Fig. 3 from fig3_inits validation initial
    conditions (in closed loops of fig3_width environments, figure3); the films from film_seeds
    selection initial conditions, `films` of them filmed, every film_stride-th step; the
    estimate's warm-up times warmup_steps training steps after settle_steps untimed ones.
    note: the report's sentence on the scope (scope_lines)."""

    name: str = ""
    report: str = ""
    policies: tuple = POLICIES
    control: bool = True
    control_rows: tuple = TABLE_POLICIES
    skip_rows: tuple = ()
    study_taus: tuple = lambda_study.TAUS
    study_lambda_max: tuple = lambda_study.LAMBDA_MAX
    lambda_sweep: bool = True
    episodes: int = 300
    selection_episodes: int = 30
    control_episodes: int = 100
    record: int = 3
    study_trials: int = 2
    sweep_windows: int = 256
    sweep_trials: int = 10
    entropy_episodes: int = 20
    entropy_samples: int = 100
    fig3_inits: int = 3
    fig3_width: int | None = None
    study_batch_envs: int = 600
    film_seeds: int = 8
    films: int = 3
    film_stride: int = 2
    settle_steps: int = 5
    warmup_steps: int = 15
    note: str = "The whole paper (`make paper`) reuses these trainings."

    def __post_init__(self):
        for f in ("episodes", "selection_episodes", "control_episodes", "study_trials", "sweep_trials",
                  "sweep_windows", "entropy_episodes", "fig3_inits", "film_seeds", "films", "film_stride",
                  "warmup_steps"):
            if getattr(self, f) < 1:
                raise ConfigError(f"paper scope {f}={getattr(self, f)}: must be >= 1")
        if self.entropy_samples < 2 or self.settle_steps < 0 or self.record < 0 or self.films > self.film_seeds:
            raise ConfigError(f"paper scope: entropy_samples={self.entropy_samples} must be >= 2, "
                              f"settle_steps={self.settle_steps} >= 0, record={self.record} >= 0, films={self.films} <= "
                              f"film_seeds={self.film_seeds}")
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or len(set(self.policies)) != len(self.policies):
            raise ConfigError(f"--policies={','.join(self.policies)}: each one of {', '.join(POLICIES)}, "
                              "none twice")
        if "cfgdp" not in self.policies:
            raise ConfigError(f"--policies={','.join(self.policies)}: must include cfgdp (the lambda study "
                              "and Table I's chosen schedule are of its run)")

    def sub(self, name: str) -> str:
        """A run's sub-directory of this scope (eval, lambda_study, ...)."""
        return f"{name}_{self.name}" if self.name else name

    def report_dir(self, reports_root, config: str) -> Path:
        return Path(reports_root) / (f"{config}-{self.report}" if self.report else config)

    def table_rows(self, chosen_ov: tuple = ()) -> dict:
        """Table I's rows: label -> (run's policy, eval sub-directory, inference overrides)."""
        rows = {"dp": ("dp", "eval", ()), "act": ("act", "eval", ()),
                "cfgdp (paper's schedule)": ("cfgdp", "eval", ()),
                "cfgdp (schedule chosen on selection)": ("cfgdp", "eval_selected_lambda", tuple(chosen_ov))}
        return {label: (p, self.sub(d), ov) for label, (p, d, ov) in rows.items() if p in self.policies}

    def extra_rows(self, chosen_ov: tuple = ()) -> dict:
        """The rows beyond the paper (EXTRA_ROWS) whose run this scope trains; the constant row at
        the lambda_max of the chosen schedule's overrides (the run's own without them), in a
        directory of that value."""
        out = {}
        for label, (p, d, ov) in EXTRA_ROWS.items():
            if p not in self.policies or label in self.skip_rows:
                continue
            if label == CONSTANT_ROW:
                lm = [o for o in chosen_ov if o.startswith("policy.lambda_max=")]
                if lm:
                    ov, d = ov + (lm[-1],), f"{d}_{lm[-1].split('=', 1)[1]}"
            out[label] = (p, self.sub(d), ov)
        return out

    def control_policies(self) -> tuple:
        """The policies trained and evaluated on the control: control_rows' that the scope trains."""
        return tuple(p for p in self.control_rows if p in self.policies) if self.control else ()

    def entropy(self) -> bool:
        """Fig. 5 compares cfgdp-nocfg, cfgdp-nostep and cfgdp (the paper's schedule and the chosen
        one): only when all three are trained."""
        return all(p in self.policies for p in ENTROPY_POLICIES)

    def study_settings(self) -> int:
        """The number of settings of the lambda study's grid."""
        return len(lambda_study.grid({n: 0.0 for n in lambda_study.S_T0_NAMES}, taus=self.study_taus,
                                     lambda_max=self.study_lambda_max).label)

    def chunks(self) -> dict:
        """Sampled action chunks (the estimate's unit) of the Fig. 6 sweep (22 lambdas x trials x
        windows), of one study setting's validation MSE (trials x lambda_study's 256 windows) and
        of Fig. 5 (3 runs and the chosen schedule x episodes x ~ENTROPY_FRAMES frames x samples,
        x2: batch pad)."""
        return {"sweep": len(ablate_lambda.lambda_grid()) * self.sweep_trials * self.sweep_windows,
                "study_per_setting": self.study_trials * STUDY_WINDOWS,
                "entropy": (len(ENTROPY_POLICIES) + 1) * self.entropy_episodes * ENTROPY_FRAMES
                * self.entropy_samples * 2}


# The whole paper, and the shortest job that shows its Table I's effect: DP against CFG-DP with
# the schedule chosen on the selection set, one seed, no ACT, ablations or control, a lambda
# study over tau = 1 and lambda_max in {1.1 (the paper's), 1.5}, 100 test rollouts per row.
FULL = Scope()
QUICK = Scope("quick", "quick", policies=("dp", "cfgdp"), control=False, study_taus=(1.0,),
              study_lambda_max=(1.1, 1.5), lambda_sweep=False, episodes=100)
# The `tiny` preset's smoke test: every section of the whole paper (all policies but act-step,
# a training of its own; the control with its cfgdp row; every row but act with z ~ prior, an
# ACT closed loop of its own; Figs. 3-6, the films) at sizes that run
# end to end in minutes on a 2-core CPU: QUICK's 14-setting study, a few rollouts a row, one
# film, Figs. 5 and 6 on few samples. Compiles cost more than rollouts here, so every closed
# loop rolls out 21 environments: a test evaluation (of a row or of the control), Fig. 3, the
# films' selection rollouts and the study (7 settings x 3 rollouts a loop, two loops) share one
# compiled physics step per task and one compiled policy call per architecture
# (policies/api.shared_fn). Its runs are the tiny preset's own (runs/<policy>-tiny-seed<k>),
# its evaluations in RUN/eval_smoke, ...
TINY = Scope("smoke", "", policies=tuple(p for p in POLICIES if p != "act-step"), control_rows=("cfgdp",),
             skip_rows=("act (z ~ prior)",),
             study_taus=(1.0,), study_lambda_max=(1.1, 1.5), episodes=21, selection_episodes=3, control_episodes=21,
             record=1, study_trials=1, sweep_trials=2, sweep_windows=32, entropy_episodes=2, entropy_samples=16,
             fig3_inits=2, fig3_width=21, study_batch_envs=21, film_seeds=21, films=1, film_stride=4,
             settle_steps=1, warmup_steps=3,
             note="The `tiny` preset's smoke test of the whole pipeline at small sizes: its numbers show that "
                  "every step runs, not how the methods compare.")
# the scope a preset's `cfgdp paper` runs in place of FULL (scope_of, for_config)
PRESET_SCOPES = {"tiny": TINY}


def run_dir(runs_root: Path, policy: str, config: str, seed: int) -> Path:
    return runs_root / f"{policy}-{config}-seed{seed}"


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


# How much work `cfgdp paper` does besides training, for the time estimate (Scope.chunks):
# the lambda study's validation windows (lambda_study.run_study's default), the entropy's frames
# per episode (~145 steps at stride 4), the lambda study's timeout (at most sim.max_steps).
STUDY_WINDOWS = 256
ENTROPY_FRAMES = 35
STUDY_MAX_STEPS = 300
COMPILE_THREADS = 2  # the estimate's warm-up compiles this many training configs at once
FILM_RENDER_S = 75.0  # rendering + encoding the three films, measured on the 2-core CPU (docs/evaluation.md)
# the training step's warm-up (Scope.settle_steps, .warmup_steps): untimed steps after the
# compile (the first ones run slower: the estimate read 51 ms a step where the training ran 40),
# then the median of the timed ones


def work_of(scope: Scope) -> dict:
    """The scope's work besides training, in the estimate's units: closed-loop evaluations per
    seed (Table I and the rows beyond it), control evaluations, lambda-study settings, film rows
    and sampled chunks (lambda sweeps, the study's MSE, entropy)."""
    settings = scope.study_settings()
    c = scope.chunks()
    return {"evals_per_seed": len(scope.table_rows()) + len(scope.extra_rows()),
            "control_evals": len(scope.control_policies()), "study_settings": settings,
            "film_rows": len(film_rows(scope)),
            "chunks": (c["sweep"] if scope.lambda_sweep else 0) + settings * c["study_per_setting"]
            + (c["entropy"] if scope.entropy() else 0)}


def _has_eval(out_dir: Path, episodes: int) -> bool:
    """out_dir holds a finished evaluation of `episodes` rollouts by this evaluation code (for
    the estimate only: evaluate.is_complete decides what is reused)."""
    try:
        st = json.loads((out_dir / "metrics.json").read_text())["settings"]
        return st["version"] == EVAL_VERSION and st["episodes"] == episodes
    except (OSError, ValueError, KeyError, TypeError):
        return False


def finished_work(root: Path, config: str, seeds: int, scope: Scope, *, episodes: int, control_episodes: int,
                  reports_root) -> dict:
    """What a rerun of `cfgdp paper` will reuse, in work_of's units, from the files on disk:
    finished test evaluations (per seed and row; the chosen schedule's row counted when its
    directory has one), control evaluations, lambda-study settings rolled out and whether their
    validation MSE is there, and the finished Fig. 6 sweep and Fig. 5 entropy."""
    cfg_run = run_dir(root, "cfgdp", config, 0)
    try:
        study_rows = json.loads((cfg_run / scope.sub("lambda_study") / "study.json").read_text())["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        study_rows = []
    n = scope.study_settings()
    chosen_ov: tuple = ()
    if len(study_rows) == n and all("success_rate" in r for r in study_rows):  # the constant row's directory
        try:
            chosen_ov = selected_overrides(lambda_study.choose_schedule({"rows": study_rows})[0])
        except (ConfigError, KeyError, TypeError):
            chosen_ov = ()
    rows = {**scope.table_rows(), **scope.extra_rows(chosen_ov)}
    evals = sum(_has_eval(run_dir(root, pol, config, k) / sub, episodes)
                for k in range(seeds) for pol, sub, _ in rows.values())
    ctrl = sum(_has_eval(run_dir(root, pol, f"{config}-{CONTROL_NAME}", 0) / scope.sub("eval"), control_episodes)
               for pol in scope.control_policies())
    return {"evals": evals, "control_evals": ctrl,
            "study_settings": min(n, sum("success_rate" in r for r in study_rows)),
            "study_mse": len(study_rows) == n and all("mse_exec" in r for r in study_rows),
            "lambda_sweep": (cfg_run / "ablate_lambda" / "ablate_lambda.json").exists(),
            "entropy": (scope.report_dir(reports_root, config) / "entropy" / "entropy.json").exists()}


def work_seconds(one_eval: float, call_s: float, max_steps: int, *, seeds: int, episodes: int,
                 selection_episodes: int, control_episodes: int, scope: Scope = FULL,
                 finished: dict | None = None) -> tuple[float, float]:
    """(closed-loop seconds, sampling and film seconds) of the scope's work besides training, less
    what `finished` (finished_work) names as done. one_eval: one evaluation of `episodes`
    rollouts to the timeout, max_steps steps; call_s: one sampling call of batch `episodes`."""
    w, c = work_of(scope), scope.chunks()
    f = {"evals": 0, "control_evals": 0, "study_settings": 0, "study_mse": False, "lambda_sweep": False,
         "entropy": False, **(finished or {})}
    chunks = w["chunks"] - (w["study_settings"] * c["study_per_setting"] if f["study_mse"] else 0)
    chunks -= c["sweep"] if scope.lambda_sweep and f["lambda_sweep"] else 0
    chunks -= c["entropy"] if scope.entropy() and f["entropy"] else 0
    eval_s = max(0, seeds * w["evals_per_seed"] - f["evals"]) * one_eval
    eval_s += max(0, w["control_evals"] - f["control_evals"]) * one_eval * control_episodes / episodes
    eval_s += (one_eval * (min(STUDY_MAX_STEPS, max_steps) / max_steps)
               * max(0, w["study_settings"] - f["study_settings"]) * selection_episodes / episodes)
    eval_s += w["film_rows"] * one_eval * scope.film_seeds / episodes
    return eval_s, chunks * call_s / episodes + FILM_RENDER_S * scope.films / FULL.films


def estimate_seconds(todo: list, dataset, *, episodes: int, seeds: int, selection_episodes: int = 30,
                     control_episodes: int = 0, eval_config=None, scope: Scope = FULL, finished: dict | None = None,
                     log=_log.info) -> dict:
    """A short timed warm-up on this machine: what `cfgdp paper` will take, in seconds.

    todo: (resolved config, steps still to train[, its dataset]) per run to train (the dataset
    defaults to `dataset`: the control's runs train on their own). Per distinct config it
    compiles the training step (kept in train.py's cache, so training reuses the compile) and
    takes the median of scope.warmup_steps steps after scope.settle_steps; the closed loop is timed by 8
    control steps of `episodes` scripted rollouts with both cameras rendered (the compiled
    physics step is shared with the evaluations), worst case (every evaluation runs to the
    timeout); one CFG sampling call
    (batch `episodes`) prices the policy calls, the lambda sweeps and the entropy samples.
    eval_config: the resolved config whose closed loop and sampler are timed when `todo` has no
    cfgdp run (e.g. every training is finished), so a rerun still prints its estimate.
    finished: finished_work's dict; what it names as done is not counted again.
    Returns {'train_s', 'eval_s', 'other_s', 'total_s', 'train_step_s': {policy: s}}."""
    step_s: dict = {}
    train_s = 0.0
    # compile first, two configs at a time (XLA compiles on one core and lets go of the GIL:
    # 4 training steps in 41 s instead of 56 s on the 2-core CPU), the training step and the
    # validation (kept in train.py's cache: the trainings reuse both); then time each alone
    distinct = {config_lib.to_json(cfg): (cfg, ds[0] if ds else dataset) for cfg, _, *ds in todo}

    def compile_one(item):
        cfg, ds = item
        fns = make_train(cfg, ds)
        state, m = fns.train_step(fns.init_state(), fns.data)
        jax.block_until_ready(m)
        if fns.eval_fn is not None:
            jax.block_until_ready(fns.eval_fn(state["ema"], fns.data))
        return fns  # (not its state: a large model's would stay in memory)

    with ThreadPoolExecutor(COMPILE_THREADS) as pool:
        compiled = dict(zip(distinct, pool.map(compile_one, distinct.values())))
    for cfg, steps, *ds in todo:
        key = config_lib.to_json(cfg)
        if key not in step_s:
            fns = compiled.pop(key)
            state = fns.init_state()
            times = []
            for _ in range(scope.settle_steps + scope.warmup_steps):
                t0 = time.perf_counter()
                state, m = fns.train_step(state, fns.data)
                jax.block_until_ready(m)
                times.append(time.perf_counter() - t0)
            step_s[key] = (cfg.policy.name, float(np.median(times[scope.settle_steps:])))
            del state, fns
        train_s += steps * step_s[key][1]
    cfg0 = next((t[0] for t in todo if t[0].policy.name == "cfgdp"), eval_config or (todo[0][0] if todo else None))
    if cfg0 is None:
        return {"train_s": 0.0, "eval_s": 0.0, "other_s": 0.0, "total_s": 0.0, "train_step_s": {}}
    env = cached_env(cfg0.sim)
    ctrl = closed_loop.scripted_controller(env)._replace(needs_images=True)
    seeds_ = closed_loop.eval_seeds(episodes)
    closed_loop.closed_loop(env, ctrl, seeds_, max_steps=2)  # compile
    res = closed_loop.closed_loop(env, ctrl, seeds_, max_steps=8)
    per_step = (res.timing["physics_s"] + res.timing["render_s"]) / 8
    # one policy call of the closed loop: the evaluations' own shared program (api.batched_act)
    # on an observation window of their dtypes, so its compile is the evaluations' first
    # (parameters on the host first: a loaded run's are uncommitted arrays, and jit compiles
    # again for arguments placed otherwise, as the training state is)
    fns = make_train(cfg0, dataset)
    params = jax.tree_util.tree_map(jnp.asarray, jax.device_get(fns.init_state()["params"]))
    run = LoadedRun(fns.cfg, fns.policy, inference_params(fns.cfg, params), fns.normalizer, fns.spec, 0,
                    Path("."), fns.guidance)
    T_o = fns.policy.obs_horizon
    obs = {c.name: np.zeros((episodes, T_o, c.height, c.width, 3), np.uint8) for c in spec_cameras(fns.spec)}
    obs.update(qpos=np.zeros((episodes, T_o, fns.spec.qpos_dim), np.float32),
               timestep=np.zeros((episodes, T_o), np.float32))
    act = batched_act(run)
    jax.block_until_ready(act(run.params, obs, jax.random.PRNGKey(0), run.guidance))  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(act(run.params, obs, jax.random.PRNGKey(1), run.guidance))
    call_s = time.perf_counter() - t0
    max_steps = cfg0.sim.max_steps
    one_eval = max_steps * per_step + (max_steps / cfg0.policy.action_horizon) * call_s
    eval_s, other_s = work_seconds(one_eval, call_s, max_steps, seeds=seeds, episodes=episodes,
                                   selection_episodes=selection_episodes, control_episodes=control_episodes,
                                   scope=scope, finished=finished)
    total = train_s + eval_s + other_s
    log(f"time estimate on this machine (timed warm-up): training {train_s / 60:.1f} min ("
        + ", ".join(f"{n} {1e3 * s:.1f} ms/step" for n, s in step_s.values())
        + f"), closed-loop evaluations and the lambda study <= {eval_s / 60:.1f} min, "
        + ("lambda sweeps, entropy and films" if scope.lambda_sweep or scope.entropy() else "the study's MSE and films")
        + f" ~{other_s / 60:.1f} min: about {total / 60:.0f} min in all")
    return {"train_s": train_s, "eval_s": eval_s, "other_s": other_s, "total_s": total,
            "train_step_s": {n: s for n, s in step_s.values()}}


def film_rows(scope: Scope, chosen_ov: tuple = ()) -> dict:
    """The films' rows (label -> (policy, inference overrides)) of the scope's policies: DP | ACT |
    CFG-DP with the schedule chosen on the selection set | CFG-DP with the paper's schedule |
    cfgdp-nocfg."""
    rows = {"dp": ("dp", ()), "act": ("act", ()), "cfgdp, chosen schedule": ("cfgdp", tuple(chosen_ov)),
            "cfgdp, paper schedule": ("cfgdp", ()), "cfgdp-nocfg": ("cfgdp-nocfg", ())}
    return {label: r for label, r in rows.items() if r[0] in scope.policies}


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


def selected_overrides(row: dict) -> tuple[str, ...]:
    """The inference overrides of a lambda-study row (evaluation/lambda_study.py)."""
    if row["constant"]:
        return ("policy.lambda_mode=constant", f"policy.lambda_max={row['lambda_max']:g}")
    return ("policy.lambda_mode=sigmoid", f"policy.lambda_max={row['lambda_max']:g}",
            f"policy.s_t0={row['s_t0']:.4f}", f"policy.tau={row['tau']:.4f}")


# The control where the method should not matter: one cycle and no return stroke after it, so
# the release (wrench at +60 deg) shares its pose with no other decision. With the return, K = 1
# still has two look-alike decision states, the settled grasp before the stroke and after the
# return (docs/evaluation.md, "The control").
CONTROL_OVERRIDES = ("sim.cycles=1", "sim.final_return=false")
CONTROL_NAME = "control"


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


# The tasks the control is defined for (CONTROL_OVERRIDES: the screwing task's stroke and return).
CONTROL_TASKS = ("screw",)


def control_skipped_line(task: str) -> str:
    """The report's sentence for a task without the control."""
    return (f"The control (one cycle, nothing to count: {' '.join(CONTROL_OVERRIDES)}) is the screwing task's; "
            f"left out for task `{task}`.")


def data_settings(config: str, dataset, data: str, overrides=(), task: str | None = None) -> list[str]:
    """The settings the data implies for its trainings: sim.task=<the data's task> and
    sim.cycles=<its K> (the episodes' required_cycles, as dataset.json's config records them)
    where they are not the preset's and `overrides` does not set them (a training on data of
    another task or K is refused, training/train.check_task, check_cycles). task: the task the
    caller asks for; ConfigError naming the data's dataset.json when the data is of another."""
    where = Path(data) / "dataset.json"
    if task is not None:
        tasks.get(task)  # an unknown name: ConfigError naming sim.task
        if dataset.task != task:
            raise ConfigError(f"--task {task}: {where} (and its episodes) are of task {dataset.task!r}; "
                              f"pass --task {dataset.task} or the demos of task {task!r} (--data)")
    preset = config_lib.get_config(config, list(overrides))
    ks = sorted({int(m["required_cycles"]) for m in dataset.meta
                 if isinstance(m, dict) and m.get("required_cycles") is not None})
    if len(ks) > 1:
        raise ConfigError(f"{where}: episodes of several K ({', '.join(map(str, ks))}, required_cycles)")
    given = {o.split("=", 1)[0].strip() for o in overrides}
    out = [f"sim.task={dataset.task}"] if dataset.task != preset.sim.task and "sim.task" not in given else []
    if ks and ks[0] != preset.sim.cycles and "sim.cycles" not in given:
        out.append(f"sim.cycles={ks[0]}")
    return out


def runs_name(config: str, data: str, task: str) -> str:
    """The <config> part of the paper's run and report names: the preset's name for the
    screwing task (runs/<policy>-<config>-seed<k>); for another task the preset's and the data
    directory's, as `cfgdp train --data DIR` names its runs (runs/<policy>-<config>-<DIR's
    name>-seed<k>), so that runs trained by hand are the paper's."""
    return config if task == tasks.DEFAULT else f"{config}-{Path(os.path.normpath(data)).name}"


def control_data_dir(data: str) -> str:
    """The control's demos: beside `data`, same settings plus CONTROL_OVERRIDES."""
    return str(Path(data).with_name(f"{Path(data).name}-{CONTROL_NAME}"))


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


def run_paper(config: str, seeds: int, data: str, *, runs_root: str = "runs",
              reports_root: str = "reports", overrides=(), progress: bool = True, estimate: bool = True,
              selection_episodes: int | None = None, control_episodes: int | None = None,
              scope: Scope = FULL, eval_processes: int = 1, task: str | None = None, log=_log.info) -> Path:
    """Everything of the experiment section that `scope` holds (its policies, its TEST
    rollouts per trained run, whether it has the control, ...); see the module docstring.
    The scope is for_config(scope, config): a preset of PRESET_SCOPES runs its own scope in
    place of FULL. selection_episodes (selection rollouts per setting of the lambda study) and
    control_episodes (test rollouts per control run) replace the scope's when given.
    eval_processes > 1: every test evaluation and the lambda study run as their own commands
    (`cfgdp eval`, `cfgdp lambda-study`) over that many local processes, which split the
    rollouts (docs/distributed.md; the results are those of one process); training stays in
    this process. task: the task the data must be of (None: the data's); the data's task and K
    (data_settings) are settings of every training, and a task other than the screwing task
    names its runs and report after the data directory, as `cfgdp train` does
    (runs/<policy>-<config>-<data dir>-seed<k>, reports/<config>-<data dir>[-<scope>])."""
    t_start = time.time()
    if eval_processes < 1:
        raise ConfigError(f"--eval-processes={eval_processes}: must be >= 1")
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
    for pol, k, cfg, rd, done, ds, ds_dir, ov in plan:
        cmds.append(f"cfgdp train {train_flags(pol)} --config {config} --data {ds_dir} "
                    f"--run {rd} --seed {k}" + "".join(f" {o}" for o in (*overrides, *ov)))
        if done >= cfg.train.num_steps:
            check_run_settings(resolve_config(cfg, ds), rd, dataset=ds)  # other settings or data: refused, not reused
            log(f"{rd}: trained ({done} steps); reused")
            continue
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


def scope_lines(scope: Scope) -> list[str]:
    """What the report leaves out, for a scope other than the whole paper."""
    if scope == FULL:
        return []
    left = [p for p in POLICIES if p not in scope.policies]
    out = [f"policies not trained: {', '.join(left)}"] if left else []
    if not scope.control_policies():
        out.append("the control (one cycle, nothing to count)")
    else:
        rows = [p for p in TABLE_POLICIES if p in scope.policies and p not in scope.control_policies()]
        if rows:
            out.append(f"the control's {', '.join(rows)} row(s)")
    skipped = [r for r in scope.skip_rows if r in EXTRA_ROWS and EXTRA_ROWS[r][0] in scope.policies]
    if skipped:
        out.append(f"the row(s) {', '.join(skipped)}")
    if not scope.entropy():
        out.append("Fig. 5 (needs " + ", ".join(ENTROPY_POLICIES) + ")")
    if not scope.lambda_sweep:
        out.append("Fig. 6 (the lambda_max sweep)")
    grid = scope.study_settings()
    sizes = [f"{getattr(scope, k)} {what} ({getattr(FULL, k)})" for k, what in SIZES.items()
             if getattr(scope, k) != getattr(FULL, k)]
    return [f"Scope `{scope.report or scope.name or 'the whole paper'}`: {', '.join(scope.policies)}; a lambda "
            f"study of {grid} settings (the whole paper's: {FULL.study_settings()}); "
            + (f"sizes (the whole paper's in brackets): {', '.join(sizes)}" if sizes else
               f"{scope.episodes} test rollouts per row by default")
            + ". Left out: " + ("; ".join(out) if out else "nothing") + ". " + scope.note, ""]


# The Scope's sizes the report names where they are not the whole paper's (scope_lines).
SIZES = {"episodes": "test rollouts a row", "selection_episodes": "selection rollouts a study setting",
         "control_episodes": "test rollouts a control run", "record": "recorded rollouts an evaluation",
         "study_trials": "validation-MSE trials a study setting",
         "sweep_trials": "Fig. 6 trials", "sweep_windows": "Fig. 6 validation windows",
         "entropy_episodes": "Fig. 5 validation episodes", "entropy_samples": "Fig. 5 samples a frame",
         "fig3_inits": "Fig. 3 initial conditions", "films": "films", "film_seeds": "film candidate initial conditions",
         "film_stride": "film frame stride"}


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


def scope_of(quick: bool = False, policies: str | None = None, *, episodes: int | None = None,
             no_control: bool = False, config: str | None = None, selection_episodes: int | None = None,
             control_episodes: int | None = None) -> Scope:
    """The Scope of the command line: QUICK, or the preset's (PRESET_SCOPES[config], e.g. TINY)
    or FULL, its policies replaced by `policies` ("dp,cfgdp"), its test rollouts per row by
    `episodes` (and selection_episodes, control_episodes), without the control if `no_control`.
    Its evaluations are the base scope's (the same settings, so they are shared); with other
    policies its report goes to reports/<config>-[quick-]<policies joined by '-'>, beside the
    others."""
    scope = QUICK if quick else PRESET_SCOPES.get(config, FULL)
    counts = {"episodes": episodes, "selection_episodes": selection_episodes, "control_episodes": control_episodes}
    for k, v in counts.items():
        if v is not None and v < 1:
            raise ConfigError(f"--{k.replace('_', '-')}={v}: must be >= 1")
    if any(v is not None for v in counts.values()):
        scope = dataclasses.replace(scope, **{k: v for k, v in counts.items() if v is not None})
    if no_control:
        scope = dataclasses.replace(scope, control=False)
    if policies is None:
        return scope
    pols = tuple(p.strip() for p in policies.split(",") if p.strip())
    if pols == scope.policies:
        return scope
    return dataclasses.replace(scope, report="-".join(filter(None, (scope.report, *pols))), policies=pols)


def for_config(scope: Scope, config: str, *, selection_episodes: int | None = None,
               control_episodes: int | None = None) -> Scope:
    """The scope run_paper runs for `config`: for a preset with a scope of its own
    (PRESET_SCOPES), a scope built on FULL (scope_of without the config) is rebuilt on the
    preset's, keeping what differs from FULL (its policies and report, --episodes, --no-control);
    then selection_episodes and control_episodes replace the scope's where given. While that
    rebuild happens, a value equal to FULL's (what a command line passes for a flag left out:
    --episodes 300, --selection-episodes 30, --control-episodes 100) reads as not given; a
    command line that passes its config to scope_of and None for the flags it was not given
    has no such case."""
    base = PRESET_SCOPES.get(config)
    rebuild = base is not None and scope.name == FULL.name
    if rebuild:
        scope = dataclasses.replace(base, **{f.name: getattr(scope, f.name) for f in dataclasses.fields(Scope)
                                              if getattr(scope, f.name) != getattr(FULL, f.name)})
    given = {k: v for k, v in (("selection_episodes", selection_episodes), ("control_episodes", control_episodes))
             if v is not None and not (rebuild and v == getattr(FULL, k))}
    for k, v in given.items():
        if v < 1:
            raise ConfigError(f"--{k.replace('_', '-')}={v}: must be >= 1")
    return dataclasses.replace(scope, **given) if given else scope
