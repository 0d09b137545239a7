"""`cfgdp serve`: a trained run behind a websocket server speaking msgpack (docs/serving.md).

    cfgdp serve --run runs/cfgdp-cpu-seed0 [--host 127.0.0.1] [--port 8765] [--token T] [key=value ...]

One connection = one episode session (session.Session: its own observation history, sampling
key and S_t). Requests: info, reset, observe, act; every request gets one reply, an error reply
when it is bad (the session and the server go on). The policy is compiled (warm-up) before the
port opens; policy calls run on one worker thread, so the event loop keeps serving the other
connections (and their pings) while one samples. A connection that sends nothing for
serve.idle_timeout_s is closed (code 1000, reason "idle for N s"). One log line per connection.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import itertools
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed, ConnectionClosedOK

from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.policies import executor
from cfgdp_jax.policies.api import load_run
from cfgdp_jax.policies.base import spec_cameras
from cfgdp_jax.serving import protocol
from cfgdp_jax.serving.session import JumpRefused, Session, run_info

MAX_SEED = 2**31 - 1


_log = logging.getLogger(__name__)


def _quiet_logger() -> logging.Logger:
    lg = logging.getLogger("cfgdp_jax.serving.websockets")
    lg.setLevel(logging.WARNING)  # the server writes its own one line per connection
    return lg


def warm_up(run) -> float:
    """Compile the policy with a dummy observation; returns the seconds."""
    t = time.perf_counter()
    obs = {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in spec_cameras(run.spec)}
    obs.update(qpos=np.zeros(run.spec.qpos_dim, np.float32), timestep=0)
    s = Session(run)
    s.reset(0, allow_jump=True)
    for _ in range(2):
        s.act(obs)
    return time.perf_counter() - t


class PolicyServer:
    """The request handling of `cfgdp serve` for one LoadedRun (asyncio; see module doc)."""

    def __init__(self, run, *, token: str | None = None, max_message_bytes: int = protocol.DEFAULT_MAX_MESSAGE_BYTES,
                 log: Callable[[str], None] = _log.info):
        self.run = run
        self.idle_timeout_s = float(run.cfg.serve.idle_timeout_s) or None
        self.token = token or None
        self.max_message_bytes = int(max_message_bytes)
        self.log = log
        self.info = run_info(run, protocol.PROTOCOL)
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfgdp-policy")
        self._ids = itertools.count(1)
        self.connections = 0

    # -- connection admission -------------------------------------------------------------------

    def process_request(self, connection, request):
        """Refuse the websocket upgrade (HTTP 401) without the shared token, when one is set."""
        if self.token is None:
            return None
        got = request.headers.get("Authorization", "")
        if hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
            return None
        peer = _peer(connection)
        self.log(f"serve: {peer}: refused (missing or wrong token)")
        return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")

    # -- one connection ---------------------------------------------------------------------------

    async def handler(self, ws) -> None:
        sid = next(self._ids)
        self.connections += 1
        peer, t0 = _peer(ws), time.perf_counter()
        counts = {"messages": 0, "act": 0, "errors": 0}
        loop = asyncio.get_running_loop()
        session = await loop.run_in_executor(self.pool, Session, self.run)
        end = "closed"
        try:
            while True:
                try:
                    data = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
                except asyncio.TimeoutError:
                    await ws.close(1000, f"idle for {self.idle_timeout_s:g} s")
                    end = f"closed: idle for {self.idle_timeout_s:g} s"
                    break
                counts["messages"] += 1
                reply = await self._reply(loop, session, data, counts)
                await ws.send(protocol.pack(reply))
        except ConnectionClosed as e:
            end = (f"closed ({_close_text(ws)})" if isinstance(e, ConnectionClosedOK)
                   else f"connection lost ({_close_text(e)})")
        except Exception as e:  # never takes the server down
            end = f"internal error {type(e).__name__}: {e}"
        finally:
            self.connections -= 1
            self.log(f"serve: {peer} session {sid}: {counts['messages']} messages ({counts['act']} act, "
                     f"{counts['errors']} errors) in {time.perf_counter() - t0:.1f} s, {end}")

    async def _reply(self, loop, session: Session, data, counts: dict) -> dict:
        t = time.perf_counter()
        rid = None
        try:
            msg = protocol.unpack(data, max_bytes=self.max_message_bytes)
            rid = msg.get("id")
            if rid is not None and not isinstance(rid, (int, str)):
                rid = None
                raise protocol.ProtocolError("id: must be an integer or a string")
            kind = msg.get("type")
            if kind not in protocol.REQUESTS:
                raise protocol.ProtocolError(f"type: {kind!r} is not one of {', '.join(protocol.REQUESTS)}")
            if kind == "info":
                reply = {"type": "info", **self.info}
            elif kind == "reset":
                seed, allow_jump = msg.get("seed", 0), msg.get("allow_jump", False)
                if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
                    raise protocol.ProtocolError(f"seed: expected an integer in [0, {MAX_SEED}], got {seed!r}")
                if not isinstance(allow_jump, bool):
                    raise protocol.ProtocolError(f"allow_jump: expected true or false, got {allow_jump!r}")
                await loop.run_in_executor(self.pool, session.reset, seed, allow_jump)
                reply = {"type": "reset", "seed": seed, "allow_jump": allow_jump}
            elif kind == "observe":
                await loop.run_in_executor(self.pool, session.observe, msg.get("obs"))
                reply = {"type": "observe"}
            else:
                if "obs" not in msg:
                    raise protocol.ProtocolError("obs: missing (the observation map)")
                actions = await loop.run_in_executor(self.pool, session.act, msg["obs"])
                counts["act"] += 1
                reply = {"type": "act", "actions": actions, **session.last}
        except JumpRefused as e:
            counts["errors"] += 1
            reply = {"type": "error", "error": "first_action_jump", "message": str(e)}
        except (protocol.ProtocolError, ConfigError) as e:
            counts["errors"] += 1
            reply = {"type": "error", "error": "bad_request", "message": str(e)}
        except Exception as e:  # a failing policy call: reported, the session goes on
            counts["errors"] += 1
            reply = {"type": "error", "error": "internal", "message": f"{type(e).__name__}: {e}"}
        reply["latency_ms"] = (time.perf_counter() - t) * 1e3
        if rid is not None:
            reply["id"] = rid
        return reply

    # -- serving ------------------------------------------------------------------------------------

    def serve(self, host: str, port: int):
        """The websockets server context (await it; `.sockets` has the bound addresses)."""
        return serve(self.handler, host, port, process_request=self.process_request,
                     max_size=self.max_message_bytes, compression=None, logger=_quiet_logger())


def _peer(conn) -> str:
    try:
        a = conn.remote_address
        return f"{a[0]}:{a[1]}"
    except Exception:
        return "?"


def _close_text(x) -> str:
    """The close code and reason of a ConnectionClosed or a closed connection."""
    c = getattr(x, "rcvd", None) or getattr(x, "sent", None)
    code = c.code if c is not None else getattr(x, "close_code", None)
    reason = c.reason if c is not None else getattr(x, "close_reason", "")
    return "no close frame" if code is None else f"code {code}{' ' + reason if reason else ''}"


class BackgroundServer:
    """A PolicyServer on its own event loop thread (tests, examples):

        with BackgroundServer(run, port=0) as srv:
            client = PolicyClient(srv.url)
    """

    def __init__(self, run, host: str = "127.0.0.1", port: int = 0, **kwargs):
        self.server = PolicyServer(run, **kwargs)
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Future | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, args=(host, port), daemon=True)
        self._thread.start()
        self._ready.wait(60)
        if self._error is not None:
            raise self._error
        self.url = f"ws://{host}:{self.port}"

    def _main(self, host, port):
        asyncio.set_event_loop(self._loop)

        async def go():
            self._stop = self._loop.create_future()
            try:
                async with self.server.serve(host, port) as srv:
                    self.port = srv.sockets[0].getsockname()[1]
                    self._ready.set()
                    await self._stop
            except BaseException as e:
                self._error = e
                self._ready.set()

        self._loop.run_until_complete(go())

    def stop(self) -> None:
        if self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(30)
        self.server.pool.shutdown(wait=False)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def serve_run(run_dir, *, host: str = "127.0.0.1", port: int = protocol.DEFAULT_PORT, token: str | None = None,
              max_message_bytes: int = protocol.DEFAULT_MAX_MESSAGE_BYTES, overrides=()) -> int:
    """`cfgdp serve`: load the run, warm it up and serve it on host:port until interrupted.
    token None: $CFGDP_TOKEN (protocol.TOKEN_ENV) if set, else none."""
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port={port}: must be in [0, 65535]")
    if max_message_bytes < 1024:
        raise ConfigError(f"--max-message-bytes={max_message_bytes}: must be >= 1024")
    token = token if token is not None else os.environ.get(protocol.TOKEN_ENV) or None
    run_ = load_run(run_dir, overrides=overrides)
    if host not in ("127.0.0.1", "localhost", "::1") and token is None:
        _log.warning(f"serve: listening on {host} without a token: anyone who reaches "
                     f"the port can drive the policy (--token or ${protocol.TOKEN_ENV})")
    secs = warm_up(run_)
    srv = PolicyServer(run_, token=token, max_message_bytes=max_message_bytes)

    async def main():
        async with srv.serve(host, port) as s:
            bound = s.sockets[0].getsockname()[1]
            _log.info(f"serve: {run_.policy.name} ({run_dir}, step {run_.step}) on ws://{host}:{bound}; "
                      f"T_o={srv.info['obs_horizon']}, T_a={executor.exec_steps(run_.policy)}, "
                      f"cameras {', '.join(f'{c} {v[0]}x{v[1]}' for c, v in ((c, i['size']) for c, i in srv.info['cameras_info'].items()))}, "
                      f"{srv.info['qpos_dim']} joints, {srv.info['action_dim']} actions, "
                      f"{srv.info['control_hz']:g} Hz ({srv.info['control_hz_source']}); safety "
                      f"{', '.join(f'{k}={v:g}' for k, v in config_lib.to_dict(run_.cfg.serve).items())}; "
                      f"warm-up {secs:.1f} s; token "
                      f"{'required' if token else 'off'}")
            await s.serve_forever()

    asyncio.run(main())
    return 0
