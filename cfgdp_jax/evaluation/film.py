"""Presentation films of recorded rollouts (MCAP), rendered after the fact (docs/evaluation.md).

    cfgdp video RUN_OR_EVAL_DIR [--seeds 30000000 ...] [--camera present|head|both] [--out DIR]

Each recorded state (qpos, workpiece pose, bolt and wrench angle: the `/scene` topic of
rollout files; older files get the wrench angle rebuilt from the joints) is set on the
presentation model of sim/present.py and rendered from a third-person camera at 640x360
(4x MSAA; `--shadows` for shadow maps), with an overlay: policy, S_t, lambda and the task's
state (Task.film_overlay; screwing: cycles counted / required, phase), and on the last frame
the task's outcome (Task.film_outcome; screwing: success, premature stop, repeated cycles,
timeout). Nothing is simulated again and the policy's cameras are untouched.

MP4: H.264 (libx264, yuv420p, +faststart: plays in browsers and common players) through PyAV;
where PyAV or its libx264 is missing, OpenCV's mp4v (MPEG-4 part 2; VLC / ffmpeg play it,
browsers mostly do not). Written atomically. `paper_films` picks three initial conditions of
the SELECTION seeds (closed_loop.selection_seeds) where the policies' outcomes differ and writes
the side-by-side films DP | ACT | CFG-DP (+ the other rows), an animated WebP preview and one
frame as PNG.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import jax
import numpy as np

from cfgdp_jax import fileio, tasks
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.mcap_io import read_episode, write_episode
from cfgdp_jax.evaluation import closed_loop
from cfgdp_jax.evaluation.video import write_mp4
from cfgdp_jax.sim.present import PresentRenderer
from cfgdp_jax.sim.scripted import cached_env

_log = logging.getLogger(__name__)

PRESENT_HEIGHT, PRESENT_WIDTH = 360, 640


# ----------------------------------------------------------------------------------------------
# Episode -> states, outcome, overlay text (pure)
# ----------------------------------------------------------------------------------------------


def policy_label(ep: dict) -> str:
    """The policy of a rollout file (meta.source `rollout:<policy>`), else its source."""
    src = str(ep["meta"].get("source", "?"))
    return src.split(":", 1)[1] if src.startswith("rollout:") else src


def outcome_of(ep: dict) -> str:
    """The rollout's outcome (its task's film_outcome: for the screwing task success, repeated
    cycles, premature stop, timeout or failure)."""
    return tasks.of_episode(ep).film_outcome(ep)


def overlay_lines(ep: dict, t: int, label: str | None = None) -> list[str]:
    """The overlay text of frame t of episode `ep` (t past the end: the last frame): the policy,
    then its task's lines (S_t, lambda, the task's state)."""
    T = len(ep["timestep"])
    t = min(int(t), T - 1)
    lam = ep.get("policy", {}) or {}
    lam = f"{float(lam['lambda'][t]):.2f}" if "lambda" in lam else "-"
    return [label or policy_label(ep), *tasks.of_episode(ep).film_overlay(ep, t, lam)]


def scene_states(ep: dict, sim_cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos [T, nq], mocap_pos [T, nmocap, 3], mocap_quat [T, nmocap, 4]) of a recorded episode:
    the exact scene of every frame (its task's scene_states)."""
    return tasks.of_episode(ep).scene_states(ep, sim_cfg)


# ----------------------------------------------------------------------------------------------
# Drawing
# ----------------------------------------------------------------------------------------------


def draw_overlay(frame: np.ndarray, lines: Sequence[str], outcome: str | None = None,
                 colors: dict | None = None) -> np.ndarray:
    """Draw the text box (top left) and, if given, the outcome banner (bottom, in its colour of
    `colors`: a task's outcome_colors, the default task's if None) on `frame` in place."""
    H, W = frame.shape[:2]
    s = max(0.45, H / 640)
    font, lh = cv2.FONT_HERSHEY_SIMPLEX, int(26 * s / 0.56)
    box_w = int(max(cv2.getTextSize(l, font, s, 1)[0][0] for l in lines)) + 16
    box = frame[4:8 + lh * len(lines), 4:4 + box_w]
    box[:] = (box.astype(np.uint16) * 2 // 5).astype(np.uint8)  # darken behind the text
    for i, line in enumerate(lines):
        cv2.putText(frame, line, (10, 4 + lh * (i + 1) - lh // 4), font, s * (1.15 if i == 0 else 1.0),
                    (255, 255, 255), 2 if i == 0 else 1, cv2.LINE_AA)
    if outcome is not None:
        txt = outcome.upper()
        (tw, th), _ = cv2.getTextSize(txt, font, 1.4 * s, 2)
        y0 = H - th - 24
        colors = tasks.get(tasks.DEFAULT).outcome_colors if colors is None else colors
        frame[y0:H - 6, 6:W - 6] = colors.get(outcome, (0, 0, 0))
        cv2.putText(frame, txt, ((W - tw) // 2, H - 15), font, 1.4 * s, (255, 255, 255), 2, cv2.LINE_AA)
    return frame


class EpisodeFilm:
    """Frames of one recorded episode, rendered on demand (frame index past the end: the last
    frame with the outcome banner, rendered once)."""

    def __init__(self, ep: dict, renderer, sim_cfg, *, cameras: Sequence[str] = ("present",),
                 label: str | None = None):
        self.ep, self.r, self.cameras = ep, renderer, tuple(cameras)
        self.label = label or policy_label(ep)
        self.T = len(ep["timestep"])
        self.states = scene_states(ep, sim_cfg)
        self.outcome = outcome_of(ep)
        self.colors = tasks.of_episode(ep).outcome_colors
        self._last: np.ndarray | None = None
        self.rendered = 0

    def frame(self, t: int) -> np.ndarray:
        if t >= self.T - 1 and self._last is not None:
            return self._last
        t = min(int(t), self.T - 1)
        q, mp, mq = (a[t] for a in self.states)
        views = [self.r.render_one(q, mp, mq, c) for c in self.cameras]
        self.rendered += len(views)
        img = np.concatenate(views, axis=1) if len(views) > 1 else views[0]
        draw_overlay(img, overlay_lines(self.ep, t, self.label), self.outcome if t == self.T - 1 else None,
                     self.colors)
        if t == self.T - 1:
            self._last = img
        return img


def caption_tile(lines: Sequence[str], height: int, width: int) -> np.ndarray:
    """A dark tile with centred-left text lines (the film's caption in an empty grid cell)."""
    img = np.full((height, width, 3), 24, np.uint8)
    s = max(0.45, height / 560)
    lh = int(30 * s / 0.56)
    y0 = (height - lh * len(lines)) // 2
    for i, line in enumerate(lines):
        cv2.putText(img, line, (20, y0 + lh * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, s, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def grid(tiles: Sequence[np.ndarray], cols: int, filler: np.ndarray | None = None) -> np.ndarray:
    """Tiles [H, W, 3] (equal sizes) in rows of `cols`; the first missing cell gets `filler`,
    the others stay black."""
    H, W = tiles[0].shape[:2]
    rows = -(-len(tiles) // cols)
    out = np.zeros((rows * H, min(cols, len(tiles)) * W, 3), np.uint8)
    if filler is not None and len(tiles) < rows * cols:
        tiles = list(tiles) + [filler]
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        out[r * H:(r + 1) * H, c * W:(c + 1) * W] = t
    return out


def film_frames(films: Sequence[EpisodeFilm], *, stride: int = 1, cols: int = 3,
                hold: int = 10, caption: Sequence[str] | None = None) -> tuple[int, Iterator[np.ndarray]]:
    """(number of frames, iterator of side-by-side frames): recorded step stride*f of each
    film, the longest to its end, then `hold` frames of the final state."""
    stride = max(1, int(stride))
    T = max(f.T for f in films)
    n = -(-T // stride) + int(hold)
    if (T - 1) % stride:
        n += 1  # the last recorded step is always shown

    filler = None
    if caption and len(films) % cols:
        filler = caption_tile(caption, films[0].r.height, films[0].r.width * len(films[0].cameras))

    def gen():
        for i in range(n):
            t = min(i * stride, T - 1)
            yield grid([f.frame(t) for f in films], cols, filler)

    return n, gen()


# ----------------------------------------------------------------------------------------------
# Writing: MP4 (video.write_mp4: H.264 through PyAV, else OpenCV mp4v), preview WebP, PNG
# ----------------------------------------------------------------------------------------------


def write_preview(path: str | os.PathLike, frames: Sequence[np.ndarray], *, fps: float = 5.0,
                  quality: int = 40) -> Path:
    """Animated WebP (Pillow) of `frames`, looping; atomic."""
    from PIL import Image

    if not frames:
        raise ValueError(f"{path}: no preview frames")
    ims = [Image.fromarray(f) for f in frames]
    with fileio.atomic_path(path, ".webp") as tmp:
        ims[0].save(tmp, format="WEBP", save_all=True, append_images=ims[1:], duration=int(1000 / fps),
                    loop=0, quality=int(quality), method=4)
    return Path(path)


def write_png(path: str | os.PathLike, frame: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the frame as PNG")
    with fileio.atomic_path(path, ".png") as tmp:
        tmp.write_bytes(buf.tobytes())


# ----------------------------------------------------------------------------------------------
# Films of recorded files
# ----------------------------------------------------------------------------------------------


def render_film(path: str | os.PathLike, episodes: Sequence[dict], sim_cfg, *, labels: Sequence[str] | None = None,
                height: int = PRESENT_HEIGHT, width: int = PRESENT_WIDTH, cameras: Sequence[str] = ("present",),
                shadows: bool = False, stride: int = 1, cols: int = 3, fps: float | None = None,
                caption: Sequence[str] | None = None,
                progress: bool = True, preview: tuple | None = None, frame_png: str | os.PathLike | None = None) -> dict:
    """The film of `episodes` side by side (one tile each) -> MP4 `path`. preview: (path,
    width, max_frames) for an animated WebP of at most max_frames evenly spaced frames scaled
    to `width` (same playing time as the film); frame_png: one frame (mid film) as PNG.
    Returns timing and file info."""
    if not episodes:
        raise ValueError(f"{path}: no episodes to film")
    r = PresentRenderer(sim_cfg, height, width, shadows=shadows)
    try:
        films = [EpisodeFilm(ep, r, sim_cfg, cameras=cameras, label=(labels[i] if labels else None))
                 for i, ep in enumerate(episodes)]
        n, frames = film_frames(films, stride=stride, cols=cols, caption=caption)
        every = max(1, -(-n // int(preview[2]))) if preview is not None else 1
        pv: list[np.ndarray] = []
        mid = (max(f.T for f in films) // 2) // max(1, stride)

        def keep(i, f):
            if preview is not None and i % every == 0:
                h = int(round(f.shape[0] * preview[1] / f.shape[1])) // 2 * 2
                pv.append(cv2.resize(f, (int(preview[1]), h), interpolation=cv2.INTER_AREA))
            if frame_png is not None and i == mid:
                write_png(frame_png, f)

        info = write_mp4(path, frames, fps=fps or sim_cfg.control_hz, total=n, progress=progress,
                         desc=Path(path).name, on_frame=keep)
        if preview is not None:
            write_preview(preview[0], pv, fps=(fps or sim_cfg.control_hz) / every)
            info["preview"] = str(preview[0])
    finally:
        r.close()
    rendered = sum(f.rendered for f in films)
    info.update(rendered_views=rendered, render_fps=rendered / max(info["seconds"], 1e-9),
                outcomes={f.label: f.outcome for f in films}, size=[height, width])
    return info


def choose_initial_conditions(outcomes: dict, n: int, primary: Sequence[str] = ("dp", "act", "cfgdp")) -> list[int]:
    """The n seeds where the policies' outcomes differ most: outcomes is label -> {seed:
    outcome} (the same seeds for every label). Ranked by the number of distinct outcomes among
    the `primary` labels, then among all labels, then by seed (a fixed rule, no looking at
    which policy wins)."""
    labels = list(outcomes)
    seeds = sorted(set.intersection(*(set(v) for v in outcomes.values())))
    prim = [l for l in labels if l in primary] or labels

    def key(sd):
        return (-len({outcomes[l][sd] for l in prim}), -len({outcomes[l][sd] for l in labels}), sd)

    return sorted(seeds, key=key)[:int(n)]


def paper_films(runs: dict, out_dir: str | os.PathLike, *, n_select: int = 8, n_films: int = 3,
                stride: int = 2, progress: bool = True, log=_log.info) -> dict:
    """The report's films. runs: label -> LoadedRun (inference overrides applied), first the
    primary DP, ACT, CFG-DP (the three that rank the initial conditions). Rolls every run out
    from the n_select SELECTION initial conditions (recorded as
    out_dir/<label>/selection_<seed>.mcap, re-renderable with `cfgdp video`), picks n_films seeds where the outcomes differ (choose_initial_conditions), and writes
    out_dir/film_seed<seed>.mp4 (side by side, every `stride`-th step), preview.webp (the first
    film) and film_frame.png. Returns {seeds, chosen, outcomes, films, timing}."""
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    seeds = closed_loop.selection_seeds(n_select)
    outcomes: dict = {}
    files: dict = {}
    for label, run in runs.items():
        env = cached_env(run.cfg.sim)
        res = closed_loop.closed_loop(env, closed_loop.policy_controller(run), seeds, record=range(len(seeds)),
                                  key=jax.random.PRNGKey(0), progress=progress, desc=f"selection {label}")
        slug = label.replace(",", "").replace(" ", "-")
        outcomes[label], files[label] = {}, {}
        for ep in closed_loop.rollout_episodes(res, run.cfg.sim, source=f"rollout:{run.policy.name}", split="selection"):
            sd = int(ep["meta"]["seed"])
            f = write_episode(out_dir / slug / f"selection_{sd}.mcap", ep, overwrite=True)
            outcomes[label][sd], files[label][sd] = outcome_of(ep), f
    t_roll = time.perf_counter() - t0
    chosen = choose_initial_conditions(outcomes, n_films, primary=list(runs)[:3])
    sim_cfg = next(iter(runs.values())).cfg.sim
    films, render_s, views = [], 0.0, 0
    for i, sd in enumerate(chosen):
        eps = [read_episode(files[label][sd]) for label in runs]
        info = render_film(out_dir / f"film_seed{sd}.mp4", eps, sim_cfg, labels=list(runs), stride=stride,
                           cols=3, progress=progress,
                           caption=[f"initial condition: seed {sd}", f"(selection set, {n_films} of {len(seeds)})",
                                    f"played at {stride}x real time"],
                           preview=(out_dir / "preview.webp", 640, 60) if i == 0 else None,
                           frame_png=out_dir / "film_frame.png" if i == 0 else None)
        films.append(info)
        render_s += info["seconds"]
        views += info["rendered_views"]
        log(f"film seed {sd}: {info['outcomes']} -> {info['path']} ({info['frames']} frames, {info['codec']})")
    timing = {"selection_rollouts_s": t_roll, "films_s": render_s, "rendered_views": views,
              "views_per_s": views / max(render_s, 1e-9), "total_s": time.perf_counter() - t0}
    return {"seeds": seeds, "chosen": chosen, "outcomes": outcomes, "films": films, "timing": timing,
            "stride": stride}


def find_rollouts(directory: str | os.PathLike) -> list[Path]:
    """The rollout MCAP files of a run directory (its eval/ and eval_*/) or of an eval directory."""
    d = Path(directory)
    if not d.is_dir():
        raise ConfigError(f"{d}: no such directory")
    files = sorted(d.glob("*.mcap"))
    if not files:
        files = sorted(p for sub in sorted(d.glob("eval*")) if sub.is_dir() for p in sub.glob("*.mcap"))
    if not files:
        raise ConfigError(f"{d}: no rollout MCAP files (*.mcap here or in eval*/); run `cfgdp eval` first")
    return files
