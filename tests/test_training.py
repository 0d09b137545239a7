"""Training: windows, checkpoints, `cfgdp train` (resume after SIGKILL, non-finite loss, bad
settings), and the policy API on a trained run. Micro models on 32x32 synthetic episodes
written as MCAP (PNG, lossless), so the CLI path is the real one."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax import cli
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax import checkpoint as ck
from cfgdp_jax.data.windows import build_window_index, gather_windows
from cfgdp_jax.policies.api import load_policy, load_run, make_batched_act
from cfgdp_jax.training import train as tr

MICRO = ["image_height=32", "image_width=32", "crop_height=28", "crop_width=28",
         "encoder_channels=8", "encoder_dim=8", "down_dims=16", "n_groups=4",
         "diffusion_step_embed_dim=8", "step_embed_dim=4", "horizon=8", "action_horizon=4",
         "batch_size=8", "num_steps=30", "checkpoint_every=10", "val_every=0", "log_every=5",
         "warmup_steps=5", "val_batches=1", "lr=1e-3"]


@pytest.fixture(scope="module")
def dataset(data_dir):
    return load_dataset(data_dir, verbose=False)


class Ref(NamedTuple):
    run: Path
    code: int


@pytest.fixture(scope="module")
def ref_run(dataset, tmp_path_factory):
    """An uninterrupted micro cfgdp run of 30 steps (checkpoints at 10, 20, 30)."""
    run = tmp_path_factory.mktemp("runs") / "ref"
    code = tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp"]), dataset, run, progress=False,
                        log=lambda *a, **k: None)
    return Ref(run, code)


# ----------------------------------------------------------------------------------------------
# Windows
# ----------------------------------------------------------------------------------------------


def test_window_padding_at_both_episode_edges():
    # two episodes of 3 and 5 frames; T_o = 2 (pad_before 1), T_a = 3 (pad_after 2), horizon 4
    idx = build_window_index(np.array([3, 8]), np.array([True, True]), horizon=4, pad_before=1, pad_after=2)
    data = {"head": jnp.arange(8)[:, None, None, None] * jnp.ones((1, 2, 2, 3), jnp.int32),
            "wrist": jnp.zeros((8, 2, 2, 3)), "qpos": jnp.arange(8.0)[:, None] * jnp.ones(7),
            "action": 100 + jnp.arange(8.0)[:, None] * jnp.ones(7), "timestep": jnp.array([0, 1, 2, 0, 1, 2, 3, 4])}
    b = gather_windows(data, jnp.asarray(idx), obs_horizon=2, horizon=4)
    frames = np.asarray(b["action"][:, :, 0] - 100).astype(int).tolist()
    assert frames == [[0, 0, 1, 2], [0, 1, 2, 2], [1, 2, 2, 2],                       # episode 0
                      [3, 3, 4, 5], [3, 4, 5, 6], [4, 5, 6, 7], [5, 6, 7, 7], [6, 7, 7, 7]]  # episode 1
    assert np.asarray(b["head"][:, :, 0, 0, 0]).tolist() == [f[:2] for f in frames]
    assert np.asarray(b["timestep"]).tolist() == [[0, 0], [0, 1], [1, 2], [0, 0], [0, 1], [1, 2], [2, 3], [3, 4]]
    pad = np.asarray(b["action_is_pad"]).astype(int).tolist()
    assert pad[2] == [0, 0, 1, 1] and pad[7] == [0, 0, 1, 1] and pad[0] == [0, 0, 0, 0]
    only_second = build_window_index(np.array([3, 8]), np.array([False, True]), horizon=4,
                                     pad_before=1, pad_after=2)
    np.testing.assert_array_equal(only_second, idx[3:])


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------


class NT(NamedTuple):
    a: jax.Array
    b: tuple


def test_checkpoint_round_trip_atomic_keep_and_no_pickle(tmp_path):
    tree = {"p": {"w": jnp.arange(6.0).reshape(2, 3), "i": jnp.int32(4)},
            "o": NT(jnp.ones(2, jnp.bfloat16), (jnp.zeros(1), jnp.array([1, 2], jnp.uint32)))}
    for s in (1, 2, 3, 4):
        ck.save_checkpoint(tmp_path, s, tree, {"note": "x"}, keep=2)
    assert [s for s, _ in ck.list_checkpoints(tmp_path)] == [3, 4]
    assert not list(tmp_path.glob(".tmp*"))
    arrays, meta = ck.read_checkpoint(ck.latest_checkpoint(tmp_path))
    assert meta == {"note": "x", "step": 4}
    back = ck.unflatten_into(jax.eval_shape(lambda: tree), arrays)
    for x, y in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(tree)):
        assert x.dtype == y.dtype and np.array_equal(np.asarray(x, np.float64), np.asarray(y, np.float64))
    with pytest.raises(ConfigError, match="p/w"):
        ck.unflatten_into({"p": {"w": jnp.zeros((3, 3))}}, arrays)
    with pytest.raises(ValueError, match="object"):
        ck.save_checkpoint(tmp_path, 9, {"bad": np.array([{}], dtype=object)}, {})
    bad = tmp_path / "ckpt_00000099.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="ckpt_00000099"):
        ck.read_checkpoint(bad)


# ----------------------------------------------------------------------------------------------
# cfgdp train
# ----------------------------------------------------------------------------------------------


def test_train_writes_run_and_loss_falls(ref_run):
    assert ref_run.code == 0
    r = ref_run.run
    assert [s for s, _ in ck.list_checkpoints(r / "checkpoints")] == [10, 20, 30]
    cfg = json.loads((r / "config.json").read_text())
    assert cfg["policy"]["name"] == "cfgdp" and cfg["policy"]["s_t0"] == pytest.approx(
        np.mean([30 + 4 * i for i in range(6) if i != 2]))
    rows = [json.loads(line) for line in (r / "metrics.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in rows if "loss" in x]
    assert len(losses) == 6 and losses[-1] < losses[0]
    assert any("val_loss" in x and np.isfinite(x["val_loss"]) for x in rows)
    assert not any("val_loss_eval" in x for x in rows)  # a diffusion policy has no dropout to leave out
    assert all({"step", "lr", "grad_norm", "time"} <= set(x) for x in rows if "loss" in x)
    assert (r / "loss_curve.png").stat().st_size > 1000


def test_resume_after_sigkill_matches_uninterrupted(ref_run, data_dir, dataset, tmp_path):
    run = tmp_path / "killed"
    env = dict(os.environ, CFGDP_TEST_STEP_DELAY_S="0.25")
    cmd = [sys.executable, "-m", "cfgdp_jax.cli", "train", "--policy", "cfgdp", "--config", "tiny",
           "--data", str(data_dir), "--run", str(run), "--seed", "0", "--no-progress", *MICRO]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 240
        while not ck.list_checkpoints(run / "checkpoints"):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.time() < deadline, "no checkpoint within 240 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    steps = [s for s, _ in ck.list_checkpoints(run / "checkpoints")]
    assert steps and max(steps) < 30, steps  # really killed mid-run
    code = tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp"]), dataset, run, progress=False,
                        log=lambda *a, **k: None)
    assert code == 0
    a, _ = ck.read_checkpoint(ck.checkpoint_path(run / "checkpoints", 30))
    b, _ = ck.read_checkpoint(ck.checkpoint_path(ref_run.run / "checkpoints", 30))
    assert a.keys() == b.keys()
    bad = [k for k in a if not np.array_equal(a[k], b[k])]
    assert not bad, f"resumed from {steps}: {len(bad)} arrays differ, e.g. {bad[:4]}"
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    logged = [x["step"] for x in rows if "loss" in x]
    assert logged == sorted(set(logged)) == [5, 10, 15, 20, 25, 30]  # no duplicated rows


def test_nonfinite_loss_stops_and_keeps_last_good_checkpoint(ref_run, dataset, tmp_path, monkeypatch, caplog):
    cfg = get_config("tiny", MICRO + ["policy.name=dp", "lr=1e30"])
    code = tr.train_run(cfg, dataset, tmp_path / "blowup", progress=False)
    assert code == tr.EXIT_NONFINITE == 3
    assert "non-finite loss" in caplog.text and caplog.records[-1].levelname == "ERROR"
    caplog.clear()
    assert ck.list_checkpoints(tmp_path / "blowup" / "checkpoints") == []  # nothing bad saved
    monkeypatch.setattr(tr, "_HOOK_NAN_AT", 15)
    code = tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp"]), dataset, tmp_path / "nan",
                        progress=False)  # the reference run's config: its compiled step is reused
    assert code == 3
    err = caplog.text
    assert "step 15" in err and "ckpt_00000010.npz" in err
    assert [s for s, _ in ck.list_checkpoints(tmp_path / "nan" / "checkpoints")] == [10]


def test_all_finite_finds_one_bad_element_in_any_float_leaf():
    def tree(a_last=1.0, c_last=0.0):  # the last element of a float32 and of a bfloat16 leaf
        a = np.ones((3, 4), np.float32)
        a[-1, -1] = a_last
        c = np.zeros(5, jnp.bfloat16)
        c[-1] = c_last
        return {"a": jnp.asarray(a), "b": {"c": jnp.asarray(c), "n": jnp.arange(4)}, "d": np.float32(2.0)}

    assert tr.all_finite(tree())
    for bad in ({"a_last": np.inf}, {"c_last": np.nan}, {"a_last": -np.inf}):
        assert not tr.all_finite(tree(**bad)), bad
    assert tr.all_finite({"n": jnp.array([2**31 - 1], jnp.int32)})  # integers are never "non-finite"


@pytest.mark.parametrize("override, field", [
    ("bogus_key=1", "bogus_key"),
    ("action_horizon=12", "policy.action_horizon"),
    ("lambda_max=-1", "policy.lambda_max"),
    ("obs_horizon=0", "policy.obs_horizon"),
    ("crop_height=40", "policy.crop_height"),
    ("image_height=48", "sim.image_height"),  # the dataset has 32x32 images
])
def test_cli_refuses_bad_settings_with_exit_code_2(data_dir, tmp_path, capsys, override, field):
    args = ["train", "--config", "tiny", "--data", str(data_dir), "--run", str(tmp_path / "r"),
            "--no-progress", *MICRO, override]
    assert cli.main(args) == 2
    assert field in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_resume_accepts_inference_settings_and_refuses_training_ones(ref_run, dataset, tmp_path):
    """config.INFERENCE_SETTINGS (lambda_max, tau, the sampler, ...) may change on a resume; a
    training setting may not (named in the error)."""
    run = tmp_path / "copy"
    shutil.copytree(ref_run.run, run)
    quiet = lambda *a, **k: None  # noqa: E731
    for change, field in (("p_uncond=0.2", "policy.p_uncond"), ("lr=0.01", "train.lr"),
                          ("down_dims=32", "policy.down_dims")):
        with pytest.raises(ConfigError, match=field):
            tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp", change]), dataset, run,
                         progress=False, log=quiet)
    inference = ["lambda_max=2.5", "tau=3", "lambda_mode=constant", "num_inference_steps=5"]
    assert tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp", *inference]), dataset, run,
                        progress=False, log=quiet) == 0
    saved = json.loads((run / "config.json").read_text())["policy"]
    assert (saved["lambda_max"], saved["tau"], saved["lambda_mode"]) == (2.5, 3.0, "constant")


# ----------------------------------------------------------------------------------------------
# Policy API
# ----------------------------------------------------------------------------------------------


def test_policy_runner_and_batched_act(ref_run, dataset):
    runner = load_policy(ref_run.run, key=jax.random.PRNGKey(1))
    runner.reset()
    ep = dataset.episode(0)
    lo, hi = dataset.action.min(0), dataset.action.max(0)  # all train actions span the range
    for t in (0, 1, 2):
        a = runner.act({"head": ep["head"][t], "wrist": ep["wrist"][t], "qpos": ep["qpos"][t], "timestep": t})
        assert a.shape == (4, 7)
        assert np.all(a >= lo - 1e-4) and np.all(a <= hi + 1e-4)  # clipped samples stay in range
    assert 0 <= runner.info["lambda"] < 1.1 and runner.info["latency_ms"] > 0
    # the first call's window repeats the first observation (training padding)
    run = load_run(ref_run.run)
    act = make_batched_act(run)
    w = {"head": np.stack([ep["head"][0]] * 2)[None], "wrist": np.stack([ep["wrist"][0]] * 2)[None],
         "qpos": np.stack([ep["qpos"][0]] * 2)[None], "timestep": np.zeros((1, 2), np.float32)}
    runner.reset()
    first = runner.act({"head": ep["head"][0], "wrist": ep["wrist"][0], "qpos": ep["qpos"][0], "timestep": 0})
    actions, lam = act(run.params, w, jax.random.fold_in(jax.random.PRNGKey(1), 0), run.guidance)
    np.testing.assert_allclose(np.asarray(actions)[0], first, atol=1e-5)
    assert float(lam[0]) == runner.info["lambda"]
    wb = {k: np.concatenate([v, v, v]) for k, v in w.items()}
    assert act(run.params, wb, jax.random.PRNGKey(0), run.guidance)[0].shape == (3, 4, 7)
    with pytest.raises(ConfigError, match="sim.image_height"):
        runner.act({"head": np.zeros((64, 64, 3), np.uint8), "wrist": ep["wrist"][0],
                    "qpos": ep["qpos"][0], "timestep": 3})


# ----------------------------------------------------------------------------------------------
# Data parallel (training/sharding.py) and inference-only exports
# ----------------------------------------------------------------------------------------------

SHARDED_CHECK = r"""
import json, sys
import jax, numpy as np
from cfgdp_jax.config import get_config
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.training import train as tr
micro, data = json.loads(sys.argv[1]), sys.argv[2]
ds = load_dataset(data, verbose=False)
out = {"devices": len(jax.devices())}
for dev in ("1", "all"):
    cfg = tr.resolve_config(get_config("tiny", micro + ["policy.name=cfgdp", "train.devices=" + dev]), ds)
    fns = tr.make_train(cfg, ds)
    state = fns.init_state()
    if dev == "all":
        hlo = fns.train_step.lower(state, fns.data).compile().as_text()
        out["all_reduce"] = "all-reduce" in hlo
        out["state_devices"] = len(jax.tree_util.tree_leaves(state)[0].sharding.device_set)
    losses, gnorms = [], []
    for _ in range(3):
        state, m = fns.train_step(state, fns.data)
        losses.append(float(m["loss"]))
        gnorms.append(float(m["grad_norm"]))
    leaves = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(jax.device_get(state["params"]))]
    out[dev] = {"loss": losses, "grad_norm": gnorms, "leaves": [x.ravel()[:64].tolist() for x in leaves],
                "norm": float(sum((x ** 2).sum() for x in leaves))}
print("RESULT " + json.dumps(out))
"""


def test_sharded_step_matches_single_device_step(data_dir):
    """Two forced host devices: train.devices=all splits the batch over both (the compiled step
    all-reduces) and gives the single-device update to float32 rounding. The gradient norm is
    compared tightly; the parameters to 1 % of one lr step (tiny's lr 1e-3), since Adam turns
    reduction-order noise on near-zero gradients into sign flips of g / sqrt(v)."""
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    proc = subprocess.run([sys.executable, "-c", SHARDED_CHECK, json.dumps(MICRO), str(data_dir)],
                          env=env, capture_output=True, text=True, timeout=600)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert proc.returncode == 0 and line, proc.stderr[-3000:]
    out = json.loads(line[0][7:])
    assert out["devices"] == 2 and out["all_reduce"] and out["state_devices"] == 2
    one, two = out["1"], out["all"]
    np.testing.assert_allclose(two["loss"], one["loss"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(two["grad_norm"], one["grad_norm"], rtol=1e-4)
    for a, b in zip(two["leaves"], one["leaves"]):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert abs(two["norm"] - one["norm"]) <= 1e-5 * one["norm"]
    assert one["loss"][0] != one["loss"][2]  # the steps did update the parameters


def test_devices_setting_is_checked(dataset):
    with pytest.raises(ConfigError, match="train.devices"):
        get_config("tiny", ["train.devices=two"])
    with pytest.raises(ConfigError, match="train.devices=64"):
        tr.make_train(tr.resolve_config(get_config("tiny", MICRO + ["train.devices=64"]), dataset), dataset)


def test_inference_export_loads_like_the_checkpoint_and_cannot_resume(ref_run, dataset, tmp_path):
    src = ck.latest_checkpoint(ref_run.run / "checkpoints")
    run = tmp_path / "exported"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "normalizer.json"):
        (run / name).write_bytes((ref_run.run / name).read_bytes())
    dst = ck.export_inference(src, run / "checkpoints" / src.name)
    arrays, meta = ck.read_checkpoint(dst)
    assert meta["inference_only"] and all(k.startswith("ema/") for k in arrays)
    assert dst.stat().st_size < 0.4 * src.stat().st_size
    a, b = load_run(ref_run.run), load_run(run)
    assert b.step == a.step == 30
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    log = []
    assert tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp"]), dataset, run, progress=False,
                        log=lambda *m, **k: log.append(m)) == 0
    assert "inference-only" in str(log)
    with pytest.raises(ConfigError, match="inference-only"):
        tr.train_run(get_config("tiny", MICRO + ["policy.name=cfgdp", "num_steps=40"]), dataset, run,
                     progress=False, log=lambda *m, **k: None)


def test_a_run_saved_before_the_settings_added_later_is_accepted(tmp_path):
    """A run's config.json from before the cycles' timing spread and sim.bolt_sink_mm
    (config.ADDED_LATER) reads as the values it was made with: resumed / reused, not refused;
    another value is refused."""
    from cfgdp_jax import config as C

    cfg = get_config("tiny", ["sim.task=press", "sim.cycles=3", "policy.s_t0=100"])
    saved = C.to_dict(cfg)
    for k in ("cycle_speed_spread", "cycle_pause_steps", "bolt_sink_mm"):
        saved["sim"].pop(k)
    (tmp_path / "config.json").write_text(json.dumps(saved))
    tr.check_run_settings(cfg, tmp_path)
    with pytest.raises(ConfigError, match="sim.bolt_sink_mm"):
        tr.check_run_settings(C.apply_overrides(cfg, {"sim.bolt_sink_mm": 2.0}), tmp_path)
