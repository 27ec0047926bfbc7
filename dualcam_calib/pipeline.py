"""Whole stages in order over a capture: the functions the CLI calls.

Each stage takes plain inputs and returns its result dataclass; writing files is left to the
caller (the CLI), which is what keeps the stages testable without a file system.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .capture import Capture
from .detect import Detection, detect_images
from .errors import CalibrationError
from .intrinsics import (
    IntrinsicsOptions,
    IntrinsicsResult,
    JointRefinement,
    calibrate_intrinsics,
    refine_jointly,
)


def detect_boards(capture: Capture, camera: str, cache_dir: Path | None,
                  progress: Callable[[Path, bool], None] | None = None) -> list[Detection]:
    """Detect the rig's target in every board image of ``camera``."""
    return detect_images(capture.boards[camera], capture.rig.target, cache_dir,
                         progress=progress)


def run_intrinsics(capture: Capture, camera: str, cache_dir: Path | None,
                   progress: Callable[[Path, bool], None] | None = None,
                   options: IntrinsicsOptions | None = None) -> IntrinsicsResult:
    """Detection and intrinsic calibration of one camera; the model hint of rig.yaml is obeyed."""
    if camera not in capture.boards or not capture.boards[camera]:
        raise CalibrationError(f"no board images for camera '{camera}'", capture.root)
    size = capture.image_size(camera)
    dets = detect_boards(capture, camera, cache_dir, progress)
    hint = capture.rig.cameras[camera].model
    opt = options or IntrinsicsOptions(model=hint)
    try:
        return calibrate_intrinsics(dets, size, opt)
    except CalibrationError as exc:
        raise CalibrationError(f"{camera}: {exc.detail}", capture.root / "boards" / camera) from None


def run_rig_intrinsics(capture: Capture, cache_dir: Path | None,
                       progress: Callable[[str, Path, bool], None] | None = None,
                       models: dict[str, str] | None = None, joint: bool = True,
                       ) -> tuple[dict[str, IntrinsicsResult], JointRefinement | None]:
    """Both cameras' intrinsics; refined jointly through the rig when boards are shared.

    ``progress(camera, path, cached)`` reports detection. ``models`` overrides rig.yaml's hints.
    """
    results = {}
    for cam in ("narrow", "wide"):
        model = (models or {}).get(cam) or capture.rig.cameras[cam].model
        cb = (lambda p, c, cam=cam: progress(cam, p, c)) if progress is not None else None
        results[cam] = run_intrinsics(capture, cam, cache_dir, cb, IntrinsicsOptions(model=model))
    info = None
    if joint:
        out = refine_jointly(results["narrow"], results["wide"])
        if out is not None:
            results = {"narrow": out[0], "wide": out[1]}
            info = out[2]
    return results, info
