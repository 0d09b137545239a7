"""`python -m cfgdp_client ws://HOST:8765 [--token T]`: check a server from the robot's computer:
info, reset, act and act_async on a still frame (the first action may jump: allow_jump), with
the round trips and the versions of this side."""

from __future__ import annotations

import argparse
import sys
import time

import msgpack
import numpy as np
import websockets

from cfgdp_client import ChunkRunner, PolicyClient, __version__, blank_observation, camera_sizes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cfgdp_client", description=__doc__.split("\n")[0])
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8765")
    p.add_argument("--token", default=None, help="default $CFGDP_SERVE_TOKEN")
    p.add_argument("--timeout", type=float, default=5.0)
    p.add_argument("--steps", type=int, default=32, help="control steps of the act_async loop")
    a = p.parse_args(argv)
    print(f"cfgdp_client {__version__}, Python {sys.version.split()[0]}, websockets {websockets.__version__}, "
          f"msgpack {'.'.join(map(str, msgpack.version))}, numpy {np.__version__}")
    with PolicyClient(a.url, token=a.token, timeout=a.timeout) as c:
        info = c.info()
        print(f"{info['protocol']}: {info['policy']} step {info['step']}, T_o={info['obs_horizon']} "
              f"T_a={info['action_horizon']}, cameras "
              f"{', '.join(f'{c} {h}x{w}' for c, (h, w) in camera_sizes(info).items())}, "
              f"{info['qpos_dim']} joints, {info['action_dim']} actions, "
              f"{info['control_hz']:g} Hz ({info.get('control_hz_source')})")
        obs = blank_observation(info)
        c.reset(0, allow_jump=True)
        t = time.perf_counter()
        actions = c.act(obs)
        print(f"act: {actions.shape[0]}x{actions.shape[1]} actions in {(time.perf_counter() - t) * 1e3:.1f} ms, "
              f"{c.last.get('clamped', 0)} values clamped")
        c.reset(0, allow_jump=True)
        runner = ChunkRunner(c, prefetch=min(2, int(info["action_horizon"]) - 1))
        for s in range(a.steps):
            runner.step({**obs, "timestep": s})
        print(f"act_async loop: {a.steps} steps, {runner.requests} act calls, {runner.stalls} waited")
    return 0


if __name__ == "__main__":
    sys.exit(main())
