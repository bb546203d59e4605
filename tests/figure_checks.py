"""Checks shared by the tests of the experiments' figures: a written PNG is the figure it should be,
and the values a figure plots can be read back from its artists."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.container import BarContainer, ErrorbarContainer
from matplotlib.figure import Figure
from matplotlib.image import imread

INK_LEVEL = 0.9  # a pixel with an RGB channel below this (white = 1.0) is drawn on
MIN_INK = 0.01  # fraction of drawn pixels below which an image is blank (the axes alone draw ~1.5 %)


def rendered(fig: Figure, dpi: float) -> np.ndarray:
    """``fig`` rendered to PNG at ``dpi`` and decoded: ``[height, width, 4]`` floats in [0, 1]."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    buf.seek(0)
    return imread(buf)


def assert_png_size(path: Path, size_inches: tuple[float, float], dpi: float) -> None:
    """The PNG at ``path`` decodes to ``size_inches`` x ``dpi`` pixels and is not blank."""
    img = imread(path)
    width, height = np.rint(np.asarray(size_inches) * dpi).astype(int)
    assert img.shape[:2] == (height, width), (img.shape, (height, width))
    ink = (img[..., :3] < INK_LEVEL).any(-1).mean()
    assert ink > MIN_INK, f"{path.name} is blank ({ink:.2%} drawn)"


def assert_png_shows(path: Path, fig: Figure, dpi: float) -> None:
    """The PNG at ``path`` has the size of ``fig`` at ``dpi``, is not blank, and holds exactly the
    pixels of ``fig`` rendered at ``dpi``."""
    assert_png_size(path, tuple(fig.get_size_inches()), dpi)
    np.testing.assert_array_equal(imread(path), rendered(fig, dpi))


def _ends(bar_lines) -> list[tuple[float, float]]:
    """``(low, high)`` of each error bar; ``(nan, nan)`` where matplotlib drew none (a NaN value)."""
    return [
        (float(seg[0, 1]), float(seg[1, 1])) if np.ndim(seg) == 2 else (np.nan, np.nan)
        for seg in bar_lines.get_segments()
    ]


def bars(ax) -> tuple[list[float], list[tuple[float, float]]]:
    """Heights and error-bar ends ``(low, high)`` of the (single) bar series of ``ax``."""
    (container,) = [c for c in ax.containers if isinstance(c, BarContainer)]
    return [p.get_height() for p in container], _ends(container.errorbar.lines[2][0])


def errorbar_series(ax) -> dict[str, tuple[list[float], list[float], list[tuple[float, float]]]]:
    """``{label: (x, y, error-bar ends (low, high))}`` of every labelled ``errorbar`` series on ``ax``."""
    out = {}
    for c in ax.containers:
        if isinstance(c, ErrorbarContainer) and not c.get_label().startswith("_"):
            line, _, (bar_lines,) = c.lines
            out[c.get_label()] = (
                [float(v) for v in line.get_xdata()],
                [float(v) for v in line.get_ydata()],
                _ends(bar_lines),
            )
    return out
