"""Is the board flat? Its shape estimated with the intrinsics, and kept when the data support it.

A board that sags by under a millimetre moves a narrow camera's projection by pixels while its
reprojection residuals stay at hundredths of a pixel: the lens model absorbs the bend (the
focal length and the distortion trade against it). mrcal fits a board deformation for that
reason; so does this stage, with mrcal's two axis-aligned parabolas (:mod:`..geometry.board`).
The shape is solved with the chosen lens model from its flat fit and kept only when it is
supported: the flat board's held-out error (5-fold over views, :func:`.model_choice.heldout_by_view`)
must be worse than the bent board's beyond the views' sampling noise (the paired test of the
lens-model choice, :func:`.model_choice.significantly_worse`), so a flat board costs nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..errors import CalibrationError
from .bundle import Observations
from .lens_fit import Fit, IntrinsicsOptions, fit_model, sag_covariance
from .model_choice import ByView, ModelChoice, choose_model, heldout_by_view, significantly_worse


@dataclass(frozen=True)
class BoardShape:
    """The board's shape a calibration used, and why.

    ``sag_mm`` the two parabolas' coefficients (mm; their sum is the centre's displacement,
    along the board's normal away from the camera) and ``std_mm`` their 1-sigma, when the
    shape was kept; else None and the board is a plane. ``fitted_mm`` what the bent fit found
    even when it was not kept; ``heldout_flat_px`` / ``heldout_bent_px`` the two held-out RMS
    errors compared; ``reason`` in words.
    """

    kept: bool
    reason: str
    sag_mm: tuple[float, float] | None = None
    std_mm: tuple[float, float] | None = None
    fitted_mm: tuple[float, float] | None = None
    heldout_flat_px: float | None = None
    heldout_bent_px: float | None = None

    @property
    def centre_mm(self) -> float:
        """How far the board's centre is off the plane of its edges, mm (0 for a plane)."""
        return 0.0 if self.sag_mm is None else float(sum(self.sag_mm))

    def to_dict(self) -> dict[str, Any]:
        return {"kept": self.kept, "reason": self.reason,
                "sag_mm": None if self.sag_mm is None else list(self.sag_mm),
                "std_mm": None if self.std_mm is None else list(self.std_mm),
                "centre_mm": self.centre_mm,
                "fitted_mm": None if self.fitted_mm is None else list(self.fitted_mm),
                "heldout_flat_px": self.heldout_flat_px, "heldout_bent_px": self.heldout_bent_px}


FLAT = BoardShape(False, "a plane")


def _rms(held: ByView) -> float:
    sq, n = np.array(list(held.values())).T
    return float(np.sqrt(sq.sum() / n.sum()))


def sag_mm_of(fit: Fit) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(sag, its 1-sigma) of a bent fit, mm; None for a flat one."""
    if fit.sag_m is None:
        return None
    cov = sag_covariance(fit)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0)) if cov is not None else np.full(2, np.nan)
    return (float(fit.sag_m[0] * 1e3), float(fit.sag_m[1] * 1e3)), (float(std[0] * 1e3), float(std[1] * 1e3))


def decide_board_shape(obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
                       choice: ModelChoice) -> tuple[Fit, BoardShape]:
    """The chosen model's fit on the board shape the data support, and that shape."""
    if opt.flat_board:
        return choice.fit, BoardShape(False, "a plane: rig.yaml says the target is flat")
    if opt.board_size_m is None or obs.sag_basis is None:
        return choice.fit, BoardShape(False, "a plane: the board's size is not known")
    if choice.heldout is None:
        return choice.fit, BoardShape(False, "a plane: too few views to test a shape on")
    try:
        bent = fit_model(choice.model, obs, size, opt, initial=choice.fit, fit_sag=True)
        held = heldout_by_view(obs, opt, bent, tested=choice.tested)
    except (CalibrationError, np.linalg.LinAlgError, ValueError):
        return choice.fit, BoardShape(False, "a plane: the bent board could not be fitted")
    found = sag_mm_of(bent)
    if held is None or found is None:
        return choice.fit, BoardShape(False, "a plane: the bent board's held-out error failed")
    flat_px, bent_px = _rms(choice.heldout), _rms(held)
    if not significantly_worse(choice.heldout, held):
        return choice.fit, BoardShape(
            False, f"a plane: bending it ({found[0][0]:+.2f}, {found[0][1]:+.2f} mm) does not "
            f"predict held-out views better beyond their noise ({bent_px:.4f} px against "
            f"{flat_px:.4f} px flat)", fitted_mm=found[0], heldout_flat_px=flat_px,
            heldout_bent_px=bent_px)
    return bent, BoardShape(
        True, f"bent: held-out error {bent_px:.4f} px against {flat_px:.4f} px for a plane",
        sag_mm=found[0], std_mm=found[1], fitted_mm=found[0], heldout_flat_px=flat_px,
        heldout_bent_px=bent_px)


def choose_on_the_bent_board(obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
                             choice: ModelChoice, fit: Fit, shape: BoardShape,
                             check_first_fit: Callable[[Fit], object] | None = None
                             ) -> tuple[ModelChoice, Fit, BoardShape]:
    """The lens model chosen again on the board as it was found, when it was found bent.

    The models are compared on a flat board first: a bend of millimetres then leaves every
    candidate the same misfit (0.25 px held-out on a 2.3 mm sag, measured), which hides the
    extra terms of a lens outside the families (a decentred fisheye read as KB4 at 0.75 px
    off). So with ``auto`` and a kept shape, the candidates compete again on the board bent
    as found (held fixed: one shape for all of them), and a different winner is refitted with
    the shape free. Without a bend this costs nothing.
    """
    if not shape.kept or opt.model != "auto" or fit.sag_m is None:
        return choice, fit, shape
    sagged = replace(obs, object_points=obs.board_points(fit.sag_m), sag_basis=None)
    again = choose_model(sagged, size, opt, check_first_fit)
    if again.model == choice.model:
        return again, fit, shape
    try:
        bent = fit_model(again.model, obs, size, opt, initial=replace(again.fit, sag_m=fit.sag_m),
                         fit_sag=True)
    except (CalibrationError, np.linalg.LinAlgError, ValueError):
        return choice, fit, shape
    found = sag_mm_of(bent)
    if found is None:
        return choice, fit, shape
    return again, bent, replace(shape, sag_mm=found[0], std_mm=found[1], fitted_mm=found[0],
                                reason=f"{shape.reason}; {again.model} chosen on the bent board")
