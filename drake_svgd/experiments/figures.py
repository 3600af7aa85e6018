"""What every experiment's figure code shares."""
from __future__ import annotations

from pathlib import Path

__all__ = ["save_figure"]


def save_figure(fig, path, dpi: int = 90) -> Path:
    """Write ``fig`` to ``path`` and close it (figures are made in loops; open ones pile up)."""
    import matplotlib.pyplot as plt
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
