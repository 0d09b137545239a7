"""Temporal ensembling of action chunks (ACT, Zhao et al. 2023) as a pure, jit-able function.

At every control step t the policy predicts a chunk of `horizon` actions for t, t+1, ...
Every chunk predicted at t' <= t that still covers t (t - t' < horizon) holds a prediction
for step t; the executed action is their weighted mean with

    w_i = exp(-k * i),  i = 0 for the OLDEST prediction, 1 for the next, ...;  normalised,

exactly as ACT's `imitate_episodes.py` with k = 0.01 (older predictions weigh slightly more).
Only the last `horizon` chunks can cover t, so the state is a fixed-size ring buffer:

    EnsembleState.chunks  float32 [horizon, horizon, A]  slot s = t' mod horizon
                  .start  int32   [horizon]              step t' at which slot s was predicted
                  .valid  bool    [horizon]              slot filled
                  .t      int32   []                     current step (0 at reset)

All functions act on one environment; `jax.vmap` them over environments (the state is a
pytree of arrays). With `enabled=False` the same state runs plain chunk execution: a new
chunk is adopted every `exec_horizon` steps and its actions are played open loop
(`needs_query` tells the caller when a policy call is needed at all).

Importing this module registers the "temporal_ensemble" executor with policies/api.py
(`TemporalEnsembleExecutor`; `make_batched_ensemble_step` for many environments at once).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

DEFAULT_K = 0.01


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


def weights(n: int, k: float = DEFAULT_K) -> np.ndarray:
    """The normalised weights of `n` predictions, index 0 the oldest (numpy float64 [n])."""
    w = np.exp(-k * np.arange(n, dtype=np.float64))
    return w / w.sum()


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


def needs_query(state: EnsembleState, enabled: bool = True, exec_horizon: int = 1) -> Array:
    """Whether the policy must be called at step state.t: every step when ensembling, else at
    the start and every `exec_horizon` steps. Bool []."""
    if enabled:
        return jnp.ones((), bool)
    return (state.t % exec_horizon == 0) | ~jnp.any(state.valid)


def step(
    state: EnsembleState,
    chunk: Array,
    *,
    enabled: bool = True,
    k: float = DEFAULT_K,
    exec_horizon: int = 8,
) -> tuple[EnsembleState, Array]:
    """One control step: given the chunk [horizon, A] predicted now, return (next state, action [A]).

    enabled=True: temporal ensembling over all chunks covering this step (query every step).
    enabled=False: plain chunk execution; `chunk` is adopted only when `needs_query` is true
    (it is ignored otherwise, so the caller may pass anything of the right shape), and the
    action is the adopted chunk's entry for this step. `exec_horizon` must be <= horizon.
    """
    h = state.chunks.shape[0]
    if enabled:
        state = add_chunk(state, chunk)
        action = ensembled_action(state, k)
    else:
        if not 1 <= exec_horizon <= h:
            raise ValueError(f"exec_horizon={exec_horizon}: must be in [1, {h}]")
        q = needs_query(state, False, exec_horizon)
        # keep exactly one chunk: the newest adopted one
        cleared = state._replace(valid=jnp.zeros_like(state.valid))
        state = jax.tree_util.tree_map(
            lambda a, b: jnp.where(q, a, b), add_chunk(cleared, chunk), state)
        action = ensembled_action(state, k)  # a single covering chunk: its entry for step t
    return state._replace(t=state.t + 1), action


# ----------------------------------------------------------------------------------------------
# Runners (policies/api.py): the "temporal_ensemble" execution mode
# ----------------------------------------------------------------------------------------------


def make_batched_ensemble_step(run: Any) -> tuple[Callable[[int], EnsembleState], Callable]:
    """For a loaded run (api.LoadedRun) of a policy with execution "temporal_ensemble":

    init_fn(B) -> EnsembleState batched over B environments (leading axis B);
    step_fn(params, obs_window_batch, ens, key) -> (ens, actions [B, 7] in joint units), jitted.
    obs_window_batch is raw, as api.make_batched_act takes it (uint8 images [B, T_o, H, W, 3],
    qpos [B, T_o, 7] joint units, timestep [B, T_o]). The policy is queried every step.
    """
    from cfgdp_jax.policies import api
    from cfgdp_jax.policies import normalizer as nz

    pol = run.policy
    k = float(getattr(getattr(run.cfg, "act", None), "ensemble_k", DEFAULT_K))
    horizon, a_dim = pol.horizon, run.spec.action_dim

    def init_fn(batch: int) -> EnsembleState:
        one = init(horizon, a_dim)
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), one)

    def step_fn(params, window: dict, ens: EnsembleState, key: Array):
        chunks = pol.sample(params, api._normalize_obs(run, window), key)  # [B, K, A] normalised
        ens, a = jax.vmap(lambda s, c: step(s, c, enabled=True, k=k))(ens, chunks)
        return ens, nz.unnormalize_action(run.normalizer, a)

    return init_fn, jax.jit(step_fn)


class TemporalEnsembleExecutor:
    """api executor for ONE robot: act(window) queries the policy and returns [1, 7] actions
    (joint units), the temporally ensembled action for this step; reset() empties the buffer."""

    def __init__(self, run: Any, key: Array):
        self.run = run
        from cfgdp_jax.policies import api

        self._init, self._step = api.shared_fn(run, "ensemble_step", lambda: make_batched_ensemble_step(run))
        self._key = key
        self.last_lambda = None
        self.reset()

    def reset(self) -> None:
        self._ens = self._init(1)
        self._calls = 0

    def act(self, window: dict) -> np.ndarray:
        k = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        batch = {n: np.asarray(v)[None] for n, v in window.items()}
        self._ens, a = self._step(self.run.params, batch, self._ens, k)
        return np.asarray(a)  # [1, 7]


def _register_executor() -> None:
    from cfgdp_jax.policies import api

    api.register_executor("temporal_ensemble", TemporalEnsembleExecutor)


_register_executor()
