"""The task interface (cfgdp_jax/tasks/): the registry, the contract every registered task
meets, and the screwing task through the interface giving exactly the episodes, closed-loop
traces and metrics of the code before the interface (tests/data/screw_reference.npz, recorded
from it: 3 scripted demos of sim_cfg2, scripted closed loops of K = 2, 3, 1 demonstrators in the
K = 2 task, their metrics and summaries, the MJCF's hash, the demos' statistics, the films'
overlay)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from cfgdp_jax import tasks
from cfgdp_jax.config import ConfigError, SimConfig, get_config
from conftest import TINY

REFERENCE = Path(__file__).parent / "data" / "screw_reference.npz"
EPISODE_KEYS = ("qpos", "qvel", "action", "timestep", "cycles", "bolt_angle", "grasped", "in_end_zone", "phase")
TRACE_KEYS = ("qpos", "cycles", "bolt_angle", "grasped", "in_end_zone", "phase", "done", "success", "rested",
              "wrench_angle", "timestep")


@pytest.fixture(scope="module")
def ref():
    with np.load(REFERENCE) as z:
        return {k: z[k] for k in z.files}


def _same(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape, a.dtype, b.dtype)
    if a.dtype.kind == "f":  # the recording machine's XLA: equal up to an ulp of physics
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5, err_msg=what)
    else:
        np.testing.assert_array_equal(a, b, err_msg=what)


def test_registry_names_and_unknown_task(tmp_path):
    assert "screw" in tasks.names() and tasks.DEFAULT == "screw"
    assert tasks.get("screw") is tasks.of(SimConfig()) and SimConfig().task == "screw"
    with pytest.raises(ConfigError, match="sim.task='press_twice'.*choose from"):
        tasks.get("press_twice")
    with pytest.raises(ConfigError, match="sim.task"):
        get_config("tiny", ["sim.task=not a name"])
    assert get_config("tiny", ["sim.task=screw"]).sim.task == "screw"
    from cfgdp_jax.data.demos import make_demos

    with pytest.raises(ConfigError, match="sim.task='press_twice'"):  # before anything is written
        make_demos(get_config("tiny", ["sim.task=press_twice"]), tmp_path / "demos", progress=False)
    assert not (tmp_path / "demos").exists()


@pytest.mark.parametrize("name", tasks.names())
def test_every_registered_task_meets_the_contract(name):
    t = tasks.get(name)
    assert t.name == name and t.trace_fields
    base = {"qpos", "qvel", "action", "timestep"}
    names = [f.name for f in t.trace_fields] + list(t.scene_names)
    assert len(set(names)) == len(names) and not set(names) & base
    for f in (*t.trace_fields, *t.scene_fields):
        assert np.dtype(f.dtype).kind in "bif" and f.schema.get("type") in ("integer", "number", "boolean"), f
    keys = [m.key for m in t.metrics]
    assert len(set(keys)) == len(keys) and "success_rate" in keys
    assert all(m.kind in (tasks.RATE, tasks.MEAN) and m.label for m in t.metrics)


def test_screw_mjcf_and_demos_are_the_ones_before_the_interface(ref, sim_small, sim_cfg2):
    task = tasks.of(sim_cfg2)
    assert hashlib.sha256(task.build_mjcf(sim_cfg2).encode()).hexdigest() == str(ref["mjcf_sha256"])
    eps = sim_small[2]  # seeds 0, 1, 2 at batch width 4 through sim/scripted (the task's env and demo)
    for i, ep in enumerate(eps):
        for k in EPISODE_KEYS:
            _same(ep[k], ref[f"ep{i}_{k}"], f"episode {i} {k}")
    old_meta = json.loads(str(ref["ep_meta"]))
    assert [{k: v for k, v in ep["meta"].items() if k != "task"} for ep in eps] == old_meta
    assert all(ep["meta"]["task"] == "screw" for ep in eps)
    assert task.dataset_stats(eps, sim_cfg2) == {"cycle_end_steps": json.loads(str(ref["stats"]))}
    from cfgdp_jax.evaluation import film

    assert [[film.outcome_of(ep), film.overlay_lines(ep, 40)] for ep in eps] == json.loads(str(ref["film"]))


def test_screw_closed_loops_and_metrics_are_the_ones_before_the_interface(ref, sim_cfg2):
    from cfgdp_jax.evaluation import metrics as M
    from cfgdp_jax.evaluation import closed_loop as R
    from cfgdp_jax.sim.scripted import cached_env

    task = tasks.of(sim_cfg2)
    env = cached_env(sim_cfg2)
    seeds = [0, 1, 2, R.EVAL_SEED_BASE]
    outs = []
    for K in (2, 3, 1):  # demonstrators of K = 2 (success), 3 (a cycle too many), 1 (premature stop)
        ctrl = R.scripted_controller(cached_env(dataclasses.replace(sim_cfg2, cycles=K)), exec_steps=4)
        res = R.closed_loop(env, ctrl, seeds, max_steps=400)
        for k in TRACE_KEYS:
            _same(res.traces[k], ref[f"cl{K}_{k}"], f"K={K} trace {k}")
        m = M.as_outcomes(task.outcomes(res.traces, sim_cfg2, 400))
        for k, v in m.items():
            _same(v, ref[f"m{K}_{k}"], f"K={K} metric {k}")
        outs.append(m)
    pooled = {k: np.concatenate([m[k] for m in outs]) for k in outs[0]}
    assert M.summarize(pooled, task) == json.loads(str(ref["summary"]))
    assert M.summarize_seeds(outs, task) == json.loads(str(ref["summary_seeds"]))


def test_a_task_is_its_declarations(monkeypatch, sim_small, sim_cfg2, tmp_path):
    """Another registered task (here: the screwing task with a trace field less and one metric)
    changes what an episode must hold, what its files carry and which metrics the tables show."""
    from cfgdp_jax.data.episode import EpisodeError, validate_episode
    from cfgdp_jax.data.mcap_io import read_episode, write_episode
    from cfgdp_jax.evaluation import metrics as M
    from cfgdp_jax.evaluation.evaluate import table_markdown

    screw = tasks.get("screw")
    other = dataclasses.replace(screw, name="screw_lite", trace_fields=screw.trace_fields[:4],
                                metrics=screw.metrics[:1], meta_fields=())
    mod = types.ModuleType("screw_lite_task")
    mod.TASK = other
    monkeypatch.setitem(sys.modules, "screw_lite_task", mod)
    monkeypatch.setitem(tasks.REGISTRY, "screw_lite", "screw_lite_task")
    ep = dict(sim_small[2][0])
    lite = {k: v for k, v in ep.items() if k != "phase"}
    lite["meta"] = {**ep["meta"], "task": "screw_lite"}
    validate_episode(lite)
    with pytest.raises(EpisodeError, match="phase"):
        validate_episode({**lite, "meta": {**lite["meta"], "task": "screw"}})
    back = read_episode(write_episode(tmp_path / "lite.mcap", lite))
    assert back["meta"]["task"] == "screw_lite" and "phase" not in back
    np.testing.assert_array_equal(back["cycles"], ep["cycles"])
    with pytest.raises(EpisodeError, match="sim.task='gone'"):
        validate_episode({**lite, "meta": {**lite["meta"], "task": "gone"}})
    m = {"success": np.array([True, False, True])}
    s = M.summarize(m, other)
    assert list(s) == ["success_rate"] and s["success_rate"]["count"] == 2
    table = table_markdown(s, "t", other)
    assert "success rate (exactly K cycles)" in table and "premature" not in table
    # a dataset of the other task: its trace, and training with the config's task refuses it
    from cfgdp_jax.data.dataset import dataset_from_episodes
    from cfgdp_jax.training.train import check_task

    ds = dataset_from_episodes([{**lite, "meta": {**lite["meta"], "split": "train"}}])
    assert ds.task == "screw_lite" and set(ds.trace) == {"cycles", "bolt_angle", "grasped", "in_end_zone"}
    np.testing.assert_array_equal(ds.grasped, ep["grasped"])
    cfg = get_config("tiny", TINY)
    with pytest.raises(ConfigError, match="sim.task='screw'.*'screw_lite'"):
        check_task(cfg, ds)
    check_task(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, task="screw_lite")), ds)


def test_table_one_has_the_papers_columns_from_the_declarations():
    """Table I's columns come from the screwing task's declared metrics: the columns and their
    order of the hand-written table before the interface."""
    from cfgdp_jax.evaluation import paper as P

    m = {"success": np.array([True, False]), "success_at_least": np.array([True, True]),
         "repetitive": np.array([0, 1]), "extra_rotation": np.array([0.0, 1.0]),
         "completion_time_s": np.array([20.0, 60.0]), "premature_stop": np.array([False, False]),
         "timeout": np.array([False, True]), "grasped_ever": np.array([True, True]), "cycles": np.array([2, 3]),
         "termination_step": np.array([200, 600])}
    from cfgdp_jax.evaluation import metrics as M

    lines = P.table_md({"dp": M.summarize_seeds([m])}, 1).splitlines()
    assert lines[0] == ("| policy | success (exactly K) | success (at least K, then retracted) | repetitive actions | "
                        "extra rotation / 60 deg | completion time, all rollouts (s) | completion time, successes (s) | "
                        "premature stops | timeouts | grasped | cycles counted |")
    assert lines[2].startswith("| dp | 50.0 % [") and len(lines) == 3


def test_configs_and_files_from_before_the_interface_are_the_screwing_tasks(sim_small, tmp_path):
    """A saved config without sim.task (a run's config.json, a dataset's fingerprint) and an
    episode file without meta.task read as the screwing task; an evaluation may not change the
    task of a run (it is a training setting)."""
    from cfgdp_jax import config as C
    from cfgdp_jax.data.mcap_io import read_episode, write_episode

    saved = C.to_dict(get_config("tiny"))
    del saved["sim"]["task"]
    assert C.from_dict(C.with_settings_added_later(saved)).sim.task == "screw"
    assert C.is_training_setting("sim.task") and not C.is_training_setting("sim.cycles")
    ep = sim_small[2][1]
    old = {**ep, "meta": {k: v for k, v in ep["meta"].items() if k != "task"}}
    back = read_episode(write_episode(tmp_path / "old.mcap", old, image_format="png"))
    assert "task" not in back["meta"] and tasks.of_episode(back).name == "screw"
    for k in EPISODE_KEYS:
        np.testing.assert_array_equal(back[k], ep[k], err_msg=k)
