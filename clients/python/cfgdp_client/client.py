"""PolicyClient: one websocket connection to `cfgdp serve` = one episode session on the server.

The connection lives on a private asyncio event loop in a daemon thread, so the same code runs
with every websockets release from 10 to 17 (the asyncio client of websockets >= 13, the
legacy one of 10-12) and a request can be left in flight while the robot keeps moving
(act_async). Requests of one client are sent one at a time, in the order they were made; each
carries an `id`, and a reply to an earlier request that timed out is dropped, not mistaken for
the next one's.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import itertools
import os
import threading
import warnings
from typing import Any, Dict, Optional

import numpy as np

from cfgdp_client.protocol import DEFAULT_MAX_MESSAGE_BYTES, PROTOCOL, TOKEN_ENV, ProtocolError, pack, unpack
from cfgdp_client.features import check_observation

try:  # websockets >= 13
    from websockets.asyncio.client import connect as _ws_connect

    _HEADERS_KW = "additional_headers"
except ImportError:  # websockets 10-12: the asyncio client now called legacy
    from websockets.client import connect as _ws_connect  # type: ignore[no-redef]

    _HEADERS_KW = "extra_headers"

from websockets.exceptions import InvalidHandshake


class ServerError(RuntimeError):
    """An error reply of the server: `code` (bad_request, first_action_jump, internal) and its
    message. The connection stays usable."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class HandshakeError(ConnectionError):
    """The server refused the websocket upgrade: `status_code` (401: missing or wrong token)."""

    def __init__(self, url: str, status_code: Optional[int], detail: str):
        super().__init__(f"{url}: connection refused by the server"
                         + (f" (HTTP {status_code})" if status_code else "") + f": {detail}")
        self.status_code = status_code


def _status_code(e: BaseException) -> Optional[int]:
    resp = getattr(e, "response", None)  # websockets >= 13: InvalidStatus.response
    code = getattr(resp, "status_code", None) if resp is not None else getattr(e, "status_code", None)
    return int(code) if code is not None else None


class PendingAct:
    """The reply of an act_async call to come: done(), result(timeout=None) -> float32 [n, 7]
    (raises what act would: ServerError, TimeoutError, the websockets ConnectionClosed)."""

    def __init__(self, client: "PolicyClient", future: "concurrent.futures.Future", timestep: Any):
        self._client = client
        self._future = future
        self.timestep = timestep  # the S_t of the observation it was asked with
        self.reply: Optional[dict] = None

    def done(self) -> bool:
        return self._future.done()

    def result(self, timeout: Optional[float] = None) -> np.ndarray:
        try:
            reply = self._future.result(timeout)
        except concurrent.futures.TimeoutError:  # the builtin TimeoutError from Python 3.11 on
            if self._future.done():
                raise  # the request's own timeout (PolicyClient.timeout)
            raise TimeoutError(f"act: no reply after waiting {timeout} s") from None
        actions = np.array(reply["actions"], np.float32)
        self.reply = {k: v for k, v in reply.items() if k != "actions"}
        self._client.last = self.reply
        return actions


class PolicyClient:
    """A client of `cfgdp serve` (docs/serving.md):

        with PolicyClient("ws://127.0.0.1:8765", token=None, timeout=5.0) as policy:
            info = policy.info()               # joint names, image size, T_o, T_a, control_hz, limits
            policy.reset(seed=0)               # a new episode
            actions = policy.act(obs)          # float32 [T_a, 7] joint targets
            pending = policy.act_async(obs)    # ... pending.result() later

    token: sent as `Authorization: Bearer <token>` (default $CFGDP_SERVE_TOKEN). timeout: seconds
    to wait for each reply (and for the connection to open); past it the call raises
    TimeoutError, and the robot should hold its position. An error reply raises ServerError.
    """

    def __init__(self, url: str = "ws://127.0.0.1:8765", token: Optional[str] = None, timeout: float = 5.0,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, open_timeout: Optional[float] = None):
        if not timeout > 0:
            raise ValueError(f"timeout={timeout!r}: must be a positive number of seconds")
        token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        self.url = url
        self.timeout = float(timeout)
        self.max_message_bytes = int(max_message_bytes)
        self.last: dict = {}  # the last act reply without its actions (timestep, lambda, clamped, ...)
        self._info: Optional[dict] = None
        self._ids = itertools.count(1)
        self._closed = False
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="cfgdp-client", daemon=True)
        self._thread.start()
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            self._ws, self._lock = self._call(self._open(headers, open_timeout or self.timeout))
        except BaseException:
            self._stop_loop()
            raise

    # -- the event loop ---------------------------------------------------------------------------

    def _submit(self, coro) -> "concurrent.futures.Future":
        if self._closed:
            coro.close()
            raise ConnectionError(f"{self.url}: the client is closed")
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    def _call(self, coro):
        return self._submit(coro).result()

    async def _open(self, headers, open_timeout: float):
        kw: Dict[str, Any] = {"max_size": self.max_message_bytes, "compression": None,
                              "open_timeout": open_timeout}
        if headers:
            kw[_HEADERS_KW] = headers
        try:
            ws = await _ws_connect(self.url, **kw)
        except asyncio.TimeoutError:  # websockets 10-12 (TimeoutError itself only from 3.11 on)
            raise TimeoutError(f"{self.url}: no connection within {open_timeout} s") from None
        except InvalidHandshake as e:
            code = _status_code(e)
            if code is None:
                raise
            raise HandshakeError(self.url, code, "missing or wrong token" if code == 401 else str(e)) from None
        return ws, asyncio.Lock()

    async def _request(self, msg: dict) -> dict:
        async with self._lock:
            rid = next(self._ids)
            msg = dict(msg, id=rid)
            await self._ws.send(pack(msg))
            loop = asyncio.get_running_loop()
            deadline = loop.time() + self.timeout
            while True:
                left = deadline - loop.time()
                try:
                    if left <= 0:
                        raise asyncio.TimeoutError
                    data = await asyncio.wait_for(self._ws.recv(), left)
                except asyncio.TimeoutError:
                    raise TimeoutError(f"{self.url}: no reply to {msg['type']} within {self.timeout:g} s "
                                       f"(hold the robot's position)") from None
                reply = unpack(data, max_bytes=self.max_message_bytes)
                if reply.get("id") == rid:
                    break  # replies without it or with an older id: a timed-out request's, dropped
        if reply.get("type") == "error":
            raise ServerError(str(reply.get("error")), str(reply.get("message")))
        return reply

    # -- requests ---------------------------------------------------------------------------------

    def request(self, msg: dict) -> dict:
        """Send one message, return its reply; ServerError for an error reply, TimeoutError when
        none comes within `timeout` seconds."""
        return self._call(self._request(msg))

    def info(self) -> dict:
        """The served run: policy, features (joints, actions, cameras with their image sizes, fps:
        cfgdp_client.robot_features), joint_names, cameras, image_height/width, image_preprocessing,
        obs_horizon (T_o), action_horizon (T_a), control_hz (the training data's rate),
        joint_limits, safety, config, ... (cached after the first call)."""
        if self._info is None:
            info = self.request({"type": "info"})
            if info.get("protocol") != PROTOCOL:
                warnings.warn(f"{self.url}: the server speaks {info.get('protocol')!r}, this client "
                              f"{PROTOCOL!r}; update the older side", RuntimeWarning, stacklevel=2)
            self._info = info
        return self._info

    def reset(self, seed: int = 0, allow_jump: bool = False) -> None:
        """Start a new episode: empty history, sampling key PRNGKey(seed). The server refuses an
        episode's first action that jumps far from the robot's qpos (ServerError code
        first_action_jump) unless allow_jump is True."""
        self.request({"type": "reset", "seed": int(seed), "allow_jump": bool(allow_jump)})

    def _checked(self, obs: dict) -> dict:
        """obs as sent; checked against the served run's features (cameras, image sizes, qpos
        length: ValueError naming the field) once info() has been asked for."""
        o = _obs(obs)
        if self._info is not None and "features" in self._info:
            check_observation(self._info, o)
        return o

    def observe(self, obs: dict) -> None:
        """Add a frame to the session's history without asking for actions."""
        self.request({"type": "observe", "obs": self._checked(obs)})

    def observe_async(self, obs: dict) -> "concurrent.futures.Future":
        """observe() without waiting for the reply (a future of it; requests keep their order)."""
        return self._submit(self._request({"type": "observe", "obs": self._checked(obs)}))

    def act(self, obs: dict) -> np.ndarray:
        """The actions to execute from obs' S_t on: float32 [n, A] joint targets (n = T_a for
        diffusion policies, A = info()["action_dim"]), clamped by the server to its joint
        limits and rate."""
        return self.act_async(obs).result()

    def act_async(self, obs: dict) -> PendingAct:
        """Ask for actions now, take them later (PendingAct.result()): the next chunk is sampled
        while the robot still executes the current one (docs/serving.md, "Asynchronous")."""
        o = self._checked(obs)
        return PendingAct(self, self._submit(self._request({"type": "act", "obs": o})), o.get("timestep"))

    # -- closing ----------------------------------------------------------------------------------

    def close(self) -> None:
        if self._closed:
            return
        try:
            self._call(self._ws.close())
        except Exception:  # noqa: BLE001 - a connection already lost closes quietly
            pass
        finally:
            self._stop_loop()

    def _stop_loop(self) -> None:
        self._closed = True
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        if not self._thread.is_alive():
            self._loop.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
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


__all__ = ["PolicyClient", "PendingAct", "ServerError", "HandshakeError", "ProtocolError"]
