"""Progress bars for the long jobs (training, demos, closed loops): tqdm, with a rate and an
ETA that leave out the bar's first update.

The first update of a jitted loop carries its compilation (tens of seconds on a 2-core CPU
before the first step, episode batch or chunk of control steps finishes), so tqdm's rate,
averaged from the start, reads it as slow work and its ETA overshoots: "3:36:50" left for 200
demos that take 105 s. `Progress` restarts the rate's clock after the first update; the
elapsed time stays the wall time since the bar opened, and `warmup_s` keeps the first update's
time (compilation included).
"""

from __future__ import annotations

from tqdm import tqdm
from tqdm.std import EMA


class Progress(tqdm):
    """tqdm whose steps/s and ETA count only the updates after the first one."""

    def __init__(self, *args, **kwargs):
        self.warmup_s: float | None = None
        self._rate_from: tuple[float, float] | None = None  # (n, time) after the first update
        super().__init__(*args, **kwargs)  # (displays the bar: format_dict needs the two above)

    def update(self, n=1):
        if self.warmup_s is not None or self.disable or n <= 0:
            return super().update(n)
        # the first update: counted and shown, but its time enters no rate; the smoothed rate
        # (tqdm's EMAs of (dn, dt) between prints) restarts from here
        self.n += n
        now = self._time()
        self.warmup_s = now - self.start_t
        self._ema_dn, self._ema_dt = EMA(self.smoothing), EMA(self.smoothing)
        self.last_print_n, self.last_print_t = self.n, now
        self._rate_from = (self.n, now)
        self.refresh(lock_args=self.lock_args)
        return True

    @property
    def format_dict(self):
        d = super().format_dict
        if self._rate_from is not None:
            n0, t0 = self._rate_from
            d["initial"] = n0  # tqdm's own fallback rate, (n - initial) / elapsed, then reads 0: ETA "?"
            if d.get("rate") is None:
                # no print since the first update yet (or smoothing off): the mean rate since then
                dt = self._time() - t0
                if dt > 0 and self.n > n0:
                    d["rate"] = (self.n - n0) / dt
        return d
