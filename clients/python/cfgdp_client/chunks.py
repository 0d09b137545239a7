"""A robot's control loop over action chunks, synchronous or asynchronous (docs/serving.md).

    runner = ChunkRunner(client, prefetch=2)     # prefetch=0: synchronous
    while running:                               # at info["control_hz"]
        action = runner.step(obs)                # obs["timestep"] = S_t, one frame per step
        robot.command(action)

Synchronous (prefetch=0): when a chunk is used up, act() with the current frame and wait for
the reply; the robot stands still for the whole round trip every T_a steps. Asynchronous
(prefetch=k > 0), as LeRobot's async inference: when k actions of the current chunk are left,
the next chunk is asked for with the current frame (act_async) and the robot goes on executing;
the reply's action i is for S_t(request) + i, so the actions of the steps that passed in the
meantime are skipped. With the round trip under k control periods, no step waits. Every other
frame is sent with observe (without waiting), so the server's window is always the last T_o
consecutive frames.
"""

from __future__ import annotations

from typing import Optional

import numpy as np


class ChunkRunner:
    """One action per control step from a PolicyClient (module doc). `stalls` counts the steps
    that had to wait for a reply; `requests` the act calls made."""

    def __init__(self, client, prefetch: int = 0):
        if prefetch < 0:
            raise ValueError(f"prefetch={prefetch}: must be >= 0 steps")
        self.client = client
        self.prefetch = int(prefetch)
        self.reset_state()

    def reset_state(self) -> None:
        """Forget the chunks (after client.reset)."""
        self.chunk: Optional[np.ndarray] = None
        self.chunk_t0 = 0
        self.pending = None
        self.stalls = 0
        self.requests = 0
        self.skipped = 0  # actions of replies that came after their step had passed

    def _left(self, t: int) -> int:
        return 0 if self.chunk is None else self.chunk_t0 + len(self.chunk) - t

    def step(self, obs: dict) -> np.ndarray:
        """The joint targets [7] for obs' S_t (obs["timestep"], one more each call)."""
        t = int(obs["timestep"])
        if self.pending is None and self._left(t) <= self.prefetch:
            self.pending = self.client.act_async(obs)
            self.requests += 1
        else:
            self.client.observe_async(obs)
        if self._left(t) <= 0:  # the current chunk is used up: take the pending one
            if not self.pending.done():
                self.stalls += 1
            actions = self.pending.result()
            t0 = int(self.pending.timestep)
            self.pending = None
            if t - t0 >= len(actions):  # a reply later than its whole chunk: ask again, now
                self.skipped += len(actions)
                self.pending = self.client.act_async(obs)
                self.requests += 1
                self.stalls += 1
                actions, t0 = self.pending.result(), t
                self.pending = None
            self.skipped += t - t0
            self.chunk, self.chunk_t0 = actions, t0
        return self.chunk[t - self.chunk_t0]
