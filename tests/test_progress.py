"""The long jobs' progress bars: the rate and the ETA leave out the first (compiling) update,
the elapsed time does not. A fake clock drives the bars; nothing is timed."""

from __future__ import annotations

import io

import pytest
from tqdm import tqdm

from cfgdp_jax.progress import Progress


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def bar_on(cls, clock, **kw):
    bar = cls(total=100, file=io.StringIO(), mininterval=0, miniters=1, **kw)
    bar._time = clock
    bar.start_t = bar.last_print_t = clock()
    return bar


def test_rate_and_eta_leave_out_the_first_update():
    """60 s for the first step (the compile), then 1 s a step: after 11 steps the rate is
    1 step/s and 89 s are left; tqdm alone reads 0.66 steps/s and 2 min 14 s."""
    clock = Clock()
    plain, bar = bar_on(tqdm, clock), bar_on(Progress, clock)
    clock.t += 60
    plain.update(1)
    bar.update(1)
    assert bar.warmup_s == pytest.approx(60.0)
    assert "<?," in str(bar) and "1:39:00" in str(plain)  # nothing known yet vs 99 x 60 s
    assert "1:39:00" not in bar.fp.getvalue() and "1:39:00" in plain.fp.getvalue()  # as printed, too
    for _ in range(10):
        clock.t += 1
        plain.update(1)
        bar.update(1)
    d = bar.format_dict
    assert d["rate"] == pytest.approx(1.0) and d["elapsed"] == pytest.approx(70.0)
    assert "11/100 [01:10<01:29" in str(bar)  # elapsed since the bar opened, 89 steps at 1/s left
    assert plain.format_dict["rate"] < 0.7 and "[01:10<02:14" in str(plain)
    # later rates follow the work, smoothed as tqdm does
    for _ in range(20):
        clock.t += 0.5
        bar.update(1)
    assert bar.format_dict["rate"] == pytest.approx(2.0, rel=0.05)


def test_resumed_and_disabled_bars():
    clock = Clock()
    bar = bar_on(Progress, clock, initial=40)  # a resumed training: the count starts at 40
    clock.t += 30
    bar.update(2)
    for _ in range(6):
        clock.t += 2
        bar.update(2)
    assert bar.n == 54 and bar.format_dict["rate"] == pytest.approx(1.0)
    off = Progress(total=10, disable=True)
    off.update(3)
    assert off.warmup_s is None
