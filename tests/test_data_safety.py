"""Data safety: `cfgdp demos` writes only where demos belong, a run remembers the data it was
trained on (a resume or a reuse on other data is refused), run names carry the data's name, and
`make` never turns a DATA without dataset.json into simulated demos."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from cfgdp_jax import cli
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.data.demos import check_demos_directory, make_demos
from cfgdp_jax.data.synthetic import synthetic_episode
from conftest import TINY

REPO = Path(__file__).resolve().parents[1]
QUIET = {"progress": False, "log": lambda *a, **k: None}


def fake_generate(sim_cfg, seeds, render=True, batch_size=None):
    """Stand-in for sim.scripted.generate_episodes (no simulator): 20-frame synthetic episodes."""
    eps = [synthetic_episode(20, sim_cfg.image_height, sim_cfg.image_width, seed=s, pattern="square")
           for s in seeds]
    for ep in eps:
        ep["meta"]["required_cycles"] = sim_cfg.cycles
    return eps


def demos_cfg(n=3):
    return get_config("tiny", TINY + [f"data.num_episodes={n}"])


def snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------------------
# cfgdp demos: a new or empty directory, or one that cfgdp demos wrote
# ----------------------------------------------------------------------------------------------


def test_demos_go_only_into_new_empty_or_demos_directories(tmp_path):
    cfg = demos_cfg()
    make_demos(cfg, tmp_path / "new" / "screw", generate=fake_generate, **QUIET)  # missing: created
    summary = json.loads((tmp_path / "new" / "screw" / "dataset.json").read_text())
    assert summary["writer"] == "cfgdp demos" and summary["source"] == "scripted"
    make_demos(cfg, tmp_path / "new" / "screw", generate=fake_generate, **QUIET)  # its own: resumes
    empty = tmp_path / "empty"
    (empty / ".cache").mkdir(parents=True)  # hidden entries do not count
    make_demos(cfg, empty, generate=fake_generate, **QUIET)
    legacy = tmp_path / "new" / "screw" / "dataset.json"  # a summary from before the writer field
    old = {k: v for k, v in summary.items() if k not in ("writer", "source")}
    legacy.write_text(json.dumps(old))
    check_demos_directory(legacy.parent)

    other = tmp_path / "notes"
    other.mkdir()
    (other / "robot.txt").write_text("my recordings")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "dataset.json").write_text(json.dumps({"version": 1, "files": []}))
    imported = tmp_path / "imported"
    imported.mkdir()
    (imported / "dataset.json").write_text(json.dumps({"source": "lerobot", "status": "complete"}))
    cases = [(other, "is not empty"), (foreign, "did not write"), (imported, "imported from lerobot")]
    for d, words in cases:
        before = snapshot(d)
        for force in (False, True):  # --force regenerates demos, never another writer's data
            with pytest.raises(ConfigError, match=words) as e:
                make_demos(cfg, d, force=force, generate=fake_generate, **QUIET)
            assert str(d) in str(e.value)
        assert snapshot(d) == before and sorted(p.name for p in d.iterdir()) == sorted(
            Path(k).parts[0] for k in before)


def test_demos_cli_refuses_an_import_with_one_line(tmp_path, monkeypatch, capsys):
    d = tmp_path / "robot"
    d.mkdir()
    (d / "dataset.json").write_text(json.dumps({"source": "rosbag2"}))
    (d / "episode_0000.mcap").write_bytes(b"recorded")
    before = snapshot(d)
    monkeypatch.setattr(cli, "COMMANDS", {"demos": cli.COMMANDS["demos"]})
    assert cli.main(["demos", "--config", "tiny", "--data", str(d), "--force", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(d) in err[0] and "imported from rosbag2" in err[0]
    assert snapshot(d) == before


# ----------------------------------------------------------------------------------------------
# The data a run was trained on
# ----------------------------------------------------------------------------------------------


def test_fingerprint_survives_a_rerun_and_tells_other_data(tmp_path):
    cfg = demos_cfg()
    d = tmp_path / "screw"
    make_demos(cfg, d, generate=fake_generate, **QUIET)
    fp = load_dataset(d, verbose=False).fingerprint
    assert fp["files"] == [f"episode_{i:04d}.mcap" for i in range(3)] and fp["summary_sha256"]
    make_demos(cfg, d, generate=fake_generate, **QUIET)  # new timings in dataset.json, same episodes
    assert load_dataset(d, verbose=False).fingerprint == fp
    make_demos(demos_cfg(4), d, force=True, generate=fake_generate, **QUIET)  # one episode more
    assert load_dataset(d, verbose=False).fingerprint["sha256"] != fp["sha256"]
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "screw", moved)  # the same data elsewhere: the same fingerprint
    assert load_dataset(moved, verbose=False).fingerprint["sha256"] == \
        load_dataset(d, verbose=False).fingerprint["sha256"]


@pytest.mark.slow
def test_resume_or_reuse_on_other_data_is_refused(tmp_path):
    from cfgdp_jax.training.train import DATA_NAME, check_run_settings, resolve_config, train_run

    cfg = get_config("tiny", TINY + ["data.num_episodes=3", "num_steps=2", "checkpoint_every=2",
                                     "log_every=1", "warmup_steps=1"])
    a, b = tmp_path / "screw", tmp_path / "robot"
    make_demos(cfg, a, generate=fake_generate, **QUIET)
    make_demos(get_config("tiny", TINY + ["data.num_episodes=3", "data.seed=7"]), b,
               generate=fake_generate, **QUIET)
    ds_a, ds_b = load_dataset(a, verbose=False), load_dataset(b, verbose=False)
    run = tmp_path / "run"
    assert train_run(cfg, ds_a, run, **QUIET) == 0
    recorded = json.loads((run / DATA_NAME).read_text())
    assert recorded == ds_a.fingerprint and recorded["directory"] == str(a.resolve())

    before = snapshot(run)
    with pytest.raises(ConfigError) as e:  # `cfgdp train` resuming on other data
        train_run(cfg, ds_b, run, **QUIET)
    assert str(a.resolve()) in str(e.value) and str(b.resolve()) in str(e.value)
    assert ds_a.fingerprint["sha256"][:12] in str(e.value) and ds_b.fingerprint["sha256"][:12] in str(e.value)
    with pytest.raises(ConfigError, match="trained on"):  # `cfgdp paper` reusing a finished run
        check_run_settings(resolve_config(cfg, ds_b), run, dataset=ds_b)
    from cfgdp_jax.evaluation.paper import QUICK, run_paper

    runs = tmp_path / "runs"  # `cfgdp paper --data robot` meeting the run: refused at the plan
    shutil.copytree(run, runs / "cfgdp-tiny-seed0")
    with pytest.raises(ConfigError, match="trained on .*screw"):
        run_paper("tiny", 1, str(b), runs_root=str(runs), reports_root=str(tmp_path / "reports"),
                  overrides=TINY, progress=False, estimate=False, scope=QUICK, log=lambda *a, **k: None)
    assert sorted(p.name for p in runs.iterdir()) == ["cfgdp-tiny-seed0"]
    assert not (tmp_path / "reports").exists()
    assert snapshot(run) == before
    check_run_settings(resolve_config(cfg, ds_a), run, dataset=ds_a)  # its own data: reused

    (run / DATA_NAME).unlink()  # a run from before runs recorded their data: resumed, recorded
    check_run_settings(resolve_config(cfg, ds_b), run, dataset=ds_b)
    assert train_run(cfg, ds_a, run, **QUIET) == 0
    assert json.loads((run / DATA_NAME).read_text()) == ds_a.fingerprint


# ----------------------------------------------------------------------------------------------
# Run names and make
# ----------------------------------------------------------------------------------------------


def _make(*args):
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}  # under `make test`
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), *args], capture_output=True,
                          text=True, timeout=120, env=env)


def test_default_run_names_carry_the_data_name():
    assert cli.default_run_dir("cfgdp", "cpu", 0, "data/screw") == "runs/cfgdp-cpu-seed0"  # paper's
    assert cli.default_run_dir("dp", "tiny", 3, "data/robot/") == "runs/dp-tiny-robot-seed3"
    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    for data in ("data/screw", "data/robot"):  # the Makefile's RUN default is the same
        out = _make("-n", "eval", f"DATA={data}", "CONFIG=tiny", "SEED=2").stdout
        assert f"--run {cli.default_run_dir('cfgdp', 'tiny', 2, data)} " in out, out


@pytest.mark.skipif(shutil.which("make") is None, reason="no make on this machine")
def test_make_never_simulates_demos_into_other_data(tmp_path):
    missing, empty = tmp_path / "robto", tmp_path / "empty"
    empty.mkdir()
    # PYTHON / CFGDP / PY that fail: nothing can be installed or generated even if a rule ran
    over = ["PYTHON=false", "CFGDP=false", "PY=false"]
    dry = _make("-n", "train", f"DATA={missing}", *over)
    assert dry.returncode != 0 and "demos" not in dry.stdout
    assert dry.stderr.strip().endswith(f"{missing} has no dataset.json: run make demos or make import.  Stop.")
    # a real run where the environment is built (setup then has nothing to do), else a dry one
    dry_only = ["-n"] if _make("-q", ".venv/.installed").returncode else []
    for data in (missing, empty):
        for target in ("train", "probe", "paper"):
            r = _make(*dry_only, target, f"DATA={data}", *over)
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and len(lines) == 1, (target, r.stdout, r.stderr)
            assert f"{data} has no dataset.json: run make demos or make import" in lines[0]
            assert r.stdout == ""
    assert not missing.exists() and list(empty.iterdir()) == []
    ok = _make("-n", "demos", f"DATA={missing}", *over)  # asked for explicitly: demos are written
    assert ok.returncode == 0 and f"false demos --config cpu --data {missing}" in ok.stdout
    default = _make("-n", "train", "DATA=data/screw", *over)
    assert "--data data/screw" in default.stdout  # the default data: demos first if missing
