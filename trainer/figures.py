"""Figures without a display: matplotlib's pyplot on the Agg backend, loaded only where a figure is drawn."""

from __future__ import annotations

from types import ModuleType


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend (PNG files, no display)."""
    # matplotlib loads here, not at import: training, the sweeps' worker processes and roll-outs import the
    # modules that draw, and never draw.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
