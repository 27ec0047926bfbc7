"""Videos made from rendered captures, for tests and benchmarks: a board that dwells at each
pose, then moves on.

Each pose of a rendered capture is held for ``dwell`` frames (fresh sensor noise on every frame,
as a real camera gives), then the board "moves" to the next pose over ``transition`` frames
(a cross-fade smeared by a strong motion blur, which no selector may keep). Poses listed in
``blurred`` are held motion-blurred throughout: still, but not sharp; poses listed in ``absent``
show no board at all (put away: a plain background at the image's mean level).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

FOURCC = "mp4v"  # MPEG-4 part 2, in the opencv-python wheel's FFmpeg; lossy like a real camera's


def motion_blur(image: np.ndarray, length_px: int, angle_deg: float) -> np.ndarray:
    """A linear motion blur of ``length_px`` along ``angle_deg`` (box kernel)."""
    k = np.zeros((length_px, length_px), np.float32)
    c = (length_px - 1) / 2
    d = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    for s in np.linspace(-c, c, 4 * length_px):
        x, y = np.round(c + s * d).astype(int)
        k[y, x] = 1.0
    return cv2.filter2D(image, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


@dataclass(frozen=True)
class BoardVideo:
    narrow: Path
    wide: Path
    pose_of_frame: tuple[int | None, ...]  # narrow frame index -> pose index (None: moving)
    blurred_frames: frozenset[int]
    stems: tuple[str, ...]  # pose index -> stem of the rendered capture
    absent_frames: frozenset[int] = frozenset()
    fps: float = 30.0


def write_board_videos(capture: Path, out_dir: Path, dwell: int = 15, transition: int = 6,
                       blurred: Sequence[int] = (), seed: int = 0, fps: float = 30.0,
                       wide_lead_frames: int = 0, absent: Sequence[int] = (),
                       dwell_of: dict[int, int] | None = None) -> BoardVideo:
    """narrow.mp4 and wide.mp4 from ``capture``'s board images (every stem in both cameras).

    ``wide_lead_frames`` black frames start the wide video (a recording started early);
    ``dwell_of``: pose -> frames held, where not ``dwell``.
    """
    stems = tuple(sorted(p.stem for p in (capture / "boards" / "narrow").iterdir()))
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {cam: out_dir / f"{cam}.mp4" for cam in ("narrow", "wide")}
    writers = {}
    pose_of: list[int | None] = []
    blurred_frames: set[int] = set()
    absent_frames: set[int] = set()
    angles = rng.uniform(0, 180, len(stems))
    for cam in ("narrow", "wide"):
        first = cv2.imread(str(next((capture / "boards" / cam).iterdir())), cv2.IMREAD_GRAYSCALE)
        h, w = first.shape
        writers[cam] = cv2.VideoWriter(str(paths[cam]), cv2.VideoWriter_fourcc(*FOURCC), fps, (w, h),
                                       isColor=False)
        if not writers[cam].isOpened():
            raise RuntimeError(f"no {FOURCC} video writer")
        if cam == "wide":
            for _ in range(wide_lead_frames):
                writers[cam].write(np.zeros((h, w), np.uint8))

    # sensor noise from a pool of frames, shifted at random: fresh on every frame, cheap to make
    pool = {cam: rng.normal(0, 1.0, (4, h + 64, w + 64)).astype(np.float32) for cam, (h, w) in
            ((c, cv2.imread(str(next((capture / "boards" / c).iterdir())), cv2.IMREAD_GRAYSCALE).shape)
             for c in ("narrow", "wide"))}

    def noisy(cam: str, img: np.ndarray) -> np.ndarray:
        k, dy, dx = rng.integers(0, 4), rng.integers(0, 64), rng.integers(0, 64)
        n = pool[cam][k, dy:dy + img.shape[0], dx:dx + img.shape[1]]
        return np.clip(img + n, 0, 255).astype(np.uint8)

    def load(k: int) -> dict[str, np.ndarray]:
        imgs = {cam: cv2.imread(str(next((capture / "boards" / cam).glob(stems[k] + ".*"))),
                                cv2.IMREAD_GRAYSCALE).astype(np.float32) for cam in ("narrow", "wide")}
        if k in blurred:
            imgs = {cam: motion_blur(img, 13, angles[k]) for cam, img in imgs.items()}
        if k in absent:
            imgs = {cam: np.full_like(img, float(img.mean())) for cam, img in imgs.items()}
        return imgs

    cur = load(0)
    for k in range(len(stems)):
        for _ in range((dwell_of or {}).get(k, dwell)):
            frame = len(pose_of)
            pose_of.append(k)
            if k in blurred:
                blurred_frames.add(frame)
            if k in absent:
                absent_frames.add(frame)
            for cam in ("narrow", "wide"):
                writers[cam].write(noisy(cam, cur[cam]))
        nxt = load(k + 1) if k + 1 < len(stems) else None
        if nxt is not None:
            for j in range(transition):
                pose_of.append(None)
                a = (j + 1) / (transition + 1)
                for cam in ("narrow", "wide"):
                    # fast motion: a cross-fade smeared by a wide blur (separable, so cheap)
                    mix = cv2.blur((1 - a) * cur[cam] + a * nxt[cam], (31, 9))
                    writers[cam].write(noisy(cam, mix))
            cur = nxt
    for wr in writers.values():
        wr.release()
    return BoardVideo(paths["narrow"], paths["wide"], tuple(pose_of), frozenset(blurred_frames), stems,
                      frozenset(absent_frames), fps)


def write_code_video(path: Path, codes: Sequence[int], fps: float = 30.0, size: tuple[int, int] = (64, 48)
                     ) -> None:
    """A tiny video whose frame k is a flat grey of level ``codes[k]`` (to check pairing)."""
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*FOURCC), fps, size, isColor=False)
    for c in codes:
        wr.write(np.full((size[1], size[0]), c, np.uint8))
    wr.release()
