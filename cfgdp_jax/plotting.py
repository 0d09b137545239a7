"""matplotlib for the figures of training and evaluation, headless (the Agg backend).

matplotlib is imported on the first figure, not with the package: it takes ~0.5 s to import
and only the commands that draw need it.
"""

from __future__ import annotations

import numpy as np


def pyplot():
    """matplotlib.pyplot with the Agg backend selected."""
    import matplotlib  # heavy, only for figures (module docstring)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_bars(value, lo, hi, scale: float = 1.0) -> list:
    """matplotlib's yerr (the distances below and above each value) of intervals [lo, hi],
    times scale, never negative: an interval that misses its value by a rounding error (the
    Wilson interval of a 0 % rate in studies written before it held the rate exactly) gets a
    zero-length bar where matplotlib would refuse the figure."""
    v, lo, hi = (scale * np.asarray(x, dtype=np.float64) for x in (value, lo, hi))
    return [np.clip(v - lo, 0.0, None), np.clip(hi - v, 0.0, None)]
