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

The package, by concern: scope.py (what runs), estimate.py (the time estimate), run.py
(run_paper), report.py (REPORT.md's parts). Their names are re-exported here.
"""

from __future__ import annotations

from cfgdp_jax.evaluation.paper.scope import (POLICIES, TABLE_POLICIES, policy_settings, train_flags,
    CONSTANT_ROW, EXTRA_ROWS, REFERENCE_ROWS, ENTROPY_POLICIES, ENTROPY_CHOSEN, WRIST, Scope, FULL, QUICK,
    TINY, PRESET_SCOPES, run_dir, CONTROL_OVERRIDES, CONTROL_NAME, control_data_dir, selected_overrides,
    scope_of, for_config, scope_lines, film_rows, STUDY_WINDOWS, ENTROPY_FRAMES, SIZES, CONTROL_TASKS,
    control_skipped_line, data_settings, runs_name)  # noqa: F401
from cfgdp_jax.evaluation.paper.estimate import (STUDY_MAX_STEPS, COMPILE_THREADS, FILM_RENDER_S, work_of,
    _has_eval, finished_work, work_seconds, estimate_seconds)  # noqa: F401
from cfgdp_jax.evaluation.paper.report import (metrics_of, pooled_table, per_seed_summaries, table_md,
    PAIRED_METRICS, paired_table, paired_md, schedule_lines, figure3, films_section, protocol,
    protocol_lines, answer_lines, ceiling_lines, beyond_sentence, per_seed_lines)  # noqa: F401
from cfgdp_jax.evaluation.paper.run import (study_command, eval_argv, study_argv, _in_processes, run_paper,  # noqa: F401
    train_side_by_side)
