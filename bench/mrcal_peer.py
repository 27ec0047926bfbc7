"""mrcal as a benchmark peer: the same corner detections, solved by ``mrcal-calibrate-cameras``.

mrcal is never imported here, nor a dependency of the package: Debian's ``mrcal`` and
``python3-mrcal`` (2.2 on bookworm) install for the system ``/usr/bin/python3``, so mrcal runs
in subprocesses. :func:`available` says whether it can; callers skip cleanly when not.

The corners are written in mrcal's ``corners.vnl`` format (``# filename x y level``): per image
every corner of the full inner grid in row-major order (x fastest; ChArUco id = row * nx + col,
which is OpenCV's order), missing ones as ``- - -``, level 0 (full resolution, weight 1). The
``.cameramodel`` output is a Python literal; :func:`read_cameramodel` parses it with ``ast``.
``LENSMODEL_OPENCV8`` intrinsics are ``fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6``, OpenCV's order and
pixel convention, so they map one to one onto our ``opencv-rational`` model. For any model,
:func:`projection_diff` projects given rays with mrcal itself and fits the rotation there.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from dualcam_calib.geometry.camera import CameraModel

SYSTEM_PYTHON = "/usr/bin/python3"
TOOL = "mrcal-calibrate-cameras"
#: The tool as it is, except that its last step, the "valid-intrinsics region" (a contour drawn
#: from the projection uncertainty, for display), is skipped when it fails: on our narrow
#: camera's partial views mrcal 2.2's uncertainty factorisation fails ("Cannot compute the
#: uncertainty: factorization computation failed") after a converged solve, and the tool then
#: writes no model at all.
#: The tool also starts the distortion terms its seed lacks at unseeded ``np.random`` values
#: (``expand_intrinsics``), so that two runs on the same corners can converge differently (on
#: rig 303's narrow camera: 0.043 px in one run, 0.94 px in the next); the seed is fixed here.
_RUN_TOOL = """
import sys
import numpy
numpy.random.seed(int(sys.argv.pop(1)))
import mrcal.calibration as c
_region = c._compute_valid_intrinsics_region
def _guarded(*a, **k):
    try:
        return _region(*a, **k)
    except Exception as exc:
        print("valid-intrinsics region skipped: " + str(exc), file=sys.stderr)
        return None
c._compute_valid_intrinsics_region = _guarded
tool = sys.argv[1]
sys.argv = sys.argv[1:]
exec(compile(open(tool).read(), tool, "exec"))
"""


def available() -> str | None:
    """mrcal's version when the tool and the module are there, else None."""
    if shutil.which(TOOL) is None or not Path(SYSTEM_PYTHON).exists():
        return None
    try:
        out = subprocess.run([SYSTEM_PYTHON, "-c", "import mrcal"], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    try:  # mrcal has no __version__; Debian's package knows it
        ver = subprocess.run(["dpkg-query", "-W", "-f", "${Version}", "python3-mrcal"],
                             capture_output=True, text=True, timeout=60).stdout.strip()
    except OSError:
        ver = ""
    return ver or "unknown version"


def write_corners_vnl(path: Path, views: list[tuple[Path, np.ndarray, np.ndarray]],
                      grid: tuple[int, int]) -> None:
    """``views``: (image path, ids (N,), pixels (N, 2)) per image; ``grid`` = (nx, ny) inner corners."""
    nx, ny = grid
    lines = ["# filename x y level"]
    for image, ids, pixels in views:
        full = np.full((nx * ny, 2), np.nan)
        full[np.asarray(ids, dtype=np.int64)] = pixels
        name = str(Path(image).resolve())
        for x, y in full:
            lines.append(f"{name} - - -" if not np.isfinite(x) else f"{name} {x:.6f} {y:.6f} 0")
    path.write_text("\n".join(lines) + "\n")


def read_cameramodel(path: Path) -> dict:
    """The ``.cameramodel`` file (a Python literal with comments) as a dict."""
    return ast.literal_eval(path.read_text())


def calibrate(views: list[tuple[Path, np.ndarray, np.ndarray]], grid: tuple[int, int],
              spacing_m: float, image_size: tuple[int, int], lensmodel: str, focal_px: float,
              workdir: Path, seed: int = 0) -> dict:
    """Run ``mrcal-calibrate-cameras`` on one camera's corners; the model dict plus timing.

    mrcal's defaults otherwise (outlier rejection, regularisation, board warp solved): what a
    user of the tool gets. ``seed`` seeds numpy's global generator in the tool's process (see
    ``_RUN_TOOL``).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    vnl = workdir / "corners.vnl"
    write_corners_vnl(vnl, views, grid)
    folder = Path(views[0][0]).resolve().parent
    suffix = Path(views[0][0]).suffix
    args = [SYSTEM_PYTHON, "-c", _RUN_TOOL, str(seed), shutil.which(TOOL) or TOOL,
            "--corners-cache", str(vnl), "--lensmodel", lensmodel,
            "--focal", f"{focal_px:.3f}", "--object-spacing", str(spacing_m),
            "--object-width-n", str(grid[0]), "--object-height-n", str(grid[1]),
            "--imagersize", str(image_size[0]), str(image_size[1]), "--outdir", str(workdir),
            f"{folder}/*{suffix}"]
    t0 = time.perf_counter()
    out = subprocess.run(args, capture_output=True, text=True, cwd=workdir)
    secs = time.perf_counter() - t0
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"{TOOL} failed: {' | '.join(tail)}")
    model = read_cameramodel(workdir / "camera-0.cameramodel")
    rms = [ln for ln in (out.stdout + out.stderr).splitlines()
           if ln.startswith(("RMS", "Noutliers", "valid-intrinsics"))]
    return {"model": model, "seconds": secs, "log": rms, "path": workdir / "camera-0.cameramodel"}


def as_camera_model(model: dict) -> CameraModel | None:
    """Our CameraModel for a LENSMODEL_OPENCV8 (or 4/5) model; None for the others."""
    lens, p = model["lensmodel"], np.asarray(model["intrinsics"], dtype=np.float64)
    w, h = (int(v) for v in model["imagersize"])
    K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
    if lens == "LENSMODEL_OPENCV8":
        return CameraModel("opencv-rational", w, h, K, p[4:12])
    if lens in ("LENSMODEL_OPENCV4", "LENSMODEL_OPENCV5"):
        d = np.zeros(5)
        d[: p.size - 4] = p[4:]
        return CameraModel("opencv-radtan", w, h, K, d)
    return None


_DIFF = """
import sys
import numpy as np
import mrcal
m = mrcal.cameramodel(sys.argv[1])
rays, px = np.load(sys.argv[2]), np.load(sys.argv[3])
lens, intr = m.intrinsics()

def resid(r):
    return (mrcal.project(np.ascontiguousarray(rays @ mrcal.R_from_r(r).T), lens, intr) - px).ravel()

# Gauss-Newton over the rotation vector, numerical Jacobian (3 parameters)
r = np.zeros(3)
for _ in range(30):
    f = resid(r)
    J = np.stack([(resid(r + e) - resid(r - e)) / 2e-7 for e in np.eye(3) * 1e-7], axis=1)
    step = np.linalg.lstsq(J, -f, rcond=None)[0]
    r = r + step
    if np.abs(step).max() < 1e-13:
        break
np.save(sys.argv[4], resid(r).reshape(-1, 2))
"""


def projection_diff(model_path: Path, rays: np.ndarray, pixels: np.ndarray, workdir: Path
                    ) -> np.ndarray:
    """mrcal's projection of ``rays`` (N, 3) minus ``pixels`` (N, 2), after the best-fit rotation.

    The rays are the true camera's for ``pixels``, so only mrcal's forward projection is used:
    an OPENCV8 model fitted to a 125 deg fisheye is not invertible everywhere, and its
    unprojection (mrcal's or ours) then picks one of several rays.
    """
    paths = [workdir / f"{k}.npy" for k in ("rays", "pixels", "diff")]
    np.save(paths[0], np.asarray(rays, dtype=np.float64))
    np.save(paths[1], np.asarray(pixels, dtype=np.float64))
    out = subprocess.run([SYSTEM_PYTHON, "-c", _DIFF, str(model_path), *map(str, paths)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"mrcal projection failed: {out.stderr.strip().splitlines()[-1:]}")
    return np.load(paths[2])
