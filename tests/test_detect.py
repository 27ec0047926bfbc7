"""Detection at scale, structurally: bounded decoded images, early stop on failure, blank frames.

Speed and peak memory are measured in ``bench/scale_capture.py``; here only the properties
that make them bounded: each worker holds one decoded image at a time, whatever the number of
images, and a failure stops the images not started yet.
"""

from __future__ import annotations

import threading
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest

from dualcam_calib.calib import detect
from dualcam_calib.calib.detect import (
    BLANK_CONTRAST_DN,
    detect_images,
    is_blank,
    local_contrast,
    view_problem,
)
from dualcam_calib.io.targets import CharucoSpec

SPEC = CharucoSpec(5, 4, 0.04, 0.03, "DICT_4X4_50")


def _boards(folder: Path, n: int) -> list[Path]:
    """``n`` distinct 480 x 360 board images (the board shifted and noised per image)."""
    folder.mkdir(parents=True, exist_ok=True)
    board = SPEC.board().generateImage((400, 320), marginSize=10)
    paths = []
    rng = np.random.default_rng(4)
    for k in range(n):
        canvas = np.full((360, 480), 255, np.uint8)
        x, y = rng.integers(0, 80), rng.integers(0, 40)
        canvas[y:y + 320, x:x + 400] = board
        noisy = np.clip(canvas + rng.normal(0, 2.0, canvas.shape), 0, 255).astype(np.uint8)
        paths.append(folder / f"{k:03d}.png")
        assert cv2.imwrite(str(paths[-1]), noisy)
    return paths


class _Decoded:
    """Counts the images cv2.imdecode returns that are still alive, and their peak."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.live = self.peak = self.calls = 0
        self._lock = threading.Lock()
        real = cv2.imdecode

        def counting(buf: np.ndarray, flags: int) -> np.ndarray | None:
            img = real(buf, flags)
            with self._lock:
                self.calls += 1
                if img is not None:
                    self.live += 1
                    self.peak = max(self.peak, self.live)
            if img is not None:
                weakref.finalize(img, self._freed)
            return img

        monkeypatch.setattr(detect.cv2, "imdecode", counting)

    def _freed(self) -> None:
        with self._lock:
            self.live -= 1


@pytest.mark.parametrize("workers", [1, 2])
def test_each_worker_holds_one_decoded_image_at_a_time(tmp_path: Path, workers: int,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    paths = _boards(tmp_path / "boards", 40)
    decoded = _Decoded(monkeypatch)
    dets = detect_images(paths, SPEC, None, workers=workers)
    assert [d.path for d in dets] == paths and all(d.found for d in dets)
    assert decoded.calls == 40 and decoded.live == 0
    assert decoded.peak <= workers, decoded.peak


def test_a_failure_stops_the_images_not_started(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    paths = _boards(tmp_path / "boards", 60)
    decoded = _Decoded(monkeypatch)
    real = detect.detect_in_image

    def failing(image: np.ndarray, spec: object, refine: bool = True) -> object:
        if decoded.calls >= 2:  # an interruption (Ctrl-C) in the second image
            raise KeyboardInterrupt
        return real(image, spec, refine)

    monkeypatch.setattr(detect, "detect_in_image", failing)
    with pytest.raises(KeyboardInterrupt):
        detect_images(paths, SPEC, None, workers=2)
    assert decoded.calls < 30, decoded.calls


@pytest.mark.parametrize(("content", "reason"), [
    (b"", "unreadable image (empty file)"),
    (b"this is not an image\n", "unreadable image (cannot decode)"),
])
def test_an_unreadable_image_is_skipped_with_its_reason(tmp_path: Path, content: bytes,
                                                        reason: str) -> None:
    paths = _boards(tmp_path / "boards", 4)
    paths[1].write_bytes(content)
    dets = detect_images(paths, SPEC, tmp_path / "cache", workers=2)
    assert [d.found for d in dets] == [True, False, True, True]
    assert view_problem(dets[1]) == reason and all(view_problem(d) == "" for d in dets[::2])


def test_a_blank_frame_is_reported_a_textured_one_is_not_found(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    grey = np.clip(128 + rng.normal(0, 4.0, (360, 480)), 0, 255).astype(np.uint8)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (360, 480), dtype=np.uint8), (0, 0), 2.0)
    assert local_contrast(grey) < BLANK_CONTRAST_DN / 2 < 2 * BLANK_CONTRAST_DN < local_contrast(texture)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    cv2.imwrite(str(tmp_path / "texture.png"), texture)
    [det] = detect_images([tmp_path / "texture.png"], SPEC, tmp_path / "cache")
    assert not det.found and view_problem(det) == "target not found"
    for _ in range(2):  # the second time from the cache: it says the same
        [det] = detect_images([tmp_path / "grey.png"], SPEC, tmp_path / "cache")
        assert not det.found and is_blank(view_problem(det))
        assert view_problem(det).startswith("blank image (no contrast: ")
