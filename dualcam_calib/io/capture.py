"""The capture-folder layout: loading and validating a recorded capture of the two-camera rig.

Layout (``<stem>`` is any file name; the same stem in both camera folders means the same
instant)::

    CAPTURE/
      rig.yaml                       # name, target (inline spec or relative path), model hints
      boards/narrow/<stem>.png|jpg   # calibration-target views
      boards/wide/<stem>.png|jpg
      scene/narrow/<stem>.png|jpg    # optional: synchronized pairs of a planar scene
      scene/wide/<stem>.png|jpg

Other files in the capture root are ignored, as are non-image files, hidden files and
sub-folders inside the image folders. Every layout problem is raised as a one-line
:class:`~dualcam_calib.errors.CaptureError` naming the file or folder; problems in the target
specification are raised as :class:`~dualcam_calib.errors.TargetError`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from PIL import Image, UnidentifiedImageError

from ..errors import CaptureError, TargetError
from ..geometry.camera import MODELS
from ..geometry.homography import depth_range_problem
from ..runtime.mapping import DEFAULT_DEPTH_RANGE_M
from .fileio import dump_yaml, load_yaml, path_component_problem
from .images import missing_image
from .targets import TargetSpec, load_target, target_from_dict, target_to_dict

CAMERAS: tuple[str, ...] = ("narrow", "wide")
LENS_MODELS: tuple[str, ...] = ("auto", *MODELS)
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")

RIG_FILE = "rig.yaml"
_RIG_KEYS = ("name", "target", "cameras", "depth_range_m")
_CAMERA_KEYS = ("model",)
_NO_IMAGES = "no images (.png, .jpg)"


@dataclass(frozen=True)
class CameraHint:
    """Per-camera hints from rig.yaml; ``model`` is one of :data:`LENS_MODELS`."""

    model: str = "auto"


@dataclass(frozen=True)
class RigConfig:
    """The parsed rig.yaml: rig name, calibration target, and a hint for every camera.

    ``cameras`` maps each name in :data:`CAMERAS` (in that order) to its :class:`CameraHint`;
    it is stored as a read-only mapping.
    """

    name: str
    target: TargetSpec
    cameras: Mapping[str, CameraHint]
    #: the depths (metres along the narrow axis) the detector's objects sit at; the written
    #: homography is the best single one over them
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", MappingProxyType(dict(self.cameras)))

    def __reduce__(self) -> tuple[Any, ...]:  # a read-only mapping does not pickle; its dict does
        return (RigConfig, (self.name, self.target, dict(self.cameras), self.depth_range_m))


@dataclass(frozen=True)
class ImagePair:
    """Two images taken at the same instant: ``narrow`` and ``wide`` share the file stem."""

    stem: str
    narrow: Path
    wide: Path


@dataclass(frozen=True)
class Capture:
    """A validated capture folder.

    ``boards`` maps each camera to its target-view image paths sorted by stem (the two cameras'
    stems need not match); ``scene`` holds the synchronized scene pairs sorted by stem.
    """

    root: Path
    rig: RigConfig
    boards: Mapping[str, tuple[Path, ...]]
    scene: tuple[ImagePair, ...]
    _sizes: dict[str, tuple[int, int]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        object.__setattr__(
            self, "boards", MappingProxyType({cam: tuple(p) for cam, p in self.boards.items()})
        )
        object.__setattr__(self, "scene", tuple(self.scene))

    def __reduce__(self) -> tuple[Any, ...]:  # as RigConfig's (image sizes are read again)
        return (Capture, (self.root, self.rig, dict(self.boards), self.scene))

    def board_stems(self, camera: str) -> tuple[str, ...]:
        """Stems of ``camera``'s board images, sorted."""
        _check_camera(camera)
        return tuple(p.stem for p in self.boards.get(camera, ()))

    def board_pairs(self) -> tuple[ImagePair, ...]:
        """Board views seen by both cameras (stem present in both folders), sorted by stem."""
        narrow = {p.stem: p for p in self.boards.get("narrow", ())}
        wide = {p.stem: p for p in self.boards.get("wide", ())}
        return tuple(ImagePair(s, narrow[s], wide[s]) for s in sorted(narrow.keys() & wide.keys()))

    def images(self, camera: str) -> tuple[Path, ...]:
        """All images of ``camera``: board views first, then scene images, each sorted by stem."""
        _check_camera(camera)
        scene = tuple(getattr(pair, camera) for pair in self.scene)
        return tuple(self.boards.get(camera, ())) + scene

    def image_size(self, camera: str) -> tuple[int, int]:
        """Image size of ``camera`` as (width, height) in pixels.

        Read lazily from the image headers (no pixel decoding) on the first call and cached.
        Every readable image of the camera (boards and scene) must have the same size; an
        unreadable one is left to the stage that reads it, which skips and reports it.
        """
        _check_camera(camera)
        cached = self._sizes.get(camera)
        if cached is not None:
            return cached
        paths = self.images(camera)
        if not paths:
            raise CaptureError(f"no images for camera '{camera}'", self.root)
        sizes: dict[Path, tuple[int, int]] = {}
        first_error: CaptureError | None = None
        for path in paths:
            try:
                sizes[path] = _read_size(path)
            except CaptureError as exc:
                first_error = first_error or exc
        if not sizes:
            raise CaptureError(f"no readable image for camera '{camera}' (first: "
                               f"{first_error.detail if first_error else '?'})",
                               first_error.path if first_error else self.root)
        reference, size = next(iter(sizes.items()))
        for path, other in sizes.items():
            if other != size:
                raise CaptureError(
                    f"image size {other[0]}x{other[1]} differs from {size[0]}x{size[1]} of "
                    f"{_rel(reference, self.root)}",
                    path,
                )
        self._sizes[camera] = size
        return size


def _check_camera(camera: str) -> None:
    if camera not in CAMERAS:
        raise CaptureError(f"unknown camera {camera!r} (expected one of {list(CAMERAS)})")


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _read_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header; any failure is a CaptureError naming ``path``."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise missing_image(path) from None
    except OSError as exc:
        raise CaptureError(f"unreadable image ({exc.strerror or exc.__class__.__name__})", path) from None
    if size == 0:
        raise CaptureError("unreadable image (empty file)", path)
    try:
        with Image.open(path) as im:
            width, height = im.size
    except UnidentifiedImageError:
        raise CaptureError("unreadable image (not a recognised image format)", path) from None
    except Exception as exc:  # PIL raises many types for bad files; all mean "unreadable"
        reason = f"{exc.__class__.__name__}: {exc}".replace("\n", " ")
        raise CaptureError(f"unreadable image ({reason})", path) from None
    if width <= 0 or height <= 0:
        raise CaptureError(f"unreadable image (size {width}x{height})", path)
    return int(width), int(height)


def _keys(data: Mapping[Any, Any]) -> list[str]:
    return sorted(str(k) for k in data)


def _parse_cameras(data: Any, path: Path) -> dict[str, CameraHint]:
    if not isinstance(data, dict):
        raise CaptureError(f"'cameras' must be a mapping, got {type(data).__name__}", path)
    unknown = sorted(str(k) for k in data if k not in CAMERAS)
    if unknown:
        raise CaptureError(
            f"unknown camera(s) {unknown} in 'cameras' (allowed: {list(CAMERAS)})", path
        )
    hints: dict[str, CameraHint] = {}
    for cam in CAMERAS:
        block = data.get(cam, {})
        if not isinstance(block, dict):
            raise CaptureError(
                f"'cameras.{cam}' must be a mapping, got {type(block).__name__}", path
            )
        unknown = sorted(str(k) for k in block if k not in _CAMERA_KEYS)
        if unknown:
            raise CaptureError(
                f"unknown key(s) {unknown} in 'cameras.{cam}' (allowed: {list(_CAMERA_KEYS)})",
                path,
            )
        model = block.get("model", "auto")
        if not isinstance(model, str) or model not in LENS_MODELS:
            raise CaptureError(
                f"'cameras.{cam}.model' must be one of {list(LENS_MODELS)}, got {model!r}", path
            )
        hints[cam] = CameraHint(model=model)
    return hints


def _parse_target(data: Any, path: Path) -> TargetSpec:
    if isinstance(data, str):
        if not data.strip():
            raise TargetError("'target' path is empty", path)
        target_path = Path(data).expanduser()
        if not target_path.is_absolute():
            target_path = path.parent / target_path
        return load_target(target_path)
    return target_from_dict(data, path)


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig.yaml file.

    Keys: ``name`` (non-empty string), ``target`` (inline target mapping, or a path to a target
    YAML file relative to rig.yaml's folder) and optional ``cameras`` (per-camera ``model``
    hints, default ``auto``) and ``depth_range_m`` (``[min, max]`` metres, default 20-200). Layout
    problems raise CaptureError, target problems TargetError.
    """
    path = Path(path)
    data = load_yaml(path, CaptureError)
    if not isinstance(data, dict):
        kind = "empty" if data is None else type(data).__name__
        raise CaptureError(f"rig.yaml must be a mapping with keys {list(_RIG_KEYS)}, got {kind}",
                           path)
    unknown = sorted(str(k) for k in data if k not in _RIG_KEYS)
    if unknown:
        raise CaptureError(f"unknown key(s) {unknown} (allowed: {list(_RIG_KEYS)})", path)
    missing = [k for k in ("name", "target") if k not in data]
    if missing:
        raise CaptureError(f"missing key(s) {missing}", path)
    name = data["name"]
    if problem := path_component_problem(name):
        # the name becomes outputs/<name>/: a calibration tool must never write elsewhere
        raise CaptureError(f"'name' {problem}", path)
    target = _parse_target(data["target"], path)
    cameras = _parse_cameras(data["cameras"], path) if "cameras" in data else {
        cam: CameraHint() for cam in CAMERAS
    }
    depth_range = DEFAULT_DEPTH_RANGE_M
    if "depth_range_m" in data:
        dr = data["depth_range_m"]
        if not (isinstance(dr, list) and len(dr) == 2) or depth_range_problem(*dr):
            raise CaptureError(f"'depth_range_m' must be [min, max] in metres with 0 < min < max, "
                               f"got {dr!r}", path)
        depth_range = (float(dr[0]), float(dr[1]))
    return RigConfig(name=name, target=target, cameras=cameras, depth_range_m=depth_range)


def rig_to_text(rig: RigConfig) -> str:
    """rig.yaml's text for ``rig`` (the target inline, so the capture stands alone)."""
    data: dict[str, Any] = {"name": rig.name, "target": target_to_dict(rig.target),
                            "cameras": {c: {"model": h.model} for c, h in rig.cameras.items()}}
    if tuple(rig.depth_range_m) != tuple(DEFAULT_DEPTH_RANGE_M):
        data["depth_range_m"] = [float(v) for v in rig.depth_range_m]
    return dump_yaml(data)


def scan_images(folder: Path) -> dict[str, Path]:
    """Images in ``folder`` keyed by stem, sorted by stem; hidden/non-image entries ignored."""
    found: dict[str, Path] = {}
    try:
        entries = sorted(folder.iterdir(), key=lambda p: p.name)
    except OSError as exc:
        raise CaptureError(f"cannot list folder ({exc.__class__.__name__})", folder) from None
    for entry in entries:
        if entry.name.startswith(".") or entry.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if not entry.is_file() and not (entry.is_symlink() and not entry.exists()):
            continue  # a folder; a dangling link is an image the stages skip and report
        if entry.stem in found:
            raise CaptureError(
                f"stem '{entry.stem}' appears twice ({found[entry.stem].name} and {entry.name})",
                entry,
            )
        found[entry.stem] = entry
    return {stem: found[stem] for stem in sorted(found)}


def folder_image_size(folder: Path) -> tuple[tuple[int, int], Path] | None:
    """The image size of a capture folder's first readable image and that image, or None
    (no folder, no readable image)."""
    if not folder.is_dir():
        return None
    for path in scan_images(folder).values():
        try:
            return _read_size(path), path
        except CaptureError:
            continue
    return None


def _require_dir(folder: Path) -> None:
    if not folder.exists():
        raise CaptureError("missing folder", folder)
    if not folder.is_dir():
        raise CaptureError("not a folder", folder)


def _load_boards(root: Path, required: tuple[str, ...]) -> dict[str, tuple[Path, ...]]:
    boards_dir = root / "boards"
    if required and not boards_dir.exists():
        raise CaptureError("missing folder (expected boards/" + " and boards/".join(required) + ")",
                           boards_dir)
    boards: dict[str, tuple[Path, ...]] = {}
    for cam in CAMERAS:
        folder = boards_dir / cam
        if cam not in required and not folder.is_dir():
            boards[cam] = ()
            continue
        _require_dir(folder)
        images = tuple(scan_images(folder).values())
        if cam in required and not images:
            raise CaptureError(_NO_IMAGES, folder)
        boards[cam] = images
    return boards


def _load_scene(root: Path, required: bool) -> tuple[ImagePair, ...]:
    scene_dir = root / "scene"
    if not scene_dir.exists():
        if required:
            raise CaptureError("missing folder (expected scene/narrow and scene/wide)", scene_dir)
        return ()
    _require_dir(scene_dir)
    folders = {cam: scene_dir / cam for cam in CAMERAS}
    for folder in folders.values():
        _require_dir(folder)
    images = {cam: scan_images(folder) for cam, folder in folders.items()}
    for cam, other in (("narrow", "wide"), ("wide", "narrow")):
        for stem, path in images[cam].items():
            if stem not in images[other]:
                raise CaptureError(f"scene stem '{stem}' has no partner in scene/{other}", path)
    if required and not images["narrow"]:
        raise CaptureError(_NO_IMAGES, folders["narrow"])
    return tuple(
        ImagePair(stem, path, images["wide"][stem]) for stem, path in images["narrow"].items()
    )


def load_capture(
    root: str | Path, require_boards: bool | tuple[str, ...] = True, require_scene: bool = False
) -> Capture:
    """Load and validate a capture folder (see the module docstring for the layout).

    ``require_boards``: boards/narrow and boards/wide must exist and hold images (or only the
    cameras named, e.g. ``("narrow",)`` to calibrate one camera alone; otherwise missing board
    folders give empty lists). ``require_scene``: scene/ must exist with at least one pair
    (otherwise it is optional, but if present both camera folders must exist). Image sizes are
    checked lazily by :meth:`Capture.image_size`.
    """
    root = Path(root)
    if not root.exists():
        raise CaptureError("capture folder not found", root)
    if not root.is_dir():
        raise CaptureError("capture root is not a folder", root)
    rig_path = root / RIG_FILE
    if not rig_path.exists():
        raise CaptureError("missing rig.yaml (see the capture layout in README.md)", rig_path)
    if not rig_path.is_file():
        raise CaptureError("rig.yaml is not a file", rig_path)
    rig = load_rig(rig_path)
    required = CAMERAS if require_boards is True else tuple(require_boards or ())
    for cam in required:
        _check_camera(cam)
    boards = _load_boards(root, required)
    scene = _load_scene(root, require_scene)
    return Capture(root=root, rig=rig, boards=boards, scene=scene)


def describe(capture: Capture) -> dict[str, Any]:
    """Plain data summarising a capture (validates image sizes; ``None`` if a camera has none)."""
    cameras: dict[str, Any] = {}
    for cam in CAMERAS:
        size = list(capture.image_size(cam)) if capture.images(cam) else None
        cameras[cam] = {
            "model_hint": capture.rig.cameras[cam].model,
            "image_size": size,
            "board_images": len(capture.boards.get(cam, ())),
        }
    return {
        "name": capture.rig.name,
        "target": target_to_dict(capture.rig.target),
        "cameras": cameras,
        "board_pairs": len(capture.board_pairs()),
        "scene_pairs": len(capture.scene),
    }
