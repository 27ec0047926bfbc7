"""``calib.yaml``, schema ``dualcam-calib/1``: the file the detector runtime loads.

The file is YAML, written in a deliberately regular form: block mappings, one key per line,
and every value a JSON value (numbers, quoted strings, ``[...]`` lists, ``{...}`` maps). Any
YAML parser reads it, and so does :func:`parse_text` here with the standard library only, which
is what lets the runtime load it with numpy alone installed (no PyYAML, no OpenCV). Reading
is strict: an unknown schema, a missing or unknown key, a wrong shape, a NaN or a singular
homography is a :class:`SchemaError` naming the file and the key, never a silent default.

Keys (a public contract)::

    schema: "dualcam-calib/1"
    rig: name
    created_utc: ISO 8601
    generator: "dualcam-calib <version>"
    cameras: {narrow: camera block, wide: camera block}
    H_wide_from_narrow: 3x3          # ideal narrow px -> ideal wide px
    R0: {polygon_px: [[x, y], ...], bbox_px: [x0, y0, x1, y1]}   # distorted wide frame
    fusion: {zeta: 0.5}
    wide_from_narrow: {R: 3x3, t_m: [x, y, z]}   # when extrinsics were solved
    depth_range_m: [20.0, 200.0]                 # optional: the objects' depths (runtime clamp)
    quality: {...}                               # headline numbers of the report

``H_wide_from_narrow`` is the homography the runtime maps with when it is given no depth: with
extrinsics, the plane-induced homography at the depth that minimises the worst mapping error
over ``depth_range_m`` (``quality.homography_source: plane_at_best_depth``), else the SIFT
homography of the scene pairs (``sift``). ``depth_range_m`` (absent in files before it: the
default 20-200 m applies) bounds the depths the runtime derives from object sizes.

A camera block is ``{model, image_size: {width, height}, camera_matrix, distortion, rms_px,
...}`` (``model`` one of :data:`..geometry.camera.MODELS`, ``distortion`` its coefficients in
OpenCV's order); keys beyond those are carried as the camera's extra data.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CameraModelError, DualcamError, InputError, SchemaError
from ..geometry.camera import CameraModel
from ..geometry.homography import check_homography, depth_range_problem
from ..geometry.polygon import Region
from .fusion import DEFAULT_ZETA, zeta_problem

SCHEMA = "dualcam-calib/1"
REQUIRED_KEYS = ("schema", "rig", "created_utc", "generator", "cameras", "H_wide_from_narrow", "R0",
                 "fusion")
OPTIONAL_KEYS = ("wide_from_narrow", "depth_range_m", "quality")
_CAMERA_KEYS = ("model", "image_size", "camera_matrix", "distortion", "rms_px")
#: what a camera block may hold beyond those: the headline numbers calibrate writes there
CAMERA_EXTRA_KEYS = ("heldout_rms_px", "projection_uncertainty_rms_px", "views_used", "outlier_share")
#: ``quality.verdict``: the calibration's own verdict (files before it have none)
VERDICTS = ("pass", "warn", "fail")


# ------------------------------------------------------------------ the reader's limits
# Every bound the reader puts on a file, in one place (a reader in another language mirrors
# these): a file beyond one is refused with one line before any work that grows with it, so no
# calib.yaml can exhaust the machine. What the writer produces is far inside each.
#
# 1. Only a regular file (not a folder, FIFO or device), checked with os.stat before opening,
#    and opened non-blocking; at most MAX_FILE_BYTES (a calib.yaml is ~5 KB, R0's polygon
#    most of it).
# 2. No YAML anchors or aliases (the writer uses none; each alias can double what a reader
#    walks).
# 3. Mappings and lists nested at most MAX_NESTING deep (the writer's deepest is 3:
#    R0.polygon_px[i][j]); checked without recursion.
# 4. Integers within +-MAX_INT; one spelled with more digits than that needs is never converted
#    (Python's int() of thousands of digits is slow, and refused beyond 4300).
# 5. Image sizes the lens models make sense for: each side <= MAX_IMAGE_SIDE_PX, and
#    width * height <= MAX_IMAGE_PIXELS (the lookup table and R0 grow with the pixels).
MAX_FILE_BYTES = 2 * 1024 * 1024
MAX_NESTING = 16
MAX_INT = 2**63
MAX_IMAGE_SIDE_PX = 65536
MAX_IMAGE_PIXELS = 2**28  # 268 Mpx, e.g. 16384 x 16384: above any sensor these models describe

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_BRACKETS = re.compile(r"[\[\]{}]")


class BeyondLimitsError(SchemaError):
    """A file beyond the reader's limits: refused as it is, never handed to another parser."""


def nesting_problem(text: str) -> str:
    """Why JSON ``text`` nests too deep, or "" (a linear scan: json.loads recurses)."""
    depth = deepest = 0
    for b in _BRACKETS.findall(_STRING.sub('""', text)):
        depth += 1 if b in "[{" else -1
        deepest = max(deepest, depth)
        if deepest > MAX_NESTING:
            return f"nested deeper than {MAX_NESTING} levels"
    return ""


def _parse_int(digits: str) -> int:
    """JSON's integers, those with more digits than :data:`MAX_INT` has left unconverted: any
    value beyond MAX_INT stands for them (refused as out of range)."""
    return int(digits) if len(digits.lstrip("-")) <= 19 else MAX_INT + 1


def image_size_problem(width: Any, height: Any) -> str:
    """Why an image size is beyond what the reader accepts, or "" (types are the camera's check)."""
    if isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0:
        if max(width, height) > MAX_IMAGE_SIDE_PX:
            return (f"image_size {width}x{height} is larger than {MAX_IMAGE_SIDE_PX} px a side")
        if width * height > MAX_IMAGE_PIXELS:
            return (f"image_size {width}x{height} has more than {MAX_IMAGE_PIXELS} pixels")
    return ""


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a file"


# ------------------------------------------------------------------ text form
def plain_data(value: Any, non_finite: str = "error") -> Any:
    """Plain JSON-able data: numpy scalars and arrays become floats, ints and lists.

    A non-finite float is refused (``non_finite="error"``: the calibration file never holds
    one) or written as None (``"null"``: JSON has no NaN, e.g. for report data).
    """
    if isinstance(value, dict):
        return {str(k): plain_data(v, non_finite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_data(v, non_finite) for v in value]
    if isinstance(value, np.ndarray):
        return plain_data(value.tolist(), non_finite)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            if non_finite == "null":
                return None
            raise SchemaError(f"refusing to write a non-finite number ({v})")
        return v
    if value is None or isinstance(value, str):
        return value
    raise SchemaError(f"cannot write a value of type {type(value).__name__}")


def _json(value: Any) -> str:
    """JSON text of plain data, with every float spelled as a YAML 1.1 float too.

    ``json.dumps(5e-05)`` gives ``5e-05``, which YAML 1.1 (PyYAML) reads as a string: a
    mantissa without a dot gets ``.0`` (``5.0e-05``), which both read as the same float.
    """
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return json.dumps(value)
    if isinstance(value, float):
        r = repr(value)
        if "e" in r and "." not in r.split("e")[0]:
            mantissa, exponent = r.split("e")
            r = f"{mantissa}.0e{exponent}"
        return r
    if isinstance(value, list):
        return "[" + ", ".join(_json(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_json(v)}" for k, v in value.items()) + "}"
    raise SchemaError(f"cannot write a value of type {type(value).__name__}")


def _is_leaf(value: Any) -> bool:
    """Written on one line as JSON: scalars, lists, and mappings of scalars (e.g. image_size)."""
    if not isinstance(value, dict):
        return True
    return len(value) <= 4 and all(not isinstance(v, (dict, list)) for v in value.values())


def dump_text(data: dict[str, Any]) -> str:
    """The regular YAML form described in the module docstring."""
    lines: list[str] = []

    def emit(mapping: dict[str, Any], indent: int) -> None:
        for key, value in mapping.items():
            if not key.replace("_", "").replace("-", "").isalnum():
                raise SchemaError(f"key {key!r} is not a plain name")
            if _is_leaf(value):
                lines.append(f"{' ' * indent}{key}: {_json(value)}")
            else:
                lines.append(f"{' ' * indent}{key}:")
                emit(value, indent + 2)

    emit(plain_data(data), 0)
    return "\n".join(lines) + "\n"


def parse_text(text: str, source: str | Path | None = None) -> dict[str, Any]:
    """Parse the regular form (standard library only); anything else is a SchemaError."""
    root: dict[str, Any] = {}
    stack: list[tuple[int, dict[str, Any]]] = [(-1, root)]
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        indent = len(raw) - len(raw.lstrip(" "))
        line = raw.strip()
        key, sep, rest = line.partition(":")
        if not sep or not key or not key.replace("_", "").replace("-", "").isalnum():
            raise SchemaError(f"line {lineno}: expected 'key: value', got {line[:40]!r}", source)
        while stack and indent <= stack[-1][0]:
            stack.pop()
        if not stack:
            raise SchemaError(f"line {lineno}: bad indentation", source)
        parent = stack[-1][1]
        if key in parent:
            raise SchemaError(f"line {lineno}: key {key!r} appears twice", source)
        rest = rest.strip()
        if not rest:
            child: dict[str, Any] = {}
            parent[key] = child
            stack.append((indent, child))
            continue
        if problem := nesting_problem(rest):
            raise BeyondLimitsError(f"line {lineno}: value of {key!r} is {problem}", source)
        try:
            parent[key] = json.loads(rest, parse_constant=_reject_constant, parse_int=_parse_int)
        except (json.JSONDecodeError, ValueError) as exc:
            raise SchemaError(f"line {lineno}: value of {key!r} is not valid ({exc})", source) from None
    return root


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


# ------------------------------------------------------------------ the model
@dataclass(frozen=True, eq=False)
class CalibrationFile:
    """The content of ``calib.yaml``."""

    rig: str
    created_utc: str
    generator: str
    narrow: CameraModel
    wide: CameraModel
    H_wide_from_narrow: np.ndarray
    region: Region
    zeta: float = DEFAULT_ZETA
    R_wide_from_narrow: np.ndarray | None = None
    t_wide_from_narrow_m: np.ndarray | None = None
    camera_extra: dict[str, dict[str, Any]] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)
    depth_range_m: tuple[float, float] | None = None

    def to_data(self) -> dict[str, Any]:
        cams = {}
        for name, cam in (("narrow", self.narrow), ("wide", self.wide)):
            block = cam.to_dict()
            extra = dict(self.camera_extra.get(name, {}))
            block["rms_px"] = extra.pop("rms_px", None)
            block.update(extra)
            cams[name] = block
        data: dict[str, Any] = {
            "schema": SCHEMA, "rig": self.rig, "created_utc": self.created_utc,
            "generator": self.generator, "cameras": cams,
            "H_wide_from_narrow": self.H_wide_from_narrow,
            "R0": self.region.to_dict(), "fusion": {"zeta": float(self.zeta)},
        }
        if self.R_wide_from_narrow is not None and self.t_wide_from_narrow_m is not None:
            data["wide_from_narrow"] = {"R": self.R_wide_from_narrow, "t_m": self.t_wide_from_narrow_m}
        if self.depth_range_m is not None:
            data["depth_range_m"] = [float(v) for v in self.depth_range_m]
        if self.quality:
            data["quality"] = self.quality
        return plain_data(data)

    def dumps(self) -> str:
        return dump_text(self.to_data())


def _matrix(value: Any, shape: tuple[int, ...], key: str, source: Any) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise SchemaError(f"{key} must be numbers of shape {shape}", source) from None
    if arr.shape != shape:
        raise SchemaError(f"{key} must have shape {shape}, got {arr.shape}", source)
    if not np.all(np.isfinite(arr)):
        raise SchemaError(f"{key} contains NaN or infinity", source)
    return arr


def _camera(data: Any, name: str, source: Any) -> tuple[CameraModel, dict[str, Any]]:
    if not isinstance(data, dict):
        raise SchemaError(f"cameras.{name} must be a mapping", source)
    missing = [k for k in _CAMERA_KEYS if k not in data]
    if missing:
        raise SchemaError(f"cameras.{name} is missing {missing}", source)
    unknown = sorted(set(data) - set(_CAMERA_KEYS) - set(CAMERA_EXTRA_KEYS))
    if unknown:
        raise SchemaError(f"cameras.{name} has unknown key(s) {unknown}", source)
    size = data["image_size"]
    if isinstance(size, dict) and (problem := image_size_problem(size.get("width"), size.get("height"))):
        raise SchemaError(f"cameras.{name}.{problem}", source)
    for k in ("camera_matrix", "distortion"):
        arr = np.array(data[k], dtype=object)
        if arr.size and any(isinstance(v, float) and not math.isfinite(v) for v in arr.ravel()):
            raise SchemaError(f"cameras.{name}.{k} contains NaN or infinity", source)
    try:
        cam = CameraModel.from_dict(data)
    except CameraModelError as exc:
        raise SchemaError(f"cameras.{name}: {exc.detail}", source) from None
    rms = data["rms_px"]
    if rms is not None and (isinstance(rms, bool) or not isinstance(rms, (int, float))
                            or not math.isfinite(rms) or rms < 0):
        raise SchemaError(f"cameras.{name}.rms_px must be a non-negative number", source)
    extra = {k: v for k, v in data.items() if k not in ("model", "image_size", "camera_matrix",
                                                         "distortion")}
    return cam, extra


def _check_plain(value: Any, key: str, source: Any) -> None:
    """Plain data only: string keys, finite numbers, strings, booleans, None, lists, mappings,
    nested at most :data:`MAX_NESTING` deep; walked with a stack, not recursion, in the file's
    order (the first offender is reported)."""
    todo: list[tuple[Any, str, int]] = [(value, key, 0)]
    while todo:
        value, key, depth = todo.pop()
        if depth < 0:  # a mapping's key, checked before its value is walked
            if not isinstance(value, str):
                raise SchemaError(f"{key}: key {value!r} is not a string", source)
            continue
        if isinstance(value, (dict, list)) and depth >= MAX_NESTING:
            raise SchemaError(f"{key or 'the file'} is nested deeper than {MAX_NESTING} levels", source)
        if isinstance(value, dict):
            for k, v in reversed(value.items()):
                todo += [(v, f"{key}.{k}" if key else k, depth + 1), (k, key, -1)]
        elif isinstance(value, list):
            todo.extend((value[i], f"{key}[{i}]", depth + 1) for i in range(len(value) - 1, -1, -1))
        elif isinstance(value, float):
            if not math.isfinite(value):
                raise SchemaError(f"{key} contains NaN or infinity", source)
        elif isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > MAX_INT:
                raise SchemaError(f"{key} is out of range", source)
        elif not (value is None or isinstance(value, (str, bool))):
            raise SchemaError(f"{key} has a value of type {type(value).__name__}", source)


def from_data(data: Any, source: str | Path | None = None) -> CalibrationFile:
    """Validate parsed data strictly and build the CalibrationFile."""
    if not isinstance(data, dict):
        kind = "empty" if data is None else type(data).__name__
        raise SchemaError(f"not a calibration file (expected a mapping, got {kind})", source)
    _check_plain(data, "", source)
    schema = data.get("schema")
    if schema != SCHEMA:
        raise SchemaError(f"unsupported schema {schema!r} (this version reads {SCHEMA!r})", source)
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise SchemaError(f"missing key(s) {missing}", source)
    unknown = sorted(set(data) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise SchemaError(f"unknown key(s) {unknown}", source)
    for k in ("rig", "created_utc", "generator"):
        if not isinstance(data[k], str) or not data[k]:
            raise SchemaError(f"{k} must be a non-empty string", source)
    cams = data["cameras"]
    if not isinstance(cams, dict) or sorted(cams) != ["narrow", "wide"]:
        raise SchemaError("cameras must have exactly the keys narrow and wide", source)
    narrow, n_extra = _camera(cams["narrow"], "narrow", source)
    wide, w_extra = _camera(cams["wide"], "wide", source)
    H = _matrix(data["H_wide_from_narrow"], (3, 3), "H_wide_from_narrow", source)
    try:
        check_homography(H)
        region = Region.from_dict(data["R0"])
    except InputError as exc:
        where = "" if exc.detail.startswith("H_wide_from_narrow") else "R0: "
        raise SchemaError(f"{where}{exc.detail}", source) from None
    fusion = data["fusion"]
    if not isinstance(fusion, dict) or set(fusion) != {"zeta"}:
        raise SchemaError("fusion must be {zeta: value}", source)
    zeta = fusion["zeta"]
    if problem := zeta_problem(zeta):
        raise SchemaError(f"fusion.zeta {problem}", source)
    R = t = None
    if "wide_from_narrow" in data:
        ext = data["wide_from_narrow"]
        if not isinstance(ext, dict) or not {"R", "t_m"} <= set(ext):
            raise SchemaError("wide_from_narrow must have R and t_m", source)
        R = _matrix(ext["R"], (3, 3), "wide_from_narrow.R", source)
        t = _matrix(ext["t_m"], (3,), "wide_from_narrow.t_m", source)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise SchemaError("wide_from_narrow.R is not a rotation", source)
    depth_range = None
    if "depth_range_m" in data:
        dr = data["depth_range_m"]
        if not (isinstance(dr, list) and len(dr) == 2) or depth_range_problem(*dr):
            raise SchemaError(f"depth_range_m must be [min, max] metres with 0 < min < max, got {dr!r}",
                              source)
        depth_range = (float(dr[0]), float(dr[1]))
    quality = data.get("quality", {})
    if not isinstance(quality, dict):
        raise SchemaError("quality must be a mapping", source)
    if "verdict" in quality and quality["verdict"] not in VERDICTS:
        raise SchemaError(f"quality.verdict must be one of {list(VERDICTS)}, got {quality['verdict']!r}",
                          source)
    failed = quality.get("failed_checks", [])
    if not (isinstance(failed, list) and all(isinstance(c, str) for c in failed)):
        raise SchemaError("quality.failed_checks must be a list of check names", source)
    return CalibrationFile(data["rig"], data["created_utc"], data["generator"], narrow, wide, H,
                           region, float(zeta), R, t, {"narrow": n_extra, "wide": w_extra}, quality,
                           depth_range)


def read_text(path: str | Path, error: type[DualcamError] = DualcamError,
              max_bytes: int | None = None) -> str:
    """A UTF-8 text file; a missing or unreadable file is raised as ``error`` naming ``path``.

    Only a regular file is read (a FIFO would block, ``/dev/zero`` never end): checked with
    ``os.stat`` before opening, the file opened non-blocking and checked again. ``max_bytes``:
    a larger file is refused unread. Here, in the runtime, because calib.yaml is read with the
    standard library alone; the rest of the package reads its text files with it too
    (:mod:`dualcam_calib.io.fileio`).
    """
    path = Path(path)
    try:
        _regular_file(os.stat(path), path, error, max_bytes)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        with os.fdopen(fd, "rb") as fh:
            _regular_file(os.fstat(fh.fileno()), path, error, max_bytes)  # the file we opened
            data = fh.read() if max_bytes is None else fh.read(max_bytes + 1)
        if max_bytes is not None and len(data) > max_bytes:
            raise error(f"is larger than {max_bytes} bytes", path)
        return data.decode("utf-8")
    except FileNotFoundError:
        raise error("file not found", path) from None
    except UnicodeDecodeError:
        raise error("cannot read file (UnicodeDecodeError)", path) from None
    except OSError as exc:
        raise error(f"cannot read file ({exc.__class__.__name__}: {exc.strerror})", path) from None


def _regular_file(st: os.stat_result, path: Path, error: type[DualcamError], max_bytes: int | None) -> None:
    if stat.S_ISDIR(st.st_mode):  # the words reading a folder always gave
        raise error("cannot read file (IsADirectoryError: Is a directory)", path)
    if not stat.S_ISREG(st.st_mode):
        raise error(f"cannot read file (not a regular file: {_file_kind(st.st_mode)})", path)
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(f"is {st.st_size} bytes, larger than this file can be ({max_bytes} bytes at most)",
                    path)


def read_calibration(path: str | Path) -> CalibrationFile:
    """Read and validate ``calib.yaml`` (standard library + numpy only)."""
    path = Path(path)
    text = read_text(path, SchemaError, MAX_FILE_BYTES)
    try:
        data = parse_text(text, path)
    except BeyondLimitsError:
        raise
    except SchemaError as strict_error:
        # not the regular form this tool writes (edited by hand?): any YAML parser will do
        # when one is installed; the runtime alone has none and keeps the strict error
        try:
            import yaml
        except ImportError:
            raise strict_error from None
        data = _yaml_load_unique(yaml, text, path)
    return from_data(data, path)


class DuplicateKeyError(ValueError):
    """A key that appears twice in one YAML mapping (PyYAML would keep the last silently)."""

    def __init__(self, key: Any, line: int) -> None:
        super().__init__(f"key {key!r} appears twice")
        self.key, self.line = key, line


def unique_key_loader(yaml: Any) -> Any:
    """A ``yaml.SafeLoader`` that raises :class:`DuplicateKeyError` on a repeated key: the
    package's one YAML loader (calib.yaml's fallback here, every other YAML file in
    :func:`dualcam_calib.io.fileio.load_yaml`)."""

    class UniqueKeyLoader(yaml.SafeLoader):
        pass

    def construct_mapping(loader: Any, node: Any, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            k = loader.construct_object(key_node, deep=deep)
            if isinstance(k, (str, int, float, bool)) and k in seen:
                raise DuplicateKeyError(k, key_node.start_mark.line + 1)
            if isinstance(k, (str, int, float, bool)):
                seen.add(k)
        return loader.construct_mapping(node, deep=deep)

    UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, construct_mapping)
    return UniqueKeyLoader


def _yaml_load_unique(yaml: Any, text: str, path: Path) -> Any:
    """``yaml.safe_load`` that refuses duplicate keys (PyYAML silently keeps the last one),
    within the reader's limits: no anchors or aliases, no deep nesting, checked on the
    parser's events (a flat stream: PyYAML's composer would recurse)."""
    try:
        depth = 0
        for event in yaml.parse(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
            where = f"line {event.start_mark.line + 1}: "
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                raise SchemaError(f"{where}YAML anchors and aliases are not allowed in a calibration "
                                  "file", path)
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_NESTING:
                    raise SchemaError(f"{where}nested deeper than {MAX_NESTING} levels", path)
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
    except yaml.YAMLError as exc:
        raise SchemaError(f"not valid YAML ({exc.__class__.__name__})", path) from None

    try:
        return yaml.load(text, Loader=unique_key_loader(yaml))
    except DuplicateKeyError as exc:
        raise SchemaError(f"line {exc.line}: key {exc.key!r} appears twice", path) from None
    except yaml.YAMLError as exc:
        raise SchemaError(f"not valid YAML ({exc.__class__.__name__})", path) from None
    except (ValueError, OverflowError) as exc:  # a value PyYAML cannot construct (a huge int)
        raise SchemaError(f"not valid YAML ({exc.__class__.__name__}: {str(exc)[:80]})", path) from None
