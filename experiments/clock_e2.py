"""E2, a first pass: the default task's trained dp and cfgdp runs under the clock perturbations.

    python experiments/clock_e2.py --dp runs/dp-cpu-seed0 --cfgdp runs/cfgdp-cpu-seed0 \
        --study runs/cfgdp-cpu-seed0/lambda_study_quick --out runs/clock_e2 --episodes 30 --max-steps 300

Rows: dp; cfgdp with the paper's schedule; cfgdp with the dynamic schedule the lambda study
chose on the selection set (lambda_study.choose_schedule: the best setting whose lambda at the
grasp is <= 0.9 lambda_max); cfgdp with a constant lambda at that setting's lambda_max. The
conditions (--holds): none, the arm held d steps at the grasp, and after cycle 1, with S_t
counting on. Nothing is chosen here: every row's settings come from the selection set or the
paper. Writes OUT/clock_study.json and clock_study.png (evaluation/clock_study.py); the rows
already there under the same conditions, rollouts and seeds stay, so a row added later (e.g.
`--act-step RUN` alone) joins the study without the others being rolled out again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cfgdp_jax import runtime

runtime.setup_environment()

from cfgdp_jax.evaluation import clock_study as CS  # noqa: E402
from cfgdp_jax.evaluation.lambda_study import choose_schedule  # noqa: E402
from cfgdp_jax.evaluation.paper import selected_overrides  # noqa: E402
from cfgdp_jax.policies.api import load_run  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dp", default=None, help="a dp run (no S_t)")
    p.add_argument("--cfgdp", default=None, help="a cfgdp run: its paper's, dynamic and constant rows")
    p.add_argument("--study", default=None, help="the cfgdp run's lambda study directory (study.json)")
    p.add_argument("--nocfg", default=None, help="a cfgdp-nocfg run (step conditioning, no guidance)")
    p.add_argument("--act-step", default=None, help="an ACT run with S_t as an input token (act.step_token=true)")
    p.add_argument("--unperturbed", action="store_true", help="only the unperturbed condition (E1: the demos' timing varies)")
    p.add_argument("--grid", action="store_true",
                   help="the planned conditions (clock_study.CONDITIONS: d in 10/20/40 at the grasp and after "
                        "cycle 1, arm speed 0.7 and 0.5) instead of --holds")
    p.add_argument("--out", default="runs/clock_e2")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--holds", type=int, nargs="+", default=[20, 40])
    p.add_argument("--max-steps", type=int, default=None, help="the timeout (default the runs' sim.max_steps)")
    a = p.parse_args(argv)
    if (a.cfgdp is None) != (a.study is None):
        p.error("--cfgdp and --study go together (the study chooses the cfgdp run's dynamic schedule)")
    rows = {"dp": load_run(a.dp)} if a.dp else {}
    if a.cfgdp:
        study = json.loads((Path(a.study) / "study.json").read_text())
        chosen, best = choose_schedule(study)
        dyn = selected_overrides(chosen)
        const = ("policy.lambda_mode=constant", f"policy.lambda_max={chosen['lambda_max']:g}")
        print(f"chosen on the selection set: {chosen['label']} ({chosen.get('schedule_class')}); best by success: "
              f"{best['label']} ({best.get('schedule_class')})", flush=True)
        rows |= {"cfgdp, paper's schedule": load_run(a.cfgdp),
                 f"cfgdp, chosen dynamic ({chosen['label']})": load_run(a.cfgdp, overrides=dyn),
                 f"cfgdp, constant lambda = {chosen['lambda_max']:g}": load_run(a.cfgdp, overrides=const)}
    if a.nocfg:
        rows["cfgdp-nocfg"] = load_run(a.nocfg)
    if a.act_step:
        rows["act + S_t (act-step)"] = load_run(a.act_step)
    if not rows:
        p.error("no rows: give at least one of --dp, --cfgdp, --nocfg, --act-step")
    conditions = (CS.Condition(),) if a.unperturbed else CS.CONDITIONS if a.grid else (CS.Condition(), *(CS.Condition(d, k) for k in (0, 1) for d in a.holds))
    out = CS.run_clock_study(rows, a.out, episodes=a.episodes, conditions=conditions, max_steps=a.max_steps,
                             progress=False)
    for label, row in out["rows"].items():
        print(label + ": " + "; ".join(f"{c} {100 * v['success_rate']['value']:.0f} % "
                                       f"[{100 * v['success_rate']['lo']:.0f}, {100 * v['success_rate']['hi']:.0f}]"
                                       for c, v in row["conditions"].items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
