"""Executing a policy: how its predicted chunks become the actions that run, written once for
the runner of one robot (policies/api.PolicyRunner, behind `cfgdp serve`'s sessions) and for
the closed loop over N simulated environments (evaluation/closed_loop.py).

- The observation window (`window_indices`, `stack_window`): the last T_o frames t - T_o + 1
  .. t; while the episode has fewer than T_o frames its first frame is repeated in front, as
  the training windows pad (data/windows.py).
- The executed slice of a chunk (`executed_slice`): chunk[T_o - 1 : T_o - 1 + T_a]; index
  T_o - 1 is the action of the current (last observed) frame.
- The execution modes (base.Policy.execution), MODES:
    "chunk"              one policy call every T_a control steps, whose executed slice runs open
                         loop until the next call (the diffusion policies; ACT with
                         act.temporal_ensemble=false);
    "temporal_ensemble"  one call every step; the action is the weighted mean of every recorded
                         prediction for this step (ACT, policies/ensembling.py, over
                         chunk[T_o - 1:], the predictions from the current frame on).
  `make_step(run)` is the one dispatch on the mode. Its Step runs B environments at once:

    step = make_step(run)                  # api.batched_step(run): programs shared across runs
    state = step.init(B)
    state, actions, lam = step.act(params, window, state, key, guidance)
        window: raw observation windows (uint8 images [B, T_o, H, W, 3] per camera, qpos
        [B, T_o, J] joint units, timestep [B, T_o]); actions float32 [B, step.exec_steps, A] in
        joint units; lam [B] the guidance factor the sampler used.

The programs are jitted and take the parameters, the normaliser's arrays
(normalizer.device_arrays) and the guidance as arguments, so runs of one architecture can share
them (`share`: policies/api.shared_fn).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax.config import ConfigError
from cfgdp_jax.policies import ensembling
from cfgdp_jax.policies import normalizer as norm_lib

MODES = ("chunk", "temporal_ensemble")


def executed_slice(obs_horizon: int, action_horizon: int) -> slice:
    """The executed actions of a predicted chunk: chunk[T_o - 1 : T_o - 1 + T_a] (index T_o - 1
    is the current frame's action). The one place the project writes it."""
    return slice(int(obs_horizon) - 1, int(obs_horizon) - 1 + int(action_horizon))


def window_indices(t: int, obs_horizon: int) -> list[int]:
    """The frames of the observation window at frame t: t - T_o + 1 .. t, clipped at 0 (the
    episode's first frame repeated in front while it has fewer than T_o)."""
    return [max(0, int(t) - int(obs_horizon) + 1 + j) for j in range(int(obs_horizon))]


def stack_window(frames: Sequence[dict], obs_horizon: int, keys: Sequence[str] | None = None,
                 axis: int = 0) -> dict:
    """The observation window of the last frame of `frames` (dicts of arrays, oldest first,
    frames[0] the episode's first when there are fewer than T_o): {key: the T_o frames' values
    stacked on `axis`} (axis 1 for frames that are batches [N, ...])."""
    if not frames:
        raise ValueError("stack_window: no frames")
    idx = window_indices(len(frames) - 1, obs_horizon)
    keys = list(frames[-1]) if keys is None else list(keys)
    return {k: np.stack([np.asarray(frames[i][k]) for i in idx], axis) for k in keys}


def exec_steps(policy) -> int:
    """The actions one policy call executes: T_a for chunk execution, 1 for temporal ensembling
    (ConfigError naming the policy for a mode of none of MODES)."""
    mode = policy.execution
    if mode == "chunk":
        return int(policy.action_horizon)
    if mode == "temporal_ensemble":
        return 1
    raise ConfigError(f"policy {policy.name!r}: execution mode {mode!r} unknown (choose from {', '.join(MODES)})")


# ----------------------------------------------------------------------------------------------
# The jitted programs: fn(params, norm arrays, *rest), the normaliser's arrays an argument
# ----------------------------------------------------------------------------------------------


def chunk_program(run) -> Callable:
    """jit(fn(params, norm arrays, window, key, guidance) -> (actions [B, T_a, A] joint units,
    lam [B])): one sampled chunk, its executed slice."""
    pol = run.policy
    ex = executed_slice(pol.obs_horizon, pol.action_horizon)
    norm0 = run.normalizer  # its static fields (cameras, image size): equal for every run of the key

    def act(params, arrays, w, key, guidance):
        norm = norm_lib.with_arrays(norm0, arrays)
        chunk, lam = pol.sample(params, norm_lib.normalize_batch(norm, w), key, guidance)
        return norm_lib.unnormalize_action(norm, chunk[:, ex]), lam

    return jax.jit(act)


def ensemble_program(run) -> tuple[Callable[[int], ensembling.EnsembleState], Callable]:
    """(init_fn(B) -> EnsembleState batched over B, jit(step_fn(params, norm arrays, window, ens,
    key, guidance) -> (ens, actions [B, A] joint units, lam [B]))): temporal ensembling, the policy
    queried every step. The buffer holds chunk[T_o - 1:], horizon - T_o + 1 steps from the
    current frame on; the decay is act.ensemble_k."""
    pol = run.policy
    k = float(getattr(getattr(run.cfg, "act", None), "ensemble_k", ensembling.DEFAULT_K))
    t0 = pol.obs_horizon - 1
    horizon, a_dim = pol.horizon - t0, run.spec.action_dim

    def init_fn(batch: int) -> ensembling.EnsembleState:
        one = ensembling.init(horizon, a_dim)
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), one)

    norm0 = run.normalizer

    def step_fn(params, arrays, window: dict, ens, key, guidance):
        norm = norm_lib.with_arrays(norm0, arrays)
        chunks, lam = pol.sample(params, norm_lib.normalize_batch(norm, window), key, guidance)
        ens, a = jax.vmap(lambda s, c: ensembling.step(s, c, k=k))(ens, chunks[:, t0:])
        return ens, norm_lib.unnormalize_action(norm, a), lam

    return init_fn, jax.jit(step_fn)


def bind(program: Callable, run) -> Callable:
    """program(params, norm, *rest) with the run's normaliser bound: fn(params, *rest)."""
    norm = norm_lib.device_arrays(run.normalizer)

    def fn(params, *rest):
        return program(params, norm, *rest)

    fn.program = program  # the shared jitted function (tests count its compiles)
    return fn


def _own(run, name: str, make: Callable[[], Any]) -> Any:
    return make()


def chunk_act(run, share: Callable = _own) -> Callable:
    """fn(params, window, key, guidance) -> (actions [B, T_a, A], lam [B]): chunk_program with
    the run's normaliser bound (share(run, name, make): where the program comes from)."""
    return bind(share(run, "batched_act", lambda: chunk_program(run)), run)


def ensemble_step(run, share: Callable = _own) -> tuple[Callable, Callable]:
    """(init_fn(B), step_fn(params, window, ens, key, guidance)): ensemble_program with the
    run's normaliser bound."""
    init_fn, step_fn = share(run, "ensemble_step", lambda: ensemble_program(run))
    return init_fn, bind(step_fn, run)


class Step(NamedTuple):
    """A policy's execution over B environments (module docstring)."""

    exec_steps: int
    init: Callable[[int], Any]
    act: Callable[..., tuple]


def make_step(run, share: Callable = _own) -> Step:
    """The Step of the run's execution mode (policy.execution): the one dispatch on it."""
    n = exec_steps(run.policy)
    if run.policy.execution == "chunk":
        fn = chunk_act(run, share)

        def act_chunk(params, window, state, key, guidance):
            actions, lam = fn(params, window, key, guidance)
            return state, actions, lam

        return Step(n, lambda batch: None, act_chunk)
    init_fn, step_fn = ensemble_step(run, share)

    def act_ensembled(params, window, ens, key, guidance):
        ens, a, lam = step_fn(params, window, ens, key, guidance)
        return ens, a[:, None, :], lam

    return Step(n, init_fn, act_ensembled)
