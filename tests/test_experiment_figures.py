"""The summaries of the experiments' clock studies (experiments/e1_figure.py, e2_figure.py): a
training seed's rows joined from two studies, and the per-condition pooling over seeds, on
hand-made studies whose numbers are known."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import e1_figure  # noqa: E402
import e2_figure  # noqa: E402


def _row(success_by_condition, conditions, offset=30_000_000):
    n = len(success_by_condition[0])
    conds = [c._asdict() for c in conditions]
    out = {"settings": {"conditions": conds, "episodes": n, "seed_offset": offset, "max_steps": 300},
           "success": [list(map(bool, s)) for s in success_by_condition], "required_cycles": 2, "conditions": {}}
    for c, s in zip(conditions, success_by_condition):
        v = float(np.mean(s))
        out["conditions"][c.label] = {"success_rate": {"value": v, "lo": max(0.0, v - 0.1), "hi": min(1.0, v + 0.1),
                                                       "n": n}}
    return out


def _study(path, rows, conditions):
    path.write_text(json.dumps({"conditions": [c.label for c in conditions], "rows": rows}))
    return str(path)


def test_a_seed_joined_from_two_studies_takes_each_row_from_the_first_that_has_it(tmp_path):
    none = (e2_figure.Condition(),)
    a = _study(tmp_path / "a.json", {"cfgdp-nocfg": _row([[1, 1, 0, 0]], none),
                                     "dp": _row([[1, 1, 1, 1]], none)}, none)
    b = _study(tmp_path / "b.json", {"dp": _row([[0, 0, 0, 0]], none),
                                     "act + S_t (act-step)": _row([[0, 1, 0, 1]], none)}, none)
    rows = e1_figure.cell_rows([f"{a}+{b}"])
    assert set(rows) == {"cfgdp-nocfg", "dp", "act + S_t (act-step)"}
    assert rows["dp"]["mean"] == 1.0 and rows["dp"]["seeds"][0]["study"] == a  # a's dp, not b's
    assert rows["act + S_t (act-step)"]["seeds"][0]["study"] == b
    d = e1_figure.paired_rows(rows, "cfgdp-nocfg", rows, "dp")  # paired across the two studies
    assert d["diff"] == pytest.approx(-0.5)


def test_a_seed_joined_from_studies_of_other_test_rollouts_is_refused(tmp_path):
    none = (e2_figure.Condition(),)
    a = _study(tmp_path / "a.json", {"dp": _row([[1, 0]], none)}, none)
    b = _study(tmp_path / "b.json", {"cfgdp-nocfg": _row([[1, 0]], none, offset=10_000_000)}, none)
    with pytest.raises(SystemExit, match="differ in conditions or test rollouts"):
        e1_figure.cell_rows([f"{a}+{b}"])


def test_e2_summary_pools_each_condition_over_seeds_in_the_grid_order(tmp_path):
    conds = (e2_figure.Condition(), e2_figure.Condition(40, 1), e2_figure.Condition(arm_speed=0.5))
    paths = []
    for k, (none, held, slow) in enumerate([([1, 1, 1, 0], [0, 0, 0, 0], [1, 0, 1, 0]),
                                            ([1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1])]):
        paths.append(_study(tmp_path / f"s{k}.json", {"cfgdp-nocfg": _row([none, held, slow], conds),
                                                       "dp": _row([[0] * 4, [1] * 4, [0] * 4], conds)}, conds))
    summary = e2_figure.summarize(paths)
    assert list(summary) == ["none", "held 40 at cycle 1", "arm speed 0.5"]
    nocfg = summary["held 40 at cycle 1"]["rows"]["cfgdp-nocfg"]
    assert nocfg["mean"] == pytest.approx(0.125) and [s["success"] for s in nocfg["seeds"]] == [0.0, 0.25]
    assert summary["arm speed 0.5"]["rows"]["cfgdp-nocfg"]["mean"] == pytest.approx(0.75)
    # paired by pose over both seeds: (0 - 1) on every held rollout but one
    assert summary["held 40 at cycle 1"]["paired"]["cfgdp-nocfg - dp"]["diff"] == pytest.approx(-0.875)
    table = e2_figure.table(summary, ["arm speed 0.5", "none", "held 40 at cycle 1"])
    assert table.splitlines()[0] == "| row | arm speed 0.5 | none | held 40 at cycle 1 |"
    assert "| cfgdp-nocfg | 75 [" in table


def test_rows_of_different_seed_counts_are_paired_over_the_seeds_they_share(tmp_path):
    none = (e2_figure.Condition(),)
    s0 = _study(tmp_path / "s0.json", {"dp": _row([[0, 0, 1, 1]], none), "cfgdp-nocfg": _row([[1, 1, 1, 1]], none)}, none)
    s1 = _study(tmp_path / "s1.json", {"cfgdp-nocfg": _row([[0, 0, 0, 0]], none)}, none)  # seed 1: no dp
    rows = e1_figure.cell_rows([s0, s1])
    assert rows["cfgdp-nocfg"]["mean"] == pytest.approx(0.5)
    d = e1_figure.paired_rows(rows, "cfgdp-nocfg", rows, "dp")
    assert d["seeds"] == 1 and d["diff"] == pytest.approx(0.5)  # seed 0 alone: 1.0 - 0.5
    s2 = _study(tmp_path / "s2.json", {"dp": _row([[1, 1, 1, 1]], none)}, none)
    assert e1_figure.paired_rows(e1_figure.cell_rows([s1]), "cfgdp-nocfg", e1_figure.cell_rows([s2, s2]), "dp") is not None
    assert e1_figure.paired_rows(rows, "cfgdp-nocfg", e1_figure.cell_rows([s1]), "dp") is None  # no dp at all
