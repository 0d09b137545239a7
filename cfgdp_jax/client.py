"""A robot-side client of `cfgdp serve`: numpy + websockets + msgpack, no JAX, no MuJoCo.

    from cfgdp_jax.client import PolicyClient

    with PolicyClient("ws://127.0.0.1:8765") as policy:      # token: token= or $CFGDP_SERVE_TOKEN
        info = policy.info()                                  # joint names, image size, T_o, T_a, Hz
        policy.reset(seed=0)                                  # a new episode
        while running:
            actions = policy.act({"head": head_rgb, "wrist": wrist_rgb,   # uint8 [H, W, 3]
                                  "qpos": joints, "timestep": t})           # 7 floats, S_t
            for a in actions:                                 # [T_a, 7] joint targets
                robot.command(a); t += 1; wait 1 / info["control_hz"]
                # the frames of the last T_o - 1 steps: policy.observe(obs) (see docs/serving.md)

Every call is one request and one reply; an error reply raises ServerError (the connection
stays usable), a closed connection raises the websockets exception.
"""

from __future__ import annotations

import os

import numpy as np
from websockets.sync.client import connect

from cfgdp_jax.serving.protocol import DEFAULT_MAX_MESSAGE_BYTES, TOKEN_ENV, pack, unpack


class ServerError(RuntimeError):
    """An error reply of the server: `code` (bad_request, internal) and its message."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


class PolicyClient:
    """One connection = one episode session on the server (its own history and S_t)."""

    def __init__(self, url: str = "ws://127.0.0.1:8765", *, token: str | None = None, timeout: float = 60.0,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.timeout = float(timeout)
        self.max_message_bytes = int(max_message_bytes)
        self._ws = connect(url, additional_headers=headers, compression=None, open_timeout=timeout,
                           max_size=max_message_bytes, legacy=True)
        self.last: dict = {}  # the last act reply without its actions (timestep, lambda, latency_ms, ...)
        self._info: dict | None = None

    def request(self, msg: dict) -> dict:
        """Send one message, return its reply; ServerError for an error reply."""
        self._ws.send(pack(msg))
        reply = unpack(self._ws.recv(timeout=self.timeout), max_bytes=self.max_message_bytes)
        if reply.get("type") == "error":
            raise ServerError(str(reply.get("error")), str(reply.get("message")))
        return reply

    def info(self) -> dict:
        """The served run: policy, joint_names, cameras, image_height/width, obs_horizon (T_o),
        action_horizon (T_a), control_hz, config, ..."""
        if self._info is None:
            self._info = self.request({"type": "info"})
        return self._info

    def reset(self, seed: int = 0) -> None:
        """Start a new episode: empty history, sampling key PRNGKey(seed)."""
        self.request({"type": "reset", "seed": int(seed)})

    def observe(self, obs: dict) -> None:
        """Add a frame to the session's history without asking for actions."""
        self.request({"type": "observe", "obs": _obs(obs)})

    def act(self, obs: dict) -> np.ndarray:
        """The actions to execute now, float32 [n, 7] joint targets (n = T_a for diffusion policies)."""
        reply = self.request({"type": "act", "obs": _obs(obs)})
        actions = np.array(reply.pop("actions"), np.float32)
        self.last = reply
        return actions

    def close(self) -> None:
        self._ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _obs(obs: dict) -> dict:
    """Arrays as they are (the server checks dtypes: images must be uint8); numbers as numbers."""
    out = {}
    for k, v in obs.items():
        if isinstance(v, (list, tuple)):
            v = np.asarray(v)
        if isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out
