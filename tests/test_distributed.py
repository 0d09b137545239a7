"""Several processes (cfgdp_jax/distributed.py, docs/distributed.md): two CPU processes on
127.0.0.1 (gloo collectives) train the loss curve of one process with the same global batch,
each holding only its share of the episode files; a killed process stops the other and leaves
a readable last checkpoint, which one process resumes to the uninterrupted run's parameters."""

import json
import os
import signal
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from cfgdp_jax import checkpoint as ck
from cfgdp_jax import distributed
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.dataset import load_dataset
from cfgdp_jax.data.synthetic import synthetic_episode
from cfgdp_jax.training import train as tr

# micro models (as tests/test_training.py), one metrics row per step, validation at the end only
MICRO = ["image_height=32", "image_width=32", "crop_height=28", "crop_width=28",
         "encoder_channels=8", "encoder_dim=8", "down_dims=16", "n_groups=4",
         "diffusion_step_embed_dim=8", "step_embed_dim=4", "horizon=8", "action_horizon=4",
         "batch_size=8", "num_steps=8", "checkpoint_every=2", "val_every=0", "log_every=1",
         "warmup_steps=3", "val_batches=1", "lr=1e-3", "policy.name=cfgdp"]


@pytest.fixture(scope="module")
def one_process(data_dir, tmp_path_factory):
    """One process, two data shards: the batches two processes draw."""
    run = tmp_path_factory.mktemp("runs") / "one"
    cfg = get_config("tiny", MICRO + ["train.data_shards=2"])
    assert tr.train_run(cfg, load_dataset(data_dir, verbose=False), run, progress=False) == 0
    return run


def _cmd(data_dir, run, *extra):
    return [sys.executable, "-m", "cfgdp_jax.cli", "train", "--config", "tiny", "--data", str(data_dir),
            "--run", str(run), "--no-progress", *MICRO, *extra]


def _rows(run):
    return [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines()]


def _params(run, step=None):
    path = ck.latest_checkpoint(Path(run) / "checkpoints") if step is None else \
        ck.checkpoint_path(Path(run) / "checkpoints", step)
    arrays, meta = ck.read_checkpoint(path)
    return {k: v for k, v in arrays.items() if k.startswith("params")}, meta


def _assert_same_params(a, b):
    """To a tenth of one lr step (tiny's lr 1e-3) after 8 steps: Adam turns reduction-order
    noise on near-zero gradients into sign flips of g / sqrt(v) (tests/test_training.py's
    sharded-step test: 1 % after 3 steps); other batches move them by ~ lr per step."""
    assert a.keys() == b.keys() and a
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-4, err_msg=k)


def test_two_processes_train_the_one_process_curve(one_process, data_dir, tmp_path):
    run = tmp_path / "two"
    proc = subprocess.run(_cmd(data_dir, run, "train.processes=2"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    # each process read only the episode files of its data shard
    shares = re.findall(r"process \d of 2: data shards [^)]*\)", proc.stderr)
    assert len(shares) == 2, proc.stderr[-4000:]
    p0 = next(x for x in shares if "process 0 of 2" in x)
    p1 = next(x for x in shares if "process 1 of 2" in x)
    assert "episode_0000.mcap, episode_0001.mcap, episode_0002.mcap)" in p0 and "episode_0003" not in p0
    assert "episode_0003.mcap, episode_0004.mcap, episode_0005.mcap)" in p1 and "episode_0002" not in p1

    one, two = _rows(one_process), _rows(run)
    # process 0 alone wrote the metrics: one row per step and the final validation, no duplicates
    assert [r["step"] for r in two] == [r["step"] for r in one] == list(range(1, 9)) + [8]
    loss1, loss2 = [r["loss"] for r in one if "loss" in r], [r["loss"] for r in two if "loss" in r]
    np.testing.assert_allclose(loss2, loss1, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([r["grad_norm"] for r in two if "loss" in r],
                               [r["grad_norm"] for r in one if "loss" in r], rtol=1e-4)
    assert loss1[0] != loss1[-1]  # the steps did train
    for k in ("val_loss", "val_action_mse"):  # the validation, on shard 0's episode, matches too
        np.testing.assert_allclose(two[-1][k], one[-1][k], rtol=1e-4)
    assert [s for s, _ in ck.list_checkpoints(run / "checkpoints")] == [4, 6, 8]
    a, meta2 = _params(run)
    b, meta1 = _params(one_process)
    _assert_same_params(a, b)
    assert meta2["train_episode_length"] == meta1["train_episode_length"]
    assert meta2["normalizer"] == meta1["normalizer"]  # fitted on all shards' train frames
    assert not list((run / "checkpoints").glob(".ckpt_*"))

    # the shards are what the two processes share: one process without them draws other batches
    ds = load_dataset(data_dir, verbose=False)
    cfg = tr.resolve_config(get_config("tiny", MICRO), ds)
    fns = tr.make_train(cfg, ds)
    _, m = fns.train_step(fns.init_state(), fns.data)
    assert abs(float(m["loss"]) - loss1[0]) > 1e-4


def _children(pid: int) -> dict[int, int]:
    """{CFGDP_PROCESS_ID: pid} of the processes launch_local started under `pid`."""
    out = {}
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    for k in map(int, kids):
        env = Path(f"/proc/{k}/environ").read_bytes().split(b"\0")
        ids = [e.split(b"=", 1)[1] for e in env if e.startswith(b"CFGDP_PROCESS_ID=")]
        if ids:
            out[int(ids[0])] = k
    return out


def test_killed_process_stops_the_other_and_one_process_resumes(one_process, data_dir, tmp_path):
    run = tmp_path / "killed"
    env = dict(os.environ, CFGDP_TEST_STEP_DELAY_S="0.5")
    proc = subprocess.Popen(_cmd(data_dir, run, "train.processes=2"), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 300
        while not ck.list_checkpoints(run / "checkpoints"):
            assert proc.poll() is None, proc.stderr.read().decode()[-4000:]
            assert time.time() < deadline, "no checkpoint within 300 s"
            time.sleep(0.05)
        kids = _children(proc.pid)
        assert sorted(kids) == [0, 1]
        os.kill(kids[1], signal.SIGKILL)
        # bounded: the launcher ends process 0 (SIGTERM, SIGKILL after STOP_GRACE_S) or process
        # 0's next all-reduce fails first; a hang would run into the timeout
        code = proc.wait(timeout=distributed.STOP_GRACE_S + 60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read().decode()
    assert code != 0, err[-3000:]
    with pytest.raises(ProcessLookupError):  # process 0 is gone too
        os.kill(kids[0], 0)
    steps = [s for s, _ in ck.list_checkpoints(run / "checkpoints")]
    assert steps and max(steps) < 8, steps  # really killed mid-run
    _params(run)  # the last checkpoint reads whole

    # one process resumes the two processes' checkpoint (the same two data shards) and ends
    # where the uninterrupted run ended
    cfg = get_config("tiny", MICRO + ["train.data_shards=2"])
    assert tr.train_run(cfg, load_dataset(data_dir, verbose=False), run, progress=False) == 0
    _assert_same_params(_params(run)[0], _params(one_process)[0])
    loss = {r["step"]: r["loss"] for r in _rows(run) if "loss" in r}
    ref = {r["step"]: r["loss"] for r in _rows(one_process) if "loss" in r}
    assert sorted(loss) == sorted(ref)
    np.testing.assert_allclose([loss[s] for s in sorted(ref)], [ref[s] for s in sorted(ref)], rtol=1e-5, atol=1e-6)


def test_cluster_from_env_and_settings():
    assert distributed.cluster_from_env({}) is None
    c = distributed.cluster_from_env({"CFGDP_COORDINATOR": "10.0.0.1:1234", "CFGDP_NUM_PROCESSES": "4",
                                      "CFGDP_PROCESS_ID": "3"})
    assert (c.coordinator, c.num_processes, c.process_id) == ("10.0.0.1:1234", 4, 3)
    assert distributed.cluster_from_env({"CFGDP_COORDINATOR": "h:1", "CFGDP_NUM_PROCESSES": "1",
                                         "CFGDP_PROCESS_ID": "0"}) is None  # one process
    with pytest.raises(ValueError, match="CFGDP_PROCESS_ID"):
        distributed.cluster_from_env({"CFGDP_COORDINATOR": "h:1", "CFGDP_NUM_PROCESSES": "2"})
    with pytest.raises(ValueError, match="CFGDP_PROCESS_ID=2"):
        distributed.cluster_from_env({"CFGDP_COORDINATOR": "h:1", "CFGDP_NUM_PROCESSES": "2",
                                      "CFGDP_PROCESS_ID": "2"})
    # SLURM / Open MPI with several tasks: jax's own detection; one task: a single process
    assert distributed.cluster_from_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "16"}).source == "SLURM"
    assert distributed.cluster_from_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None
    assert distributed.cluster_from_env({"OMPI_COMM_WORLD_SIZE": "2"}).source == "Open MPI"
    assert not distributed.initialize("off", env={"OMPI_COMM_WORLD_SIZE": "2"})
    for bad, field in (("train.distributed=on", "train.distributed"), ("train.processes=0", "train.processes"),
                       ("train.data_shards=3", "train.batch_size")):  # tiny's batch of 16
        with pytest.raises(ConfigError, match=field):
            get_config("tiny", [bad])
    assert jax.process_count() == 1
    with pytest.raises(ConfigError, match="without train episodes"):
        tr.data_share(get_config("tiny", MICRO + ["train.data_shards=8", "batch_size=8"]),
                      _six_episodes())


def test_data_shares_read_their_files_and_know_the_whole_data(data_dir):
    """Each process's share (here both shares, read apart on one process) gives the normaliser,
    S_t0 length and control rate of the whole data, and a share reads only its files."""
    from cfgdp_jax.data.dataset import shard_blocks
    from cfgdp_jax.policies import normalizer as nl

    whole = load_dataset(data_dir, verbose=False)
    cfg = get_config("tiny", MICRO + ["train.data_shards=2"])
    share = tr.data_share(cfg, whole)
    assert [list(e) for e in share.shard_episodes] == [[0, 1, 2], [3, 4, 5]] and share.shard_ids == (0, 1)
    assert share.train_episode_length == tr.train_episode_length(whole)
    assert share.control_hz == tr.data_control_hz(cfg, whole)
    assert nl.to_dict(nl.fit_normalizer(share.qpos_range, share.action_range, whole.image_shape,
                                        cameras=whole.camera_names)) == \
        nl.to_dict(tr.fit_dataset_normalizer(whole))
    assert [b.tolist() for b in shard_blocks(7, 3)] == [[0, 1, 2], [3, 4], [5, 6]]
    part = load_dataset(data_dir, files=[3, 4, 5], verbose=False)
    assert part.files == ("episode_0003.mcap", "episode_0004.mcap", "episode_0005.mcap")
    assert part.fingerprint == whole.fingerprint  # the run records the whole directory
    np.testing.assert_array_equal(part.head, whole.head[whole.episode_slice(3).start:])


def _six_episodes():
    from cfgdp_jax.data.dataset import dataset_from_episodes

    return dataset_from_episodes([synthetic_episode(20, 32, 32, seed=i, split="train") for i in range(6)])
