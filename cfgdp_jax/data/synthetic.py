"""Synthetic episodes of the data/episode.py contract, for tests, benchmarks and experiments.

    eps = synthetic_episodes(n, length, h, w)          # episode 0 is the validation split

Joint states are smooth sinusoids (a different phase per episode), each action is the next
frame's joint state (so a chunk is predictable from the state), and the task fields are zeros.
Images: pattern "random" (uniform noise: costs the same as real frames, what the training
benchmark needs) or "square" (a bright square whose position follows the first two joints:
a policy can learn the joint state from the pixels). experiments/act_train_synthetic.py keeps
its own generator: the ACT results of docs/act.md were measured on exactly those episodes.
"""

from __future__ import annotations

import numpy as np

PATTERNS = ("random", "square")


def synthetic_episode(length: int, h: int, w: int, *, seed: int = 0, split: str = "train",
                      pattern: str = "random", rng: np.random.Generator | None = None) -> dict:
    """One episode of `length` frames with h x w images (module docstring)."""
    if pattern not in PATTERNS:
        raise ValueError(f"synthetic_episode: pattern={pattern!r} must be one of {PATTERNS}")
    rng = np.random.default_rng(seed) if rng is None else rng
    t = np.arange(length)
    q = np.stack([0.5 * np.sin(2 * np.pi * t / 40 + j + seed) for j in range(7)], 1).astype(np.float32)
    if pattern == "random":
        head = rng.integers(0, 255, (length, h, w, 3), dtype=np.uint8)
        wrist = rng.integers(0, 255, (length, h, w, 3), dtype=np.uint8)
    else:
        head = np.full((length, h, w, 3), 40, np.uint8)
        wrist = np.full((length, h, w, 3), 90, np.uint8)
        side = max(2, min(h, w) // 8)
        ys = ((q[:, 0] / 0.5 + 1) / 2 * (h - side)).astype(int)
        xs = ((q[:, 1] / 0.5 + 1) / 2 * (w - side)).astype(int)
        for k in range(length):
            head[k, ys[k]:ys[k] + side, xs[k]:xs[k] + side] = (250, 200, 60)
            wrist[k, xs[k] * h // w:xs[k] * h // w + side, ys[k] * w // h:ys[k] * w // h + side] = (30, 220, 250)
    z = np.zeros(length)
    return {"head": head, "wrist": wrist, "qpos": q, "qvel": np.zeros_like(q), "action": np.roll(q, -1, 0),
            "timestep": t.astype(np.int32), "cycles": z.astype(np.int32),
            "bolt_angle": z.astype(np.float32), "grasped": z.astype(bool),
            "in_end_zone": z.astype(bool), "phase": z.astype(np.int32),
            "meta": {"seed": int(seed), "workpiece_pose": {"x": 0.0, "y": 0.0, "yaw": 0.0},
                     "required_cycles": 2, "length": int(length), "success": True,
                     "split": split, "source": "synthetic"}}


def synthetic_episodes(n: int, length: int, h: int, w: int, seed: int = 0,
                       pattern: str = "random") -> list[dict]:
    """n episodes (episode i: phase i, split "val" for i = 0 else "train"), one generator of
    seed `seed` drawing every episode's pixels in turn."""
    rng = np.random.default_rng(seed)
    return [synthetic_episode(length, h, w, seed=i, split="val" if i == 0 else "train",
                              pattern=pattern, rng=rng) for i in range(n)]
