"""matplotlib for the figures of training and evaluation, headless (the Agg backend).

matplotlib is imported on the first figure, not with the package: it takes ~0.5 s to import
and only the commands that draw need it.
"""

from __future__ import annotations


def pyplot():
    """matplotlib.pyplot with the Agg backend selected."""
    import matplotlib  # heavy, only for figures (module docstring)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
