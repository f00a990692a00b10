"""Figures without a display: matplotlib on its Agg backend (the ``plot`` extra), imported on first
use so that commands which draw nothing never pay for it, and a figure saved and closed in one call."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: Path) -> Path:
    """Lay ``fig`` out, write it to ``path``, free it; return ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    pyplot().close(fig)
    return path
