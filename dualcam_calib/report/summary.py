"""The terminal summary of a calibration, from its metrics data alone (as the report is)."""

from __future__ import annotations

from typing import Any


def summary_rows(metrics: dict[str, Any]) -> list[tuple[str, str]]:
    """(stage, result) rows of ``calibrate``'s summary table, from ``metrics.json`` data."""
    rows = []
    for cam in ("narrow", "wide"):
        s = metrics["cameras"][cam]["camera"]
        cv = (s.get("cross_validation") or {}).get("uncertainty_rms_px")
        halves = f", halves {cv:.4f}" if cv is not None else ""
        rows.append((f"{cam} intrinsics",
                     f"{s['model']}, rms {s['rms_px']:.4f} px, uncertainty "
                     f"{s['projection_uncertainty_rms_px']:.4f} px, {s['projection_uncertainty_source']} "
                     f"(propagated {s['propagated_uncertainty_rms_px']:.4f}{halves}), "
                     f"{s['views_used']} of {s['views_total']} views used"))
    if (board := board_line(metrics)) is not None:
        rows.append(("board", board))
    h = metrics["homography"]
    q = metrics["calibration"]["quality"]
    if (e := h.get("wide_from_narrow")) is not None:
        rows.append(("extrinsics", f"baseline {1000 * e['baseline_m']:.2f} mm from "
                     f"{e['shared_instants']} shared board views"))
    sift = (f"{q['homography_inliers']} inliers, rms {q['homography_inlier_rms_px']:.3f} px"
            if "homography_inliers" in q else "no scene pairs (boards only): no SIFT fit")
    rows.append(("homography", f"{sift}, mapping uncertainty {q['mapping_uncertainty_rms_px']:.4f} px"))
    if "plane_distance_m" in q:
        rows.append(("scene plane", f"{q['plane_distance_m']:.1f} m (the SIFT homography's, "
                     "through the extrinsics)"))
    w = h["written"]
    worst = ""
    if w["worst_px_plane_at_best_depth"] is not None:
        z0, z1 = w["depth_range_m"]
        sift = f", SIFT {w['worst_px_sift']:.3f} px" if w["worst_px_sift"] is not None else ""
        worst = (f"; worst over {z0:g}-{z1:g} m: written {w['worst_px_written']:.3f} px{sift}, "
                 f"plane at best depth {w['worst_px_plane_at_best_depth']:.3f} px")
    rows.append(("H written", f"{w['source']}{worst}"))
    rows.append(("R0", "bbox " + " ".join(f"{v:.1f}" for v in metrics["calibration"]["R0"]["bbox_px"])))
    return rows


def board_line(metrics: dict[str, Any]) -> str | None:
    """"board sags 2.30 +- 0.10 mm at its centre" (or "flat: ..."), None in older metrics."""
    sag = metrics.get("board_sag_mm")
    if sag is None:
        return None
    if not sag["kept"]:
        return "flat (modelled as a plane: bending it predicts no held-out view better)"
    return (f"board sags {sag['centre_mm']:.2f} +- {sag['centre_std_mm']:.2f} mm at its centre "
            f"(parabolas {sag['sag_mm'][0]:+.2f}, {sag['sag_mm'][1]:+.2f} mm), solved with the cameras")
