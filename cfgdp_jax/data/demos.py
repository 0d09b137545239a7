"""`cfgdp demos`: simulate the scripted demonstrator and write one MCAP file per episode.

    cfgdp demos --config cpu --data data/screw [data.num_episodes=200 ...] [--force]

Episode i (0 <= i < data.num_episodes) is simulated from seed `data.seed * 100_000 + i` and
written to `<data>/episode_{i:04d}.mcap`. The train/val split is by episode: a permutation of
range(n) drawn with numpy's default_rng(data.split_seed); its first round(n * val_fraction)
entries are "val", the rest "train"; each episode's metadata records its split. Episodes are
simulated data.batch_envs at a time (vmapped) by `sim.scripted.generate_episodes`. A rerun
skips episodes whose file exists and reads back fine, and redoes missing or corrupt ones;
`--force` redoes all. `<data>/dataset.json` records the settings (written first, with
"status": "incomplete") and, at the end, the summary (counts, split, success rate, S_t at
which each cycle ends, per-stage times). A directory holding a dataset made with other
settings (image size, K, seeds, ...) is refused (exit 2) and left as it is. Demos are written
only into a new (missing or empty) directory or one that `cfgdp demos` wrote (its dataset.json
says "writer": "cfgdp demos"); any other directory, an imported one included, is refused with
--force too, and nothing in it is touched.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cfgdp_jax.config import Config, ConfigError, to_dict, with_settings_added_later
from cfgdp_jax.data.episode import EpisodeError
from cfgdp_jax.data.features import config_features
from cfgdp_jax import fileio
from cfgdp_jax.data.mcap_io import read_episode, read_metadata, write_episode
from cfgdp_jax import tasks
from cfgdp_jax.sim import scripted
from cfgdp_jax.tasks.stats import describe_lengths

_log = logging.getLogger(__name__)

SEED_STRIDE = 100_000  # episode i of dataset seed s uses simulator seed s * SEED_STRIDE + i
SUMMARY_NAME = "dataset.json"
SUMMARY_VERSION = 1
WRITER = "cfgdp demos"  # dataset.json's "writer": the directories make_demos may write into
# data.* settings that change what the episodes are (seeds, split); sim.* all do.
_DATA_FINGERPRINT = ("num_episodes", "seed", "split_seed", "val_fraction")

# generate(sim_cfg, seeds, render=True, batch_size=B) -> [episode dict], like
# sim.scripted.generate_episodes (B: the fixed vmapped width, data.batch_envs).
GenerateFn = Callable[..., list]


def episode_path(directory: str | os.PathLike, i: int) -> Path:
    return Path(directory) / f"episode_{i:04d}.mcap"


def episode_seeds(cfg: Config) -> np.ndarray:
    """int64 [n]: the simulator seed of each episode."""
    return cfg.data.seed * SEED_STRIDE + np.arange(cfg.data.num_episodes, dtype=np.int64)


def split_assignment(num_episodes: int, val_fraction: float, split_seed: int) -> np.ndarray:
    """<U5 [n]: "train" / "val" per episode, from a fixed permutation (see the module doc)."""
    perm = np.random.default_rng(split_seed).permutation(num_episodes)
    n_val = int(round(num_episodes * val_fraction))
    split = np.full(num_episodes, "train", dtype="<U5")
    split[perm[:n_val]] = "val"
    return split


def _fingerprint(cfg: Config) -> dict:
    return {"sim": to_dict(cfg.sim), "data": {k: getattr(cfg.data, k) for k in _DATA_FINGERPRINT}}


def written_by_demos(summary: dict) -> bool:
    """Whether a dataset.json (parsed) was written by `cfgdp demos` (its "writer"; a summary from
    before that field: the demos' "seed_rule" and no importer's "source")."""
    return summary.get("writer") == WRITER or ("seed_rule" in summary and "source" not in summary)


def check_demos_directory(directory: str | os.PathLike) -> None:
    """Raise ConfigError (naming `directory`) unless `cfgdp demos` may write there: it is missing,
    empty (hidden entries aside) or holds a dataset.json that `cfgdp demos` wrote."""
    directory = Path(directory)
    if not directory.is_dir():
        return  # missing (a path that is a file is refused by make_demos)
    summary_path = directory / SUMMARY_NAME
    keep = "use another --data directory for demos (nothing was changed)"
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text())
            source = summary.get("source")
        except (OSError, ValueError, AttributeError) as e:
            raise ConfigError(f"{summary_path}: unreadable dataset summary ({e}); move it away or "
                              f"{keep}") from None
        if written_by_demos(summary):
            return
        what = (f"episodes imported from {source} (`cfgdp import`)" if source in ("rosbag2", "lerobot")
                else f"a {SUMMARY_NAME} that `cfgdp demos` did not write")
        raise ConfigError(f"{directory} holds {what}; {keep}")
    entries = sorted(p.name for p in directory.iterdir() if not p.name.startswith("."))
    if entries:
        raise ConfigError(f"{directory} is not empty ({len(entries)} entries: "
                          f"{', '.join(entries[:3])}{', ...' if len(entries) > 3 else ''}) and has no "
                          f"{SUMMARY_NAME} of `cfgdp demos`: demos go into a new or empty directory or "
                          f"one that `cfgdp demos` wrote; {keep}")


def check_compatible(cfg: Config, directory: Path) -> None:
    """Raise ConfigError (naming the fields) if `directory` holds a dataset made with other
    settings. Uses dataset.json, or, without it, the metadata of an existing episode file."""
    summary_path = directory / SUMMARY_NAME
    want = _fingerprint(cfg)
    diffs: list[str] = []
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text())
            if summary.get("source") in ("rosbag2", "lerobot"):
                raise ConfigError(f"{directory} holds episodes imported from {summary['source']}"
                                  f" (`cfgdp import`); use another --data directory for demos "
                                  f"(nothing was changed)")
            have = with_settings_added_later(summary["fingerprint"])  # a summary from before a setting
        except ConfigError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{summary_path}: unreadable dataset summary ({e}); move it away "
                              f"or pass --force to regenerate the dataset") from None
        for section in ("sim", "data"):
            h, w = have.get(section, {}), want[section]
            for k in sorted(set(h) & set(w)):
                if h[k] != w[k]:
                    diffs.append(f"{section}.{k}={h[k]!r} there, {w[k]!r} now")
    else:
        files = sorted(directory.glob("episode_*.mcap"))
        for f in files:
            try:
                md = read_metadata(f)
                c, e = md["cfgdp"], md["episode"]
            except (EpisodeError, KeyError):
                continue  # a bad file is redone anyway; look at the next one
            checks = [("sim.image_height", c.get("image_height"), cfg.sim.image_height),
                      ("sim.image_width", c.get("image_width"), cfg.sim.image_width),
                      ("sim.cycles", e.get("required_cycles"), cfg.sim.cycles)]
            diffs = [f"{n}={h!r} there, {w!r} now" for n, h, w in checks if h != w]
            break
    if diffs:
        raise ConfigError(f"{directory} holds a dataset made with other settings "
                          f"({'; '.join(diffs)}): use another --data directory, or --force to "
                          f"regenerate it (nothing was changed)")


def _existing_ok(path: Path, seed: int, split: str, cfg: Config) -> tuple[dict | None, str | None]:
    """(episode, None) if `path` reads back fine and is the right episode, else (None, why)."""
    if not path.exists():
        return None, None
    try:
        ep = read_episode(path)
    except EpisodeError as e:
        return None, str(e)
    m = ep["meta"]
    if int(m["seed"]) != int(seed) or m["split"] != split:
        return None, f"{path}: seed/split {m['seed']}/{m['split']}, expected {seed}/{split}"
    for cam in ep["features"].camera_names:
        if ep[cam].shape[1:3] != (cfg.sim.image_height, cfg.sim.image_width):
            return None, f"{path}: images are {ep[cam].shape[1:3]}, expected " \
                         f"{(cfg.sim.image_height, cfg.sim.image_width)}"
    return ep, None


def _light(ep: dict) -> dict:
    """What the summary needs of an episode: its task's trace fields and meta (drop the images
    to keep memory flat)."""
    return {**{k: np.asarray(ep[k]) for k in tasks.of_episode(ep).field_names}, "meta": ep["meta"]}


def make_demos(cfg: Config, directory: str | os.PathLike, *, force: bool = False,
               generate: GenerateFn | None = None, progress: bool = True,
               log: Callable[[str], None] | None = None) -> dict:
    """Generate (or complete) the dataset in `directory`; return the summary (dataset.json).

    generate: generate(sim_cfg, seeds, render=True, batch_size=B) -> list of episode dicts;
        default: sim.scripted's rollout and render stages, timed separately.
    Raises ConfigError for a directory holding a dataset made with other settings (unless
    force); a bad existing episode file is regenerated (atomic overwrite), a good one kept.
    """
    directory = Path(directory)
    log = log or _log.info
    if cfg.sim.hold_steps or cfg.sim.arm_speed != 1.0:
        raise ConfigError(f"sim.hold_steps={cfg.sim.hold_steps}, sim.arm_speed={cfg.sim.arm_speed}: clock "
                          "perturbations are for evaluation only (the scripted demonstrator follows the clock); "
                          "demos are recorded without them (nothing was written)")
    tasks.of(cfg.sim)  # an unknown sim.task: ConfigError before anything is written
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"--data {directory}: exists and is not a directory")
    check_demos_directory(directory)  # with force too: never over another writer's data
    directory.mkdir(parents=True, exist_ok=True)
    if not force:
        check_compatible(cfg, directory)
    sim_timing: dict[str, float] = {}
    if generate is None:
        generate = _timed_simulator(sim_timing)
    n = cfg.data.num_episodes
    if force:  # files of a larger earlier dataset would otherwise be loaded with this one
        for f in sorted(directory.glob("episode_*.mcap")):
            stem = f.stem.split("_", 1)[1]
            if stem.isdigit() and int(stem) >= n:
                log(f"--force: removing {f} (beyond data.num_episodes={n})")
                f.unlink()
    seeds = episode_seeds(cfg)
    split = split_assignment(n, cfg.data.val_fraction, cfg.data.split_seed)
    base = {"version": SUMMARY_VERSION, "writer": WRITER, "source": "scripted",
            "fingerprint": _fingerprint(cfg), "features": config_features(cfg).to_json(),
            "config": {"name": cfg.name, "sim": to_dict(cfg.sim), "data": to_dict(cfg.data)},
            "seed_rule": f"episode i uses simulator seed data.seed * {SEED_STRIDE} + i",
            "split_rule": "numpy default_rng(data.split_seed).permutation(n); first "
                          "round(n * val_fraction) are val"}
    fileio.write_json_atomic(directory / SUMMARY_NAME, {**base, "status": "incomplete"})

    t_check = time.perf_counter()
    done: dict[int, dict] = {}
    todo: list[int] = []
    for i in range(n):
        if force:
            todo.append(i)
            continue
        ep, why = _existing_ok(episode_path(directory, i), int(seeds[i]), str(split[i]), cfg)
        if ep is not None:
            done[i] = _light(ep)
        else:
            if why:
                log(f"redoing {why}")
            todo.append(i)
    t_check = time.perf_counter() - t_check
    if done:
        log(f"{len(done)} of {n} episodes already in {directory}; generating {len(todo)}")

    timing = {"check_existing_s": t_check, "simulate_render_s": 0.0, "encode_write_s": 0.0}
    bar = None
    if progress and todo:
        from cfgdp_jax.progress import Progress
        bar = Progress(total=len(todo), desc="demos", unit="ep", file=sys.stderr)
    t_all = time.perf_counter()
    B = cfg.data.batch_envs
    try:
        for b in range(0, len(todo), B):
            idx = todo[b:b + B]
            t0 = time.perf_counter()
            eps = generate(cfg.sim, [int(seeds[i]) for i in idx], render=True, batch_size=B)
            timing["simulate_render_s"] += time.perf_counter() - t0
            if len(eps) != len(idx):
                raise EpisodeError(f"generate_episodes returned {len(eps)} episodes for "
                                   f"{len(idx)} seeds")
            t0 = time.perf_counter()
            for i, ep in zip(idx, eps):
                meta = dict(ep.get("meta", {}))
                meta.update(seed=int(seeds[i]), split=str(split[i]),
                            required_cycles=int(meta.get("required_cycles", cfg.sim.cycles)),
                            length=int(len(ep["timestep"])))
                meta.setdefault("source", "scripted")
                ep = {**ep, "meta": meta, "features": config_features(cfg)}
                write_episode(episode_path(directory, i), ep, cfg.data.image_format,
                              cfg.data.jpeg_quality, overwrite=True)
                done[i] = _light(ep)
            timing["encode_write_s"] += time.perf_counter() - t0
            if bar is not None:  # a batch at a time: the episodes of one batch finish together
                bar.update(len(idx))
            del eps
    finally:
        if bar is not None:
            bar.close()
    timing["generate_total_s"] = time.perf_counter() - t_all
    timing.update(sim_timing)

    summary = summarize(cfg, [done[i] for i in range(n)], split)
    summary.update(base)
    summary.update(status="complete", generated=len(todo), reused=n - len(todo), timing=timing,
                   files=[episode_path(directory, i).name for i in range(n)])
    fileio.write_json_atomic(directory / SUMMARY_NAME, summary)
    if summary["success_rate"] < 1.0:
        _log.warning(f"{summary['num_failed']} of {n} scripted demos failed "
                     f"(episodes {', '.join(map(str, summary['failed_episodes'][:10]))}"
                     f"{', ...' if summary['num_failed'] > 10 else ''})")
    return summary


def _timed_simulator(timing: dict[str, float]) -> GenerateFn:
    """sim.scripted.generate_episodes, in its two stages, adding their wall times (s) to
    timing["simulate_s"] (jitted vmapped rollout, compile included) and timing["render_s"]
    (cutting episodes + MuJoCo rendering of both cameras)."""
    def generate(sim_cfg, seeds, render=True, batch_size=None):
        env = scripted.cached_env(sim_cfg)
        t0 = time.perf_counter()
        traj = scripted.scripted_rollout(env, scripted.episode_keys(seeds), batch_size=batch_size)
        t1 = time.perf_counter()
        eps = scripted.episodes_from_rollout(traj, seeds, sim_cfg, env, render=render)
        t2 = time.perf_counter()
        timing["simulate_s"] = timing.get("simulate_s", 0.0) + (t1 - t0)
        timing["render_s"] = timing.get("render_s", 0.0) + (t2 - t1)
        return eps

    return generate


def summarize(cfg: Config, episodes: Sequence[dict], split: Sequence[str]) -> dict:
    """Counts, split, success rate, lengths and the task's statistics (Task.dataset_stats; the
    screwing task's: cycle-end S_t) of `episodes` (JSON-ready)."""
    split = [str(s) for s in split]
    success = np.array([bool(ep["meta"]["success"]) for ep in episodes])
    lengths = np.array([int(ep["meta"]["length"]) for ep in episodes])
    return {
        "num_episodes": len(episodes),
        "num_train": split.count("train"),
        "num_val": split.count("val"),
        "split": {"train": [i for i, s in enumerate(split) if s == "train"],
                  "val": [i for i, s in enumerate(split) if s == "val"]},
        "success_rate": float(success.mean()) if len(success) else 0.0,
        "num_failed": int((~success).sum()),
        "failed_episodes": [int(i) for i in np.flatnonzero(~success)],
        "length_steps": describe_lengths(lengths),
        **tasks.of(cfg.sim).dataset_stats(episodes, cfg.sim),
    }


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
