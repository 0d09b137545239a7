"""Experiment tracking (train.tracker): a tiny training's TensorBoard events read back with
tensorboard's own reader against metrics.jsonl, an evaluation summary reaching the run's
tracker, tracker=none writing nothing, bad settings, and wandb's calls (a stand-in module;
the real package, where installed, offline)."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from cfgdp_jax import tracking
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.training.train import train_run
from conftest import TINY, older_run

# 20 steps: a metrics row every 5, validation (and the loss-curve image) at 10 and 20
TRACKED = TINY + ["policy.name=cfgdp", "num_steps=20", "log_every=5", "val_every=10"]
quiet = lambda *a, **k: None  # noqa: E731


def _events(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    return EventAccumulator(str(run_dir / tracking.TENSORBOARD_DIR),
                            size_guidance={"scalars": 0, "images": 0}).Reload()


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tb_run(tmp_path_factory, sim_dataset):
    pytest.importorskip("tensorboard")
    run = tmp_path_factory.mktemp("tracked") / "cfgdp-tb"
    assert train_run(get_config("tiny", TRACKED + ["train.tracker=tensorboard"]), sim_dataset, run,
                     progress=False, log=quiet) == 0
    return run


def test_tensorboard_events_match_metrics_rows_and_carry_the_loss_curve(tb_run):
    ea = _events(tb_run)
    rows = _rows(tb_run)
    keys = {k for r in rows for k in r} - {"step", "time"}
    assert keys == {"loss", "lr", "grad_norm", "val_loss", "val_action_mse"}
    assert set(ea.Tags()["scalars"]) == keys
    for key in keys:
        want = [(r["step"], r[key]) for r in rows if key in r]
        got = [(e.step, e.value) for e in ea.Scalars(key)]
        assert [s for s, _ in got] == [s for s, _ in want], key
        np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=1e-6, err_msg=key)
    assert [r["step"] for r in rows if "loss" in r] == [5, 10, 15, 20]
    assert [r["step"] for r in rows if "val_loss" in r] == [10, 20]
    images = ea.Images("loss_curve")
    assert [im.step for im in images] == [10, 20]
    png = images[-1].encoded_image_string
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (images[-1].width, images[-1].height) == tracking.png_size(png)[:2] == (600, 400)
    cfg = json.loads((tb_run / "config.json").read_text())
    assert cfg["train"]["tracker"] == "tensorboard"  # what the run was tracked with


def test_tracker_none_writes_nothing_and_trains_the_same(tb_run, sim_dataset, tmp_path):
    run = tmp_path / "cfgdp-none"
    assert train_run(get_config("tiny", TRACKED), sim_dataset, run, progress=False, log=quiet) == 0
    assert not (run / tracking.TENSORBOARD_DIR).exists() and not (run / "wandb").exists()
    drop_time = lambda rows: [{k: v for k, v in r.items() if k != "time"} for r in rows]  # noqa: E731
    assert drop_time(_rows(run)) == drop_time(_rows(tb_run))  # tracking leaves the numbers alone
    assert not tracking.log_run_summary(run, {"success_rate": {"value": 1.0}}, "eval", step=20)
    assert not (run / tracking.TENSORBOARD_DIR).exists()


def test_evaluation_summary_reaches_the_runs_tensorboard(tb_run):
    summary = {"success_rate": {"value": 0.75, "lo": 0.5, "hi": 0.9, "count": 3, "n": 4},
               "completion_time_success_s": {"value": None, "lo": None, "hi": None, "n": 0},
               "cycles": {"value": 2.25, "lo": 2.0, "hi": 2.5, "n": 4}}
    assert tracking.log_run_summary(tb_run, summary, "eval_selected_lambda", step=20)
    ea = _events(tb_run)
    assert [(e.step, e.value) for e in ea.Scalars("eval_selected_lambda/success_rate")] == [(20, 0.75)]
    assert [(e.step, e.value) for e in ea.Scalars("eval_selected_lambda/cycles")] == [(20, 2.25)]
    assert "eval_selected_lambda/completion_time_success_s" not in ea.Tags()["scalars"]  # no value
    assert len(ea.Scalars("loss")) == 4  # the training's events are still there


def test_a_run_from_before_the_tracker_setting_loads_untracked_and_resumes_with_one(tb_run, tmp_path):
    from cfgdp_jax.policies.api import load_run
    from cfgdp_jax.training.train import check_run_settings

    old = older_run(tb_run, tmp_path / "old-run", {"train": ("tracker", "tracker_project")}, "tensorboard")
    cfg = load_run(old).cfg
    assert (cfg.train.tracker, cfg.train.tracker_project) == ("none", "cfgdp_jax")
    assert not tracking.log_run_summary(old, {"success_rate": {"value": 1.0}}, "eval", step=20)
    check_run_settings(load_run(tb_run).cfg, old)  # a resume may turn tracking on (bookkeeping)
    assert not (old / tracking.TENSORBOARD_DIR).exists()


def test_a_resumed_run_replaces_what_a_killed_process_logged_after_its_checkpoint(tmp_path):
    pytest.importorskip("tensorboard")
    t = tracking.open_tracker("tensorboard", tmp_path, {}, resume=False, step=0)
    for s in (5, 10, 15):
        t.log_scalars(s, {"loss": float(s), "error": "text is skipped"})
    t.close()  # killed after step 15; the newest checkpoint is step 10
    t = tracking.open_tracker("tensorboard", tmp_path, {}, resume=True, step=10)
    t.log_scalars(15, {"loss": -15.0})
    t.close()
    assert [(e.step, e.value) for e in _events(tmp_path).Scalars("loss")] == [(5, 5.0), (10, 10.0), (15, -15.0)]


def test_bad_tracker_settings_are_refused_with_exit_code_2(sim_small, tmp_path, monkeypatch, capsys):
    from cfgdp_jax import cli
    from cfgdp_jax.data.mcap_io import write_episode

    with pytest.raises(ConfigError, match=r"train\.tracker='foo'.*none, tensorboard, wandb"):
        get_config("tiny", ["train.tracker=foo"])
    data = tmp_path / "data"
    for i, ep in enumerate(sim_small[2]):
        meta = {**ep["meta"], "split": "val" if i == 2 else "train"}
        write_episode(data / f"episode_{i:04d}.mcap", {**ep, "meta": meta})
    train = ["train", "--config", "tiny", "--data", str(data), "--run", str(tmp_path / "r"), "--no-progress",
             *TRACKED]
    assert cli.main(train + ["train.tracker=foo"]) == 2
    assert "train.tracker='foo'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # as if not installed
    assert cli.main(train + ["train.tracker=tensorboard"]) == 2
    assert "train.tracker=tensorboard: needs `pip install -e .[tracking]`" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # refused before any work


# ----------------------------------------------------------------------------------------------
# wandb
# ----------------------------------------------------------------------------------------------


@pytest.fixture
def fake_wandb(monkeypatch):
    """A stand-in `wandb` module that records init's arguments and every run's calls."""
    calls: dict = {"init": [], "log": [], "summary": {}, "finish": 0}

    class Run:
        summary = calls["summary"]

        def log(self, data, step=None):
            calls["log"].append((step, data))

        def finish(self):
            calls["finish"] += 1

    class Image:
        def __init__(self, data):
            self.data = data

    def init(**kwargs):
        calls["init"].append(kwargs)
        return Run()

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=init, Image=Image))
    for var in ("WANDB_API_KEY", "WANDB_MODE"):
        monkeypatch.delenv(var, raising=False)
    return calls


def test_wandb_offline_without_a_key_and_one_run_per_run_dir(fake_wandb, tmp_path):
    cfg = {"train": {"tracker": "wandb", "tracker_project": "proj"}}
    t = tracking.open_tracker("wandb", tmp_path, cfg, resume=False, step=0)
    t.log_scalars(5, {"loss": 0.5, "lr": np.float32(1e-3), "error": "x"})
    t.log_image(10, "loss_curve", tracking.encode_png(np.full((4, 6, 3), 200, np.uint8)))
    t.close()
    init = fake_wandb["init"][0]
    assert init["mode"] == "offline" and init["project"] == "proj" and init["dir"] == str(tmp_path)
    assert init["config"] == cfg and init["resume"] == "allow"
    step, data = fake_wandb["log"][0]
    assert step == 5 and data == {"loss": 0.5, "lr": pytest.approx(1e-3)}
    step, data = fake_wandb["log"][1]
    assert step == 10 and data["loss_curve"].data.shape == (4, 6, 3) and (data["loss_curve"].data == 200).all()
    assert fake_wandb["finish"] == 1
    (tmp_path / "config.json").write_text(json.dumps(cfg))  # an evaluation goes on with the same run
    assert tracking.log_run_summary(tmp_path, {"success_rate": {"value": 0.5}}, "eval", step=10)
    assert fake_wandb["init"][1]["id"] == init["id"] == (tmp_path / "wandb_id").read_text().strip()
    assert fake_wandb["summary"] == {"eval/success_rate": 0.5}
    tracking.open_tracker("wandb", tmp_path, cfg, resume=False).close()  # a fresh training: a new run
    assert fake_wandb["init"][2]["id"] != init["id"]


def test_wandb_online_with_a_key_and_wandb_mode_wins(fake_wandb, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_API_KEY", "k" * 40)
    tracking.open_tracker("wandb", tmp_path, {}, resume=False).close()
    assert fake_wandb["init"][-1]["mode"] == "online" and fake_wandb["init"][-1]["project"] == "cfgdp_jax"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    tracking.open_tracker("wandb", tmp_path, {}, resume=False).close()
    assert fake_wandb["init"][-1]["mode"] is None  # wandb reads WANDB_MODE itself


def test_real_wandb_writes_an_offline_run(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    for var in ("WANDB_API_KEY", "WANDB_MODE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("WANDB_SILENT", "true")
    t = tracking.open_tracker("wandb", tmp_path, {"train": {"tracker": "wandb"}}, resume=False)
    t.log_scalars(1, {"loss": 0.25})
    t.close()
    run_id = (tmp_path / "wandb_id").read_text().strip()
    assert list((tmp_path / "wandb").glob(f"offline-run-*-{run_id}/run-{run_id}.wandb"))
