"""What `cfgdp paper` runs: the policies and rows, the scopes (FULL, QUICK, TINY) and the
control's settings."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from cfgdp_jax import tasks
from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.evaluation import ablate_lambda, lambda_study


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


# How much work `cfgdp paper` does besides training, for the time estimate (Scope.chunks):
# the lambda study's validation windows (lambda_study.run_study's default), the entropy's frames
# per episode (~145 steps at stride 4), the lambda study's timeout (at most sim.max_steps).
STUDY_WINDOWS = 256


ENTROPY_FRAMES = 35


def film_rows(scope: Scope, chosen_ov: tuple = ()) -> dict:
    """The films' rows (label -> (policy, inference overrides)) of the scope's policies: DP | ACT |
    CFG-DP with the schedule chosen on the selection set | CFG-DP with the paper's schedule |
    cfgdp-nocfg."""
    rows = {"dp": ("dp", ()), "act": ("act", ()), "cfgdp, chosen schedule": ("cfgdp", tuple(chosen_ov)),
            "cfgdp, paper schedule": ("cfgdp", ()), "cfgdp-nocfg": ("cfgdp-nocfg", ())}
    return {label: r for label, r in rows.items() if r[0] in scope.policies}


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
