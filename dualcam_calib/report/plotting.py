"""Plot pieces shared by the report, the validation page and the diff (matplotlib, no pyplot).

Plain-data grids come from JSON, where a missing value is ``None``; images follow the pixel
convention of :mod:`dualcam_calib.geometry.camera` (pixel centres at integers, edges at -0.5).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def nan_array(rows: Any) -> np.ndarray:
    """A float64 array from nested lists in which ``None`` stands for NaN."""
    return np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=np.float64)


def image_axes(ax: Any, width: int, height: int) -> None:
    """Axes showing a whole image, y down, square pixels."""
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")


def heat_map(fig: Any, ax: Any, xs: Any, ys: Any, z: np.ndarray, label: str, log: bool = False,
             contours: bool = True, cmap: str = "viridis", vmin: float | None = None) -> None:
    """``z`` (ny, nx) over a regular grid of cell centres ``xs``, ``ys``; NaN cells left blank.

    ``log``: logarithmic colours over four decades below the maximum (zeros shown at the floor).
    """
    from matplotlib.colors import LogNorm  # here: slow to import, needed only to draw

    xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    dx = float(xs[1] - xs[0]) if xs.size > 1 else 1.0
    dy = float(ys[1] - ys[0]) if ys.size > 1 else 1.0
    extent = (xs[0] - dx / 2, xs[-1] + dx / 2, ys[-1] + dy / 2, ys[0] - dy / 2)
    finite = np.isfinite(z)
    norm = None
    if log:
        pos = z[finite & (z > 0)]
        if pos.size:
            norm = LogNorm(vmin=max(pos.min(), pos.max() * 1e-4), vmax=pos.max(), clip=True)
            z = np.where(finite, np.maximum(z, norm.vmin), z)
    vmax = float(z[finite].max()) if finite.any() else 1.0
    im = ax.imshow(np.ma.masked_invalid(z), extent=extent, cmap=cmap, norm=norm,
                   vmin=None if norm is not None else vmin,
                   vmax=None if norm is not None else (vmax if vmax > (vmin or 0) else None),
                   interpolation="nearest")
    if contours and finite.sum() > 4 and np.nanmax(z) > np.nanmin(z):
        levels = (np.geomspace(norm.vmin, norm.vmax, 6)[1:-1] if norm is not None
                  else np.linspace(np.nanmin(z), np.nanmax(z), 6)[1:-1])
        cs = ax.contour(xs, ys, np.where(finite, z, np.nanmax(z)), levels=levels, colors="w",
                        linewidths=0.6)
        ax.clabel(cs, fontsize=6, fmt="%.3g")
    fig.colorbar(im, ax=ax, label=label, shrink=0.9)
