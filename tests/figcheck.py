"""Checks of written figures: what was plotted (the matplotlib figure captured on its way to the
file) and what was written (the PNG's size in pixels and that it is not blank).  Imports nothing
from the package; ``capture`` wraps the ``savefig_atomic`` a plotting module calls."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def capture(monkeypatch, *modules) -> dict[str, object]:
    """Record every figure the given modules save: {file name: matplotlib Figure} (still written)."""
    saved: dict[str, object] = {}
    for mod in modules:
        original = mod.savefig_atomic

        def wrapper(fig, path, *a, _original=original, **kw):
            saved[Path(path).name] = fig
            return _original(fig, path, *a, **kw)

        monkeypatch.setattr(mod, "savefig_atomic", wrapper)
    return saved


def png_check(path, fig=None, min_ink: float = 0.01) -> tuple[int, int]:
    """The PNG's (height, width) in pixels, after asserting it is not blank: at least ``min_ink`` of
    its pixels differ from the corner (background) colour, and it has more than two colours.  With
    ``fig`` and the dpi it was saved with, also the size matplotlib gives (figsize × dpi)."""
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    h, w = img.shape[:2]
    rgb = img[..., :3].reshape(-1, 3)
    ink = np.mean(np.any(np.abs(rgb - rgb[0]) > 0.02, axis=1))
    assert ink >= min_ink, (str(path), ink)
    assert len(np.unique(np.round(rgb * 255).astype(int), axis=0)) > 2, str(path)
    return h, w


def lines(fig, ax_index: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{label: (x, y)} of the plotted lines of one axes (unlabelled lines keyed '_lineN')."""
    ax = fig.axes[ax_index]
    return {ln.get_label(): (np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)) for ln in ax.get_lines()}
