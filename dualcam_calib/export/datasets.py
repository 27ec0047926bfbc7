"""YOLO-format label and detection files, mapped and fused with a calibration.

A YOLO line is ``class cx cy w h [confidence]`` with the box centre and size normalised by the
image width and height, the image's left/top edge at 0 and right/bottom edge at 1. In this
package's pixel convention (pixel centres at integers) the left edge is x = -0.5, so
``x_px = cx * W - 0.5``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CameraModelError, LabelError, OptionError, OutputExistsError
from ..io.fileio import OutputLocks, atomic_write_files, load_yaml
from ..runtime import RigCalibration
from ..runtime.fusion import MAX_BOXES

#: how far a normalised coordinate may stray outside [0, 1] (rounding of the writer); beyond
#: it a box is not in the image, and mapping it would extrapolate the lens model
_EDGE_SLACK = 0.01
_MAX_CLASS = 2**31 - 1


@dataclass(frozen=True, eq=False)
class YoloBoxes:
    """Boxes of one file: ``classes`` (N,) int, ``boxes`` (N, 4) px xyxy, ``scores`` (N,) or None."""

    classes: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray | None


def read_yolo(path: Path, image_size: tuple[int, int], with_scores: bool | None) -> YoloBoxes:
    """Read a YOLO file into pixel boxes; any malformed line is a LabelError naming the line.

    ``with_scores``: True requires the confidence column, False forbids it, None accepts label
    files with or without it (one or the other for the whole file; ``scores`` then None when
    absent). A UTF-8 byte-order mark is accepted (Windows tools write one).
    """
    w, h = image_size
    classes, boxes, scores = [], [], []
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise LabelError(f"cannot read labels ({exc.__class__.__name__})", path) from None
    lines = [(k, line) for k, line in enumerate(text.splitlines(), start=1) if line.split()]
    if len(lines) > MAX_BOXES:
        raise LabelError(f"has {len(lines)} boxes; one frame holds at most {MAX_BOXES}", path)
    if with_scores is None:
        with_scores = bool(lines) and len(lines[0][1].split()) == 6
    n_fields = 6 if with_scores else 5
    for lineno, line in lines:
        parts = line.split()
        if len(parts) != n_fields:
            raise LabelError(f"line {lineno}: expected {n_fields} fields "
                             f"(class cx cy w h{' confidence' if with_scores else ''}), got "
                             f"{len(parts)}", path)
        try:
            cls = int(parts[0])
            cx, cy, bw, bh = (float(v) for v in parts[1:5])
            conf = float(parts[5]) if with_scores else None
        except ValueError:
            raise LabelError(f"line {lineno}: not numbers: {line.strip()[:60]!r}", path) from None
        vals = [cx, cy, bw, bh] + ([conf] if conf is not None else [])
        shown = line.strip()[:60]
        if not all(np.isfinite(vals)):
            raise LabelError(f"line {lineno}: invalid box (not finite): {shown!r}", path)
        if not 0 <= cls <= _MAX_CLASS:
            raise LabelError(f"line {lineno}: class must be an integer in 0..{_MAX_CLASS}: {shown!r}",
                             path)
        if bw < 0 or bh < 0:
            raise LabelError(f"line {lineno}: invalid box (negative width or height: x1 < x0 or "
                             f"y1 < y0): {shown!r}", path)
        if bw == 0 or bh == 0:  # it would map to nothing and vanish from the output
            raise LabelError(f"line {lineno}: invalid box (zero width or height: it covers no "
                             f"pixel): {shown!r}", path)
        lo, hi = -_EDGE_SLACK, 1 + _EDGE_SLACK
        if not (lo <= cx - bw / 2 and cx + bw / 2 <= hi and lo <= cy - bh / 2 and cy + bh / 2 <= hi):
            raise LabelError(f"line {lineno}: invalid box (outside the image; normalised "
                             f"coordinates are 0..1): {shown!r}", path)
        if conf is not None and not 0 <= conf <= 1:
            raise LabelError(f"line {lineno}: confidence must be in 0..1: {shown!r}", path)
        classes.append(cls)
        boxes.append([(cx - bw / 2) * w - 0.5, (cy - bh / 2) * h - 0.5,
                      (cx + bw / 2) * w - 0.5, (cy + bh / 2) * h - 0.5])
        if with_scores:
            scores.append(conf)
    return YoloBoxes(np.array(classes, dtype=np.int64), np.array(boxes, dtype=np.float64).reshape(-1, 4),
                     np.array(scores, dtype=np.float64) if with_scores else None)


def lost_boxes(boxes: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: the boxes :func:`yolo_lines` leaves out, not finite (unmappable) or with no
    area left once clipped to the image."""
    w, h = image_size
    with np.errstate(invalid="ignore"):
        x0, x1 = np.clip(boxes[:, 0], -0.5, w - 0.5), np.clip(boxes[:, 2], -0.5, w - 0.5)
        y0, y1 = np.clip(boxes[:, 1], -0.5, h - 0.5), np.clip(boxes[:, 3], -0.5, h - 0.5)
        return ~np.isfinite(boxes).all(axis=1) | ~(x1 > x0) | ~(y1 > y0)


def yolo_lines(classes: np.ndarray, boxes: np.ndarray, image_size: tuple[int, int],
               scores: np.ndarray | None = None) -> str:
    """YOLO text for pixel boxes, clipped to the image; the :func:`lost_boxes` are left out
    (the tools report them)."""
    w, h = image_size
    out = []
    lost = lost_boxes(boxes, image_size)
    for k in range(boxes.shape[0]):
        if lost[k]:
            continue
        x0, y0, x1, y1 = boxes[k]
        x0, x1 = np.clip([x0, x1], -0.5, w - 0.5)
        y0, y1 = np.clip([y0, y1], -0.5, h - 0.5)
        cx, cy = ((x0 + x1) / 2 + 0.5) / w, ((y0 + y1) / 2 + 0.5) / h
        line = f"{int(classes[k])} {cx:.6f} {cy:.6f} {(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}"
        if scores is not None:
            line += f" {float(scores[k]):.6f}"
        out.append(line)
    return "\n".join(out) + ("\n" if out else "")


def _label_files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise LabelError("not a folder", folder)
    return {p.stem: p for p in sorted(folder.glob("*.txt"))}


def _not_an_input(out: Path, inputs: dict[str, Path]) -> None:
    """Refuse an output folder that is one of the input folders: it would overwrite them."""
    for option, folder in inputs.items():
        if out.exists() and folder.exists() and out.resolve() == folder.resolve():
            raise LabelError(f"--out is the {option} folder: the outputs would overwrite the "
                             "inputs; give another folder", out)


def _lost_note(lost: dict[str, int], what: str) -> list[str]:
    """The note on boxes left out of the output, if any (file name -> how many)."""
    if not lost:
        return []
    first = next(iter(lost))
    return [f"{sum(lost.values())} {what} in {len(lost)} file(s) (e.g. {lost[first]} in {first}) "
            "could not be mapped into the wide image or lie outside it once clipped: left out"]


@dataclass(frozen=True)
class DatasetRun:
    """What a dataset tool wrote: ``files`` written, ``notes`` for the user (one line each)."""

    files: int
    notes: tuple[str, ...] = ()


def _fresh_output(out: Path, names: list[str], force: bool) -> None:
    if not force:
        for n in names:
            if (out / n).exists():
                raise OutputExistsError("already exists (use --force to replace it)", out / n)


def _write_all(out: Path, texts: dict[str, str], locks: OutputLocks | None = None) -> int:
    """Write every file at once, after all were computed (a bad input writes nothing)."""
    atomic_write_files({out / name: text for name, text in texts.items()}, locks=locks)
    return len(texts)


def _named(path: Path, exc: CameraModelError) -> LabelError:
    """A box-geometry error of the runtime, as a one-line error naming the file it came from."""
    return LabelError(exc.detail, path)


def load_class_heights(path: Path) -> dict[int, float]:
    """A YAML (or JSON) mapping of class id -> object height in metres (``--class-heights``)."""
    data = load_yaml(path, OptionError)
    if not isinstance(data, dict) or not data:
        raise OptionError("class heights must be a mapping of class id -> height in metres, "
                          "e.g. {0: 0.3}", path)
    out = {}
    for k, v in data.items():
        if isinstance(k, bool) or not (isinstance(k, int) or (isinstance(k, str) and k.strip().isdigit())):
            raise OptionError(f"class id {k!r} is not a non-negative integer", path)
        cls = int(k)
        if cls in out:  # 0 and "0" are one class
            raise OptionError(f"class {cls} is given twice", path)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < 1000):
            raise OptionError(f"height of class {cls} must be a positive number of metres, got {v!r}",
                              path)
        out[cls] = float(v)
    return out


def map_labels(cal: RigCalibration, labels: Path, out: Path, force: bool = False,
               progress: Callable[[str], None] | None = None, locks: OutputLocks | None = None,
               object_height_m: float | Mapping[int, float] | None = None) -> DatasetRun:
    """Map every narrow-frame YOLO label file in ``labels`` into the wide frame.

    A sixth (confidence) column is carried over unchanged. ``object_height_m`` (metres, or per
    class): each box maps at the depth its height gives (:meth:`RigCalibration.map_boxes`).
    """
    _not_an_input(out, {"--labels": labels})
    files = _label_files(labels)
    if not files:
        raise LabelError("no label files (.txt)", labels)
    _fresh_output(out, [p.name for p in files.values()], force)
    c = cal.calibration
    texts, lost = {}, {}
    for stem, path in files.items():
        lab = read_yolo(path, c.narrow.image_size, with_scores=None)
        try:
            mapped = (cal.map_boxes(lab.boxes, object_height_m=object_height_m, classes=lab.classes)
                      if lab.boxes.size else lab.boxes)
        except CameraModelError as exc:
            raise _named(path, exc) from None
        texts[path.name] = yolo_lines(lab.classes, mapped, c.wide.image_size, lab.scores)
        if n_lost := int(lost_boxes(mapped, c.wide.image_size).sum()):
            lost[path.name] = n_lost
        if progress is not None:
            progress(stem)
    return DatasetRun(_write_all(out, texts, locks), tuple(_lost_note(lost, "label(s)")))


def fuse_detections(cal: RigCalibration, narrow: Path, wide: Path, out: Path, force: bool = False,
                    progress: Callable[[str], None] | None = None, locks: OutputLocks | None = None,
                    object_height_m: float | Mapping[int, float] | None = None) -> DatasetRun:
    """Fuse YOLO detections (with confidence) per synchronised pair into the wide frame.

    Pairs are files with the same stem in both folders; the output line carries the class, the
    fused box in the wide frame and the confidence. A stem in one folder only is a frame whose
    other detector found nothing (YOLO tools write no file then): it is fused with no boxes
    from the other camera, and the notes say how many there were.
    """
    _not_an_input(out, {"--narrow": narrow, "--wide": wide})
    n_files, w_files = _label_files(narrow), _label_files(wide)
    if narrow.resolve() == wide.resolve():
        raise LabelError("--narrow and --wide are the same folder: fusing needs each camera's own "
                         "detections", wide)
    stems = sorted(n_files.keys() | w_files.keys())
    if not (n_files.keys() & w_files.keys()):
        raise LabelError("no detection file has a partner with the same stem in the wide folder",
                         narrow)
    _fresh_output(out, [f"{s}.txt" for s in stems], force)
    c = cal.calibration
    texts, lost = {}, {}
    none = YoloBoxes(np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0))
    for stem in stems:
        dn = read_yolo(n_files[stem], c.narrow.image_size, with_scores=True) if stem in n_files else none
        dw = read_yolo(w_files[stem], c.wide.image_size, with_scores=True) if stem in w_files else none
        try:
            res = cal.fuse(dn.boxes, dw.boxes, dn.scores, dw.scores, dn.classes, dw.classes,
                           object_height_m=object_height_m)
        except CameraModelError as exc:
            where = n_files.get(stem) or w_files[stem]
            raise LabelError(f"{exc.detail} (fused with {w_files.get(stem, 'no wide file')})",
                             where) from None
        texts[f"{stem}.txt"] = yolo_lines(res.classes, res.boxes, c.wide.image_size, res.scores)
        if n_lost := res.dropped_unmappable.size + int(lost_boxes(res.boxes, c.wide.image_size).sum()):
            lost[f"{stem}.txt"] = n_lost
        if progress is not None:
            progress(stem)
    notes = _lost_note(lost, "box(es)")
    for folder, only in ((narrow, sorted(n_files.keys() - w_files.keys())),
                         (wide, sorted(w_files.keys() - n_files.keys()))):
        if only:
            other = "wide" if folder == narrow else "narrow"
            notes.append(f"{len(only)} stem(s) only in {folder} (e.g. {only[0]}): fused as frames "
                         f"without {other} detections")
    return DatasetRun(_write_all(out, texts, locks), tuple(notes))
