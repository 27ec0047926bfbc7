"""Misfit you can see: a calibration's residuals binned over the image and over the board.

A lens model that cannot follow the lens, or a board that is not the plane (or not the size)
the fit assumes, leaves a pattern in the residuals that is fixed in the image or fixed on the
board; noise averages away in both. :func:`compute_misfit` bins the residuals of one camera's
fit both ways (cheap: one projection of the corners and sums per cell, no refit):

* over the image, cells of ~80 px: each cell's mean residual vector (px) and its covariance;
* over the board, cells of 2 x 2 squares: the 3-D displacement of the board points (mm) that
  best explains the cell's corners in every view, least squares through each corner's
  ``d pixel / d board point = J_point R_view`` (a bent board shows a z field, a board not of
  the printed size an in-plane one), its covariance and the pixels it moves.

The cells, each one's estimate, covariance and significance: :mod:`.residual_cells`.

The check (:func:`compute_misfit`) looks at every cell of both fields, so it refers each cell's
tail probability to the number of cells it looked at (Sidak's correction, ``1 - (1 - p)^K``):
"3 sigma" is then a false-alarm rate per camera and field, not per cell (at 0.27% per cell,
one of ~300 image cells passes 3 sigma by chance on a third of captures; measured as in
:mod:`.residual_cells`: no check of 100 failed, 1 of 108 in all draws made). A cell fails when
it is beyond 3 such sigma *and* its mean moves more than 0.05 px: a pattern below that costs
nothing a user can measure.

Which pattern it is: each field is estimated on 4/5 of the views and predicts the residuals
of the other fifth (5 folds by view); the share of the held-out residual power each field
removes says whether the misfit is fixed on the board (the board not flat, or not the printed
size) or fixed in the image (the lens model). A pattern neither predicts changes from view to
view: with each view's motion known, a residual power that grows with it (Spearman's rank
correlation, one-sided p < 0.01) names motion; without it, that cannot be judged.

Limits, measured on the sample capture's poses: a sagging board fitted flat is caught on the
wide camera at 7 sigma, on the narrow one near the limit (2.3 mm at its centre: 16 of 18
draws at 0.01-0.1 px noise; 0.75 mm: 9 of 18); a thin-prism narrow lens fitted with radtan
reads "lens model", but a decentred fisheye fitted with KB4 reads "board" (the poses take up
part of a tangential term, and what is left the board field predicts better: 17% of the
held-out power against 7%). A pattern whose size changes from view to view is seen weakly
(its spread over the views is the cells' noise).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from ..errors import CalibrationError
from ..runtime.calibfile import plain_data
from .analysis import observed_pixels
from .intrinsics import IntrinsicsResult
from .residual_cells import (
    BoardField,
    Corners,
    ImageField,
    board_cells,
    board_grid,
    image_cells,
    image_grid,
    moved_rms,
    normal_deviate,
    pinv3,
    square_size_m,
)

#: image cells, px (about 24 x 14 cells on a 1920 x 1080 image)
CELL_PX = 80.0
#: board cells, squares a side
BOARD_CELL_SQUARES = 2
#: a cell fails beyond this many (look-elsewhere corrected) sigma and this mean, px
FAIL_SIGMA = 3.0
FAIL_PX = 0.05
#: folds of the views for the held-out comparison of the two fields
FOLDS = 5
#: one-sided p of the rank correlation of a view's residual power with its motion
MOTION_P = 0.01



def _family_sigma(tail: np.ndarray) -> np.ndarray:
    """Each cell's significance referred to the K non-empty cells looked at (Sidak:
    ``1 - (1 - p)^K``, computed as ``-expm1(K log1p(-p))`` for small p)."""
    k = max(int(np.isfinite(tail).sum()), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        family = -np.expm1(k * np.log1p(-np.clip(tail, 0.0, 1.0 - 1e-16)))
    return normal_deviate(np.where(np.isfinite(tail), family, np.nan))


# ------------------------------------------------------------------ which field explains it
def _shrunk(mean: np.ndarray, info: np.ndarray) -> np.ndarray:
    """Each cell's estimate (n, p) shrunk towards zero by the positive-part James-Stein factor
    ``max(0, 1 - p / (m^T I m))`` (``info`` (n, p, p) its noise information) [James & Stein
    1961]: a held-out prediction from a cell of few corners would otherwise add their noise."""
    q = np.einsum("ni,nij,nj->n", mean, info, mean)
    with np.errstate(invalid="ignore", divide="ignore"):
        factor = np.where(q > 0, np.maximum(0.0, 1.0 - mean.shape[1] / q), 0.0)
    return mean * factor[:, None]


def _image_means(residual: np.ndarray, sigma2: np.ndarray, cell: np.ndarray, n_cells: int
                 ) -> np.ndarray:
    """(n_cells, 2) mean residual per cell, shrunk by its noise (:func:`_shrunk`); zero where
    a cell has no corner."""
    n = np.bincount(cell, minlength=n_cells)
    mean = np.stack([np.bincount(cell, residual[:, k], n_cells) for k in (0, 1)], axis=1)
    mean /= np.maximum(n, 1)[:, None]
    var = np.bincount(cell, sigma2, n_cells) / np.maximum(n, 1) ** 2  # of the mean, per axis
    info = np.where(var > 0, 1.0 / np.maximum(var, 1e-300), 0.0)[:, None, None] * np.eye(2)
    return _shrunk(mean, info)


def _board_deltas(A: np.ndarray, residual: np.ndarray, sigma2: np.ndarray, cell: np.ndarray,
                  n_cells: int) -> np.ndarray:
    """(n_cells, 3) least-squares board displacement per cell (:func:`board_cells`), shrunk
    by its noise (:func:`_shrunk`)."""
    AtA = np.einsum("mki,mkj->mij", A, A)
    H = np.zeros((n_cells, 3, 3))
    np.add.at(H, cell, AtA)
    b = np.zeros((n_cells, 3))
    np.add.at(b, cell, np.einsum("mki,mk->mi", A, residual))
    noise = np.zeros((n_cells, 3, 3))
    np.add.at(noise, cell, sigma2[:, None, None] * AtA)
    Hi = pinv3(H)[0]
    return _shrunk(-np.einsum("nij,nj->ni", Hi, b), np.linalg.pinv(Hi @ noise @ Hi, hermitian=True))


def _without_pose(pred: np.ndarray, P: np.ndarray, w: np.ndarray, view: np.ndarray) -> np.ndarray:
    """The predicted residuals (M, 2) less what each view's pose would absorb of them (their
    weighted least-squares projection on the pose's six columns ``P`` (M, 2, 6)): a fit's
    residuals are what its poses left, so a field's prediction is judged by what no pose can
    take up."""
    out = pred.copy()
    for v in np.unique(view):
        sel = view == v
        J = (P[sel] * np.sqrt(w[sel])[:, None, None]).reshape(-1, 6)
        y = (pred[sel] * np.sqrt(w[sel])[:, None]).ravel()
        out[sel] -= (J @ np.linalg.lstsq(J, y, rcond=None)[0]).reshape(-1, 2) / np.sqrt(w[sel])[:, None]
    return out


def heldout_shares(c: Corners, image_cell: np.ndarray, n_image: int, board_cell: np.ndarray | None,
                   n_board: int, folds: int = FOLDS) -> dict[str, float]:
    """The share of the residual power (noise-weighted) that each field, estimated on the
    other views, removes from a fold's views: ``{"image": s, "board": s}`` (``board`` NaN
    without a board grid). The estimates are shrunk by their noise (:func:`_shrunk`) and the
    predictions freed of what the views' poses absorb (:func:`_without_pose`). Noise alone
    removes nothing (a field fitted to noise adds a little of its own: a share just below
    0); a pattern fixed on the board is predicted by the board field from other views, one
    fixed in the image by the image field."""
    views = np.unique(c.view)
    fold_of = np.zeros(int(c.view.max()) + 1, dtype=np.int64)
    fold_of[views] = np.arange(views.size) % folds
    fold = fold_of[c.view]
    w = 1.0 / c.sigma2
    power = float(np.sum(w * np.sum(c.residual**2, axis=1)))
    gain = {"image": 0.0, "board": 0.0}
    for k in range(min(folds, views.size)):
        test, train = fold == k, fold != k
        pred = {"image": _image_means(c.residual[train], c.sigma2[train], image_cell[train],
                                      n_image)[image_cell[test]]}
        if board_cell is not None:
            delta = _board_deltas(c.A[train], c.residual[train], c.sigma2[train], board_cell[train],
                                  n_board)
            pred["board"] = -np.einsum("mij,mj->mi", c.A[test], delta[board_cell[test]])
        r = c.residual[test]
        for name, p in pred.items():
            p = _without_pose(p, c.P[test], w[test], c.view[test])
            gain[name] += float(np.sum(w[test] * (np.sum(r * r, axis=1) - np.sum((r - p) ** 2, axis=1))))
    share = {k: v / power if power > 0 else float("nan") for k, v in gain.items()}
    if board_cell is None:
        share["board"] = float("nan")
    return share


def motion_correlation(c: Corners, view_names: tuple[str, ...], motion_px: Mapping[str, float]
                       ) -> tuple[float, float] | None:
    """(Spearman's rho, one-sided p) of each view's mean noise-weighted residual power against
    its motion (px per frame); None with fewer than 5 views of known motion."""
    views = np.unique(c.view)
    power = np.array([np.mean(np.sum(c.residual[c.view == v] ** 2, axis=1) / c.sigma2[c.view == v])
                      for v in views])
    motion = np.array([motion_px.get(view_names[v], np.nan) for v in views], dtype=np.float64)
    ok = np.isfinite(motion) & np.isfinite(power)
    if ok.sum() < 5 or np.ptp(motion[ok]) == 0:
        return None
    res = spearmanr(motion[ok], power[ok], alternative="greater")
    return float(res.statistic), float(res.pvalue)


# ------------------------------------------------------------------ the check
@dataclass(frozen=True, eq=False)
class Misfit:
    """One camera's misfit (:func:`compute_misfit`): the two fields, the check and its reading.

    ``status`` "pass" or "fail" (:data:`FAIL_SIGMA` and :data:`FAIL_PX`, module docstring);
    the worst cell (the one furthest past both limits, of either field): ``worst_field``
    ("image" or "board"), ``worst_sigma`` (referred to the number of cells), ``worst_px`` (its
    mean, px; a board cell's: the pixels its displacement moves), ``worst_at`` (its centre: px,
    or m on the board). ``diagnosis``: "fits" (passed), "board" (fixed on the board), "lens
    model" (fixed in the image), "motion" (grows with the views' motion) or "per view"
    (neither, motion not measured); ``note`` says it in words. ``shares``: the held-out share
    of the residual power each field removes (:func:`heldout_shares`); ``motion``: (rho, p) of
    :func:`motion_correlation` or None. ``systematic_px``: what the fit cannot absorb, RMS px
    over the observed region, 0 when passing (:func:`systematic_px`).
    """

    image: ImageField
    board: BoardField | None
    status: str
    worst_field: str
    worst_sigma: float
    worst_px: float
    worst_at: tuple[float, float]
    diagnosis: str
    note: str
    shares: dict[str, float]
    motion: tuple[float, float] | None
    systematic_px: float

    def total_uncertainty_px(self, statistical_px: float) -> float:
        """The projection uncertainty with the systematic part in quadrature (unchanged when
        the check passed)."""
        if self.status == "pass":
            return statistical_px
        return float(np.hypot(statistical_px, self.systematic_px))

    def to_dict(self) -> dict[str, Any]:
        """The check and its reading (the fields: :func:`misfit_fields`); JSON-ready (None
        for a number that is not finite)."""
        return plain_data({"status": self.status, "worst_field": self.worst_field,
                "worst_sigma": self.worst_sigma, "worst_px": self.worst_px,
                "worst_at": list(self.worst_at), "diagnosis": self.diagnosis, "note": self.note,
                "heldout_share": dict(self.shares),
                "motion_rank_correlation": None if self.motion is None else list(self.motion),
                "systematic_px": self.systematic_px,
                "limits": {"sigma": FAIL_SIGMA, "px": FAIL_PX}}, non_finite="null")


def _worst(fields: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]
           ) -> tuple[str, float, float, int]:
    """(field, sigma, px, flat index) of the cell furthest past both limits: the largest
    ``min(sigma / FAIL_SIGMA, px / FAIL_PX)`` (above 1: it fails)."""
    best = ("image", float("nan"), float("nan"), -1, -np.inf)
    for name, sigma, px, _ in fields:
        score = np.fmin(sigma / FAIL_SIGMA, px / FAIL_PX)
        if np.isfinite(score).any():
            i = int(np.nanargmax(score))
            if score[i] > best[4]:
                best = (name, float(sigma[i]), float(px[i]), i, float(score[i]))
    return best[:4]


def systematic_px(result: IntrinsicsResult, image: ImageField, board: BoardField | None,
                  c: Corners, board_cell: np.ndarray | None, board_delta_m: np.ndarray | None,
                  board_cov_m2: np.ndarray | None) -> float:
    """What the model cannot absorb, RMS px: the larger of the image cells' and the board
    cells' systematic parts. Image: over the observed region (the grid of
    :func:`.analysis.observed_pixels`), each pixel its cell's squared mean less the mean's
    variance (``|m|^2 - tr C``, unbiased) where the cell is beyond 3 of its own sigma, else 0.
    Board: over the corners, the pixels moved by the significant cells' displacement, less
    its variance. A lower bound where the fit absorbed part of the cause (a sagging board
    bends the focal length and the distortion, which the residuals no longer show)."""
    pix = observed_pixels(result.camera, result.coverage)
    rows, cols = image.sigma.shape
    cw, ch = image.cell_px
    ci = np.clip(((pix[:, 0] + 0.5) / cw).astype(int), 0, cols - 1)
    ri = np.clip(((pix[:, 1] + 0.5) / ch).astype(int), 0, rows - 1)
    excess = np.sum(image.mean_px**2, axis=2) - np.trace(image.cov_px2, axis1=2, axis2=3)
    excess = np.where(image.sigma > FAIL_SIGMA, np.maximum(excess, 0.0), 0.0)
    image_px = float(np.sqrt(np.mean(np.nan_to_num(excess[ri, ci])))) if pix.size else 0.0
    board_px = 0.0
    if not (board is None or board_cell is None or board_delta_m is None or board_cov_m2 is None):
        sig = np.nan_to_num(board.sigma.ravel()) > FAIL_SIGMA
        moved = np.einsum("mij,mj->mi", c.A, np.nan_to_num(board_delta_m[board_cell]))
        var = np.einsum("mki,mij,mkj->m", c.A, np.nan_to_num(board_cov_m2[board_cell]), c.A)
        part = np.where(sig[board_cell], np.maximum(np.sum(moved * moved, axis=1) - var, 0.0), 0.0)
        board_px = float(np.sqrt(np.mean(part)))
    return max(image_px, board_px)


def _diagnose(shares: dict[str, float], motion: tuple[float, float] | None,
              motion_known: bool, board: BoardField | None) -> tuple[str, str]:
    """(diagnosis, note) of a failed check (see :class:`Misfit`)."""
    img, brd = shares["image"], shares["board"]
    said = f"held-out residual power removed: board field {brd:.0%}, image field {img:.0%}"
    if motion is not None and motion[1] < MOTION_P:
        return "motion", (f"the residuals grow with the views' motion (rank correlation "
                          f"{motion[0]:.2f}, p = {motion[1]:.2g}): a board moving during the "
                          f"exposure (or rolling shutter); hold it still or keep slower frames ({said})")
    if np.isfinite(brd) and brd > max(img, 0.0):
        z = board is not None and np.nansum(board.px_z**2) >= 0.5 * np.nansum(board.px**2)
        what = ("the board is not flat (a bend out of its plane)" if z else
                "the board is not the printed size or shape (a displacement in its plane)")
        return "board", (f"a pattern fixed on the board: {what}; let the fit estimate its "
                         f"shape, or mount it on a stiffer backing and check the printed size ({said})")
    if img > 0.0:
        return "lens model", (f"a pattern fixed in the image: the lens model does not follow the "
                              f"lens; try a richer model ({said})")
    judged = ("no motion measured for these views: whether it grows with motion cannot be judged"
              if not motion_known else "and it does not grow with the views' motion")
    return "per view", (f"a pattern neither fixed on the board nor in the image: it changes from "
                        f"view to view (a moving board, rolling shutter?); {judged} ({said})")


def compute_misfit(result: IntrinsicsResult, motion_px: Mapping[str, float] | None = None,
                   cell_px: float = CELL_PX, board_cell_squares: int = BOARD_CELL_SQUARES) -> Misfit:
    """One camera's residuals binned over the image and over the board, the check "model
    fits the data" and, when it fails, the likely cause (module docstring).

    ``motion_px``: each view's motion (px per frame, by view name), when known; ``cell_px``
    the image cells' size, ``board_cell_squares`` the board cells' (squares a side).
    """
    c = Corners.of(result)
    if c.view.size == 0:
        raise CalibrationError("no corners to bin for the misfit: the fit used none")
    size = result.camera.image_size
    icell, (rows, cols), (cw, ch) = image_grid(c, size, cell_px)
    ist = image_cells(c, c.residual, icell, rows * cols)
    image = ImageField((cw, ch), (np.arange(cols) + 0.5) * cw - 0.5, (np.arange(rows) + 0.5) * ch - 0.5,
                       ist.mean.reshape(rows, cols, 2), ist.cov.reshape(rows, cols, 2, 2),
                       ist.sigma.reshape(rows, cols), _family_sigma(ist.tail).reshape(rows, cols),
                       ist.corners.reshape(rows, cols), ist.views.reshape(rows, cols))
    fields = [("image", image.sigma_check.ravel(), image.norm_px.ravel(), icell)]
    board = bcell = bdelta = bcov = None
    n_board = 0
    step = square_size_m(result.observations.object_points) * board_cell_squares
    if np.isfinite(step) and step > 0:
        extent = result.observations.object_points[:, :2].max(axis=0)
        bcell, (brows, bcols) = board_grid(c, extent, step)
        n_board = brows * bcols
        bst, moved = board_cells(c, c.residual, bcell, n_board)
        moved_z = c.A[:, :, 2] * np.nan_to_num(bst.mean[bcell, 2])[:, None]
        bdelta, bcov = bst.mean, bst.cov
        board = BoardField(step, (np.arange(bcols) + 0.5) * step, (np.arange(brows) + 0.5) * step,
                           bst.mean.reshape(brows, bcols, 3) * 1e3, bst.cov.reshape(brows, bcols, 3, 3) * 1e6,
                           bst.sigma.reshape(brows, bcols), _family_sigma(bst.tail).reshape(brows, bcols),
                           moved_rms(moved, bcell, n_board).reshape(brows, bcols),
                           moved_rms(moved_z, bcell, n_board).reshape(brows, bcols),
                           bst.corners.reshape(brows, bcols), bst.views.reshape(brows, bcols))
        fields.append(("board", board.sigma_check.ravel(), board.px.ravel(), bcell))
    name, sigma, px, i = _worst(fields)
    if name == "image":
        at = (float(image.x_px[i % cols]), float(image.y_px[i // cols])) if i >= 0 else (np.nan, np.nan)
    else:
        at = (float(board.x_m[i % board.x_m.size]), float(board.y_m[i // board.x_m.size]))
    failed = sigma > FAIL_SIGMA and px > FAIL_PX
    # the two fields compared at about the same number of cells (a finer image grid of few
    # views per cell would predict less only for its noise)
    coarse = cell_px if bcell is None else max(cell_px, float(np.sqrt(
        size[0] * size[1] / max(np.unique(bcell).size, 1))))
    ccell, (crows, ccols), _ = image_grid(c, size, coarse)
    shares = heldout_shares(c, ccell, crows * ccols, bcell, n_board)
    motion = None if motion_px is None else motion_correlation(c, result.view_names, motion_px)
    if failed:
        diagnosis, note = _diagnose(shares, motion, motion_px is not None, board)
        sys_px = systematic_px(result, image, board, c, bcell, bdelta, bcov)
    else:
        diagnosis, note, sys_px = "fits", "no cell beyond both limits", 0.0
    where = f"{at[0]:.0f}, {at[1]:.0f} px" if name == "image" else f"{at[0]:.2f}, {at[1]:.2f} m on the board"
    note = f"worst {name} cell ({where}): {px:.3f} px at {sigma:.1f} sigma; {note}"
    return Misfit(image, board, "fail" if failed else "pass", name, sigma, px, at, diagnosis, note,
                  shares, motion, sys_px)


def misfit_fields(m: Misfit) -> dict[str, Any]:
    """The two fields as compact JSON-ready data (empty cells None): image cell centres (px),
    each cell's mean residual (px, 1e-4), its standard error (px), significance (own and
    referred to the number of cells, 0.01) and corners; board cell centres (m), displacement
    and its 1-sigma (mm, 1e-4), significance, the pixels it moves and those of its z part."""
    im = m.image
    data: dict[str, Any] = {"image": {
        "cell_px": list(im.cell_px), "x_px": np.round(im.x_px, 2), "y_px": np.round(im.y_px, 2),
        "mean_px": np.round(im.mean_px, 4), "se_px": np.round(im.se_px, 4),
        "sigma": np.round(im.sigma, 2), "sigma_check": np.round(im.sigma_check, 2),
        "corners": im.corners}, "board": None}
    if (b := m.board) is not None:
        data["board"] = {
            "cell_m": b.cell_m, "x_m": np.round(b.x_m, 4), "y_m": np.round(b.y_m, 4),
            "delta_mm": np.round(b.delta_mm, 4), "std_mm": np.round(b.std_mm, 4),
            "sigma": np.round(b.sigma, 2), "sigma_check": np.round(b.sigma_check, 2),
            "px": np.round(b.px, 4), "px_z": np.round(b.px_z, 4), "corners": b.corners}
    return plain_data(data, non_finite="null")
