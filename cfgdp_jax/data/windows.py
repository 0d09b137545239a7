"""Training windows over concatenated episodes, with the reference Diffusion Policy's padding.

A window is `horizon` consecutive frames of one episode; its first `obs_horizon` frames are the
observation and all `horizon` frames give the action targets (so action index T_o - 1 is the
action at the current frame). Windows may start up to `pad_before = T_o - 1` frames before the
episode start and end up to `pad_after = T_a - 1` frames after its end; the missing frames
repeat the first (before) or last (after) frame of the episode, exactly like the reference's
SequenceSampler. The index table is built once on the host; gathering a batch is pure jnp
indexing over device-resident arrays (no decoding on the training path).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np


def build_window_index(episode_ends: np.ndarray, episode_mask: np.ndarray, *, horizon: int,
                       pad_before: int, pad_after: int) -> np.ndarray:
    """Rows (first_frame, last_frame, window_start) int32 [M, 3] over the episodes with mask True.

    episode_ends: int [E] cumulative ends (exclusive) of the episodes in the concatenated arrays.
    window_start may lie before first_frame (padding) and window_start + horizon - 1 after
    last_frame; `window_frames` clips into [first_frame, last_frame].
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    mask = np.asarray(episode_mask, dtype=bool)
    if ends.shape != mask.shape:
        raise ValueError(f"episode_ends {ends.shape} and episode_mask {mask.shape} differ")
    starts = np.concatenate([[0], ends[:-1]])
    rows = []
    for s, e, m in zip(starts, ends, mask):
        if not m or e <= s:
            continue
        length = int(e - s)
        first_idx, last_idx = -pad_before, length - horizon + pad_after
        if last_idx < first_idx:
            continue
        w = np.arange(first_idx, last_idx + 1, dtype=np.int64) + s
        rows.append(np.stack([np.full_like(w, s), np.full_like(w, e - 1), w], axis=1))
    if not rows:
        return np.zeros((0, 3), np.int32)
    return np.concatenate(rows).astype(np.int32)


def window_frames(rows, horizon: int):
    """rows int [B, 3] -> frame indices int [B, horizon], clipped into each episode."""
    t = rows[:, 2:3] + jnp.arange(horizon, dtype=rows.dtype)[None]
    return jnp.clip(t, rows[:, 0:1], rows[:, 1:2])


def gather_windows(data: Mapping[str, jax.Array], rows, *, obs_horizon: int, horizon: int) -> dict:
    """Gather a raw (un-normalised) batch for window rows [B, 3].

    data: one [N, H, W, 3] array per camera (any dtype; every 4-D array of `data` is a camera),
    qpos [N, J], action [N, A], timestep [N] (other arrays, e.g. index tables, are ignored).
    Returns each camera [B, T_o, H, W, 3], qpos [B, T_o, J], timestep float32 [B, T_o] (raw S_t),
    action [B, horizon, A], action_is_pad bool [B, horizon] (True for frames after the episode's
    end, which repeat its last action; Diffusion Policy ignores it, ACT masks its L1 with it).
    """
    idx = window_frames(rows, horizon)
    obs_idx = idx[:, :obs_horizon]
    after_end = rows[:, 2:3] + jnp.arange(horizon, dtype=rows.dtype)[None] > rows[:, 1:2]
    return {
        "action_is_pad": after_end,
        **{k: v[obs_idx] for k, v in data.items() if k not in ("qpos", "action", "timestep") and v.ndim == 4},
        "qpos": data["qpos"][obs_idx],
        "timestep": data["timestep"][obs_idx].astype(jnp.float32),
        "action": data["action"][idx],
    }


def sample_rows(index, key: jax.Array, batch_size: int):
    """Uniformly drawn (with replacement) window rows [batch_size, 3]; a pure function of key."""
    i = jax.random.randint(key, (batch_size,), 0, index.shape[0])
    return index[i]
