"""Temporal ensembling of action chunks (ACT, Zhao et al. 2023) as a pure, jit-able function.

At every control step t the policy predicts a chunk of `horizon` actions for t, t+1, ...
Every chunk predicted at t' <= t that still covers t (t - t' < horizon) holds a prediction
for step t; the executed action is their weighted mean with

    w_i = exp(-k * i),  i = 0 for the OLDEST prediction, 1 for the next, ...;  normalised,

exactly as ACT's `imitate_episodes.py` with k = 0.01 (older predictions weigh slightly more).
With n predictions for a step the weights fall from 1 (oldest) to exp(-k (n - 1)) (newest). The
original's k = 0.01 over its 100-step chunk makes k x chunk = 1, so the weights span 1 .. e^-0.99
across the chunk; `span_k(chunk)` = 1 / chunk is that choice for another chunk length (1/16 =
0.0625 for the 16-step chunk at 10 Hz, where k = 0.01 only falls to exp(-0.15) = 0.86).
Only the last `horizon` chunks can cover t, so the state is a fixed-size ring buffer:

    EnsembleState.chunks  float32 [horizon, horizon, A]  slot s = t' mod horizon
                  .start  int32   [horizon]              step t' at which slot s was predicted
                  .valid  bool    [horizon]              slot filled
                  .t      int32   []                     current step (0 at reset)

All functions act on one environment; `jax.vmap` them over environments (the state is a
pytree of arrays). policies/executor.py runs a loaded policy this way (`ensemble_program`),
over many environments or one robot.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array

DEFAULT_K = 0.01  # the original's (50 Hz, 100-step chunks); act.ensemble_k


def span_k(chunk: int) -> float:
    """The decay k whose weights span a `chunk`-step chunk as the original's span its 100 steps
    (k x chunk = 1, the original's 0.01 x 100): 1 / chunk. Pass it as act.ensemble_k."""
    if chunk < 1:
        raise ValueError(f"span_k: chunk={chunk} must be >= 1")
    return 1.0 / float(chunk)


class EnsembleState(NamedTuple):
    chunks: Array  # float32 [horizon, horizon, A]
    start: Array  # int32 [horizon]
    valid: Array  # bool [horizon]
    t: Array  # int32 []


def init(horizon: int, action_dim: int) -> EnsembleState:
    """Empty buffer at step 0 for one environment (chunk length `horizon`, `action_dim` actions)."""
    if horizon < 1 or action_dim < 1:
        raise ValueError(f"horizon={horizon}, action_dim={action_dim}: must be >= 1")
    return EnsembleState(
        chunks=jnp.zeros((horizon, horizon, action_dim), jnp.float32),
        start=jnp.zeros((horizon,), jnp.int32),
        valid=jnp.zeros((horizon,), bool),
        t=jnp.zeros((), jnp.int32),
    )


def add_chunk(state: EnsembleState, chunk: Array) -> EnsembleState:
    """Record `chunk` [horizon, A], predicted at the current step state.t."""
    h = state.chunks.shape[0]
    slot = state.t % h
    return state._replace(
        chunks=state.chunks.at[slot].set(chunk.astype(state.chunks.dtype)),
        start=state.start.at[slot].set(state.t),
        valid=state.valid.at[slot].set(True),
    )


def ensembled_action(state: EnsembleState, k: float = DEFAULT_K) -> Array:
    """Weighted mean [A] of every recorded prediction for step state.t (zeros if there is none)."""
    h = state.chunks.shape[0]
    age = state.t - state.start  # [h] index into each chunk
    covers = state.valid & (age >= 0) & (age < h)
    preds = state.chunks[jnp.arange(h), jnp.clip(age, 0, h - 1)]  # [h, A]
    # rank i of each covering chunk among the covering ones, oldest first
    older = covers[None, :] & (state.start[None, :] < state.start[:, None])  # [h, h]
    rank = jnp.sum(older, axis=1)
    w = jnp.where(covers, jnp.exp(-k * rank.astype(jnp.float32)), 0.0)
    w = w / jnp.maximum(jnp.sum(w), 1e-30)
    return jnp.sum(w[:, None] * preds, axis=0)


def step(state: EnsembleState, chunk: Array, *, k: float = DEFAULT_K) -> tuple[EnsembleState, Array]:
    """One control step: given the chunk [horizon, A] predicted now, return (next state, the
    action [A]: the weighted mean over all chunks covering this step)."""
    state = add_chunk(state, chunk)
    action = ensembled_action(state, k)
    return state._replace(t=state.t + 1), action

