"""The verdict of a calibration run: each check, its number, its threshold and its status.

:func:`evaluate` reads the metrics data (:func:`.metrics.build_metrics`, the JSON-ready
``metrics.json``) and grades every figure against :class:`ReportThresholds`; the report draws
the table, :func:`with_verdict` writes its outcome into calib.yaml's ``quality``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..calib.depth import PLANE_AT_BEST_DEPTH, SIFT
from ..calib.misfit import FAIL_PX, FAIL_SIGMA
from ..errors import SchemaError
from ..runtime.calibfile import CalibrationFile
from ..verdict import Check, grade, worst


@dataclass(frozen=True)
class ReportThresholds:
    """Pass / warn limits of the verdict table: ``(pass_max, warn_max)``, above warn it fails.

    Defaults are those of a careful manual calibration of automotive cameras: reprojection
    RMS under half a pixel, sub-0.1 px projection uncertainty where the target was seen
    (mrcal's guidance), few outliers, and a narrow-to-wide mapping good to a pixel over the
    working depth range, which keeps a 20 px traffic-light box's IoU above ~0.9.
    """

    reprojection_rms_px: tuple[float, float] = (0.5, 1.0)
    heldout_over_train: tuple[float, float] = (1.3, 1.6)  # overfitting shows as a large ratio
    #: ... unless the held-out error exceeds the training error by no more than this (px): a
    #: ratio of 3 between 0.006 and 0.018 px is no overfitting worth a verdict
    heldout_excess_px: tuple[float, float] = (0.05, 0.1)
    projection_uncertainty_rms_px: tuple[float, float] = (0.1, 0.25)
    outlier_share: tuple[float, float] = (0.03, 0.10)
    homography_min_inliers: tuple[int, int] = (200, 50)  # at least (pass, warn)
    homography_inlier_rms_px: tuple[float, float] = (1.0, 2.0)
    mapping_uncertainty_max_px: tuple[float, float] = (0.5, 1.0)
    sift_vs_extrinsics_plane_max_px: tuple[float, float] = (1.0, 3.0)
    parallax_worst_px: tuple[float, float] = (1.0, 3.0)
    # plausible ranges (min, max): outside, the units are wrong (a target spec in mm given as
    # metres makes the baseline 1000x), not the calibration
    baseline_m: tuple[float, float] = (0.002, 2.0)
    board_size_m: tuple[float, float] = (0.02, 5.0)
    #: the board's fitted bend at its centre, mm: modelled, so no failure, but above this a
    #: stiffer backing is worth its cost (a bend the model misses costs pixels)
    board_sag_mm: float = 1.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReportThresholds:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise SchemaError(f"unknown thresholds {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def unobserved_regions(counts: np.ndarray) -> list[str]:
    """The parts of an image (its corners and edge middles, a 3 x 3 split of the coverage grid)
    in which no corner was observed."""
    rows, cols = counts.shape
    r = [slice(0, rows // 3), slice(rows // 3, rows - rows // 3), slice(rows - rows // 3, rows)]
    c = [slice(0, cols // 3), slice(cols // 3, cols - cols // 3), slice(cols - cols // 3, cols)]
    names = [["top-left corner", "top edge", "top-right corner"],
             ["left edge", "centre", "right edge"],
             ["bottom-left corner", "bottom edge", "bottom-right corner"]]
    return [names[i][j] for i in range(3) for j in range(3) if counts[r[i], c[j]].sum() == 0]


def heldout_grade(ratio: float | None, excess_px: float | None, th: ReportThresholds) -> str:
    """The held-out check's status: the better of the ratio's and the excess's grades."""
    if ratio is None or excess_px is None:
        return grade(ratio, *th.heldout_over_train)
    return min(grade(ratio, *th.heldout_over_train), grade(excess_px, *th.heldout_excess_px),
               key=("pass", "warn", "fail").index)


def _rule(limits: tuple[float, float], unit: str, at_least: bool = False) -> str:
    op = ">=" if at_least else "<="
    return f"{op} {limits[0]:g} {unit} (warn {op} {limits[1]:g})".replace("  ", " ")


def _plausible(name: str, value: float, limits: tuple[float, float], unit: str, scale: float,
               note: str) -> Check:
    lo, hi = limits
    ok = lo <= value <= hi
    return Check(name, value * scale, unit, f"{lo * scale:g}-{hi * scale:g} {unit}",
                 "pass" if ok else "fail", "" if ok else note)


def _sag_check(sag: dict[str, Any], limit_mm: float) -> Check:
    """The board's flatness: its fitted bend at the centre (a WARN with advice when large)."""
    centre = sag["centre_mm"]
    if not sag["kept"]:
        why = "; ".join(f"{cam}: {c['reason']}" for cam, c in sag["cameras"].items())
        return Check("target: board bend at its centre", 0.0, "mm", f"<= {limit_mm:g} mm", "pass",
                     f"modelled as a plane ({why})")
    note = (f"two parabolas {sag['sag_mm'][0]:+.2f}, {sag['sag_mm'][1]:+.2f} mm "
            f"(+- {sag['std_mm'][0]:.2f}, {sag['std_mm'][1]:.2f}), estimated with the cameras")
    if abs(centre) > limit_mm:
        note += ("; the board bends more than a millimetre: mount it on a stiffer backing "
                 "(aluminium composite, glass) - the model corrects a smooth bend, not a warp")
    return Check("target: board bend at its centre", centre, "mm", f"<= {limit_mm:g} mm",
                 "pass" if abs(centre) <= limit_mm else "warn", note)


def _misfit_check(cam: str, mf: dict[str, Any]) -> Check:
    """The residuals binned over the image and the board (:mod:`..calib.misfit`): no cell past
    both limits; a failure names the likely cause and the systematic part it adds."""
    note = mf["note"]
    if mf["status"] == "fail":
        note += (f"; its systematic part, {mf['systematic_px']:.3f} px RMS, is in the projection "
                 "uncertainty (a lower bound where the fit absorbed the cause)")
    return Check(f"{cam}: model fits the data", mf["worst_px"], "px",
                 f"no cell mean above {FAIL_SIGMA:g} sigma and {FAIL_PX:g} px", mf["status"], note)


def evaluate(metrics: dict[str, Any], th: ReportThresholds) -> list[Check]:
    """The verdict table: each check, its number, its threshold and pass / warn / fail."""
    checks: list[Check] = []
    target = metrics.get("target")
    if target:
        side = max(target["squares_x"], target["squares_y"]) * target["square_size_m"]
        checks.append(_plausible("target: board size", side, th.board_size_m, "m", 1.0,
                                 "implausible for a printed target: is square_size_m in metres?"))
    if (sag := metrics.get("board_sag_mm")) is not None:
        checks.append(_sag_check(sag, th.board_sag_mm))
    for cam in ("narrow", "wide"):
        s = metrics["cameras"][cam]["camera"]
        rms, held = s["rms_px"], s.get("heldout_rms_px")
        checks.append(Check(f"{cam}: reprojection RMS", rms, "px",
                            _rule(th.reprojection_rms_px, "px"), grade(rms, *th.reprojection_rms_px),
                            f"{s['corners_used']} corners in {s['views_used']} views, {s['model']}"))
        # both from the camera's own solve (the reported RMS may be after the joint refinement)
        train = metrics["cameras"][cam]["model_selection"].get(s["model"], {}).get("train_rms_px")
        ratio = held / train if held is not None and train else None
        excess = held - train if held is not None and train else None
        checks.append(Check(f"{cam}: held-out / training RMS", ratio, "",
                            f"{_rule(th.heldout_over_train, '')}, or held-out within "
                            f"{th.heldout_excess_px[0]:g} px (warn {th.heldout_excess_px[1]:g}) "
                            "of training", heldout_grade(ratio, excess, th),
                            "5-fold cross-validation of the chosen model; large means overfitting"
                            + (f" (held-out {held:.4f} px, training {train:.4f} px)"
                               if excess is not None else "")))
        unc = s["projection_uncertainty_rms_px"]
        checks.append(Check(f"{cam}: projection uncertainty RMS", unc, "px",
                            _rule(th.projection_uncertainty_rms_px, "px"),
                            grade(unc, *th.projection_uncertainty_rms_px),
                            "1-sigma where the target was seen, rotation compensated: the larger of "
                            "the propagated one and half the two halves' difference"))
        if (mf := s.get("misfit")) is not None:
            checks.append(_misfit_check(cam, mf))
        share = s["outlier_share"]
        checks.append(Check(f"{cam}: outlier corners", share, "",
                            _rule(th.outlier_share, ""), grade(share, *th.outlier_share),
                            "share of corners rejected as gross misdetections (the rest weighted)"))
        checks.append(Check(f"{cam}: image corners covered", bool(s["corners_covered"]), "",
                            "target seen in every corner cell", "pass" if s["corners_covered"] else "warn",
                            "" if s["corners_covered"] else "add views with the board in the corners"))
        mono = metrics["cameras"][cam]["monotonic"]
        checks.append(Check(f"{cam}: distortion monotonic", bool(mono["ok"]), "",
                            "no fold inside the image", "pass" if mono["ok"] else "fail",
                            f"smallest outward step {mono['min_step_px']:.3g} px"))
    unseen = unobserved_regions(np.array(metrics["cameras"]["narrow"]["coverage"]["grid"]))
    return checks + _homography_checks(metrics["homography"], th, unseen)


def _homography_checks(h: dict[str, Any], th: ReportThresholds, unseen: list[str]) -> list[Check]:
    """The verdict's rows on the homography stage (``h``: metrics.json's ``homography``);
    ``unseen``: the parts of the narrow image where no corner was observed."""
    m = h["matching"]
    lo_pass, lo_warn = th.homography_min_inliers
    if m is None:  # boards only: the written homography is the extrinsics' plane, unchecked
        checks = [Check("homography: scene pairs", 0, "", ">= 1 (the SIFT cross-check)", "warn",
                        "none in the capture: the homography is the plane at the best depth from "
                        "the extrinsics, and nothing checks their rotation (add scene/ pairs, e.g. "
                        "extract --kind scene, for the SIFT cross-check)")]
    else:
        n = m["inliers"]
        checks = [
            Check("homography: SIFT inliers", n, "", _rule((lo_pass, lo_warn), "", True),
                  "pass" if n >= lo_pass else "warn" if n >= lo_warn else "fail",
                  f"of {m['matches']} matches over {len(m['pairs'])} scene pairs"),
            Check("homography: inlier transfer RMS", m["inlier_rms_px"], "px",
                  _rule(th.homography_inlier_rms_px, "px"),
                  grade(m["inlier_rms_px"], *th.homography_inlier_rms_px),
                  f"match noise sigma {m['noise_sigma_px']:.3g} px")]
    unc = h["mapping_uncertainty"]
    mu = unc["max_px"]
    parts = unc.get("parts", {})
    largest = max(parts, key=lambda k: parts[k]["max_px"]) if parts else ""
    of, written = unc["homography"], h["written"]["source"]
    whose = "calib.yaml's" if of == written else f"not calib.yaml's {written.replace('_', ' ')}"
    note = (f"1-sigma of the {of.replace('_', ' ')} homography ({whose}) over the whole narrow frame "
            f"(the detector's domain); largest part: {largest.replace('_', ' ')}")
    if unseen:
        note += (f"; the narrow camera never saw the target in its {', '.join(unseen)}: the "
                 "mapping there is extrapolated - capture boards there")
    checks.append(Check("mapping uncertainty (max over the narrow frame)", mu, "px",
                        _rule(th.mapping_uncertainty_max_px, "px"),
                        grade(mu, *th.mapping_uncertainty_max_px), note))
    if "depth_budget" in h:
        checks += _rig_checks(h, th)
    return checks


def _rig_checks(h: dict[str, Any], th: ReportThresholds) -> list[Check]:
    """The rows that need the extrinsics: the rotation check, the written homography's
    parallax over the depth range (the other candidate's reported), the baseline. Boards only
    (no SIFT fit): no rotation check and no other candidate."""
    checks = []
    if "sift_vs_extrinsics_plane" in h:
        d = h["sift_vs_extrinsics_plane"]["max_px"]
        checks.append(Check("SIFT H vs extrinsics-plane H (max)", d, "px",
                            _rule(th.sift_vs_extrinsics_plane_max_px, "px"),
                            grade(d, *th.sift_vs_extrinsics_plane_max_px),
                            "boards (extrinsics) and scene (SIFT) agree on the plane: the rotation check"))
    budget, written = h["depth_budget"], h["written"]
    zmin, zmax = budget["depth_range_m"]
    best = f"plane at the best depth, {written['plane_depth_m']:.1f} m from the extrinsics"
    if "plane" not in h:
        worst_w = budget[budget["source"]]["worst_px"]
        checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the written homography", worst_w, "px",
                            _rule(th.parallax_worst_px, "px"), grade(worst_w, *th.parallax_worst_px),
                            f"calib.yaml's: the {best} (no scene pairs); worst over the whole "
                            "narrow frame"))
        return [*checks, _baseline_check(h, th)]
    scene = f"scene plane at {h['plane']['distance_m']:.1f} m"
    if budget["source"] == PLANE_AT_BEST_DEPTH:
        what, other, other_key = best, "the SIFT homography", SIFT
        why = f"{scene}; not written: the plane at the best depth is no worse, the rotation check included"
    else:
        what, other = f"SIFT homography ({scene})", "the plane at the best depth"
        other_key = PLANE_AT_BEST_DEPTH
        why = (f"{best}; not written: with the rotation check ({written['rotation_check_px']:.3f} px) "
               "it is worse than the SIFT homography")
    worst_w = budget[budget["source"]]["worst_px"]
    checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the written homography", worst_w, "px",
                        _rule(th.parallax_worst_px, "px"), grade(worst_w, *th.parallax_worst_px),
                        f"calib.yaml's: the {what}; worst over the whole narrow frame"))
    checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with {other}", budget[other_key]["worst_px"], "px",
                        "reported", "info", why))
    return [*checks, _baseline_check(h, th)]


def _baseline_check(h: dict[str, Any], th: ReportThresholds) -> Check:
    e = h["wide_from_narrow"]
    base = _plausible("extrinsics: baseline", e["baseline_m"], th.baseline_m, "mm", 1000.0,
                      "implausible for a two-camera rig: check the target's size units")
    spread = (f"+- {e['std_translation_mm']:.2f} mm, rotation +- {e['std_rotation_deg']:.3f} "
              f"deg, {e['shared_instants']} shared views")
    return replace(base, note="; ".join(n for n in (base.note, spread) if n))


def overall_status(metrics: dict[str, Any]) -> str:
    return worst(c["status"] for c in metrics["checks"])


def with_verdict(cal: CalibrationFile, metrics: dict[str, Any]) -> CalibrationFile:
    """``cal`` with the run's verdict in its ``quality``: ``verdict`` (pass / warn / fail) and
    ``failed_checks`` (names), so that the file itself says whether it may be used."""
    failed = [c["name"] for c in metrics["checks"] if c["status"] == "fail"]
    return replace(cal, quality={**cal.quality, "verdict": overall_status(metrics),
                                 "failed_checks": failed})
