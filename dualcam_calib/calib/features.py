"""SIFT keypoints and matching between a narrow and a wide image.

Keypoints come from OpenCV's SIFT with ``enable_precise_upscale`` (without it the upsampled
first octave shifts keypoints by a quarter pixel). Descriptors are RootSIFT (L1-normalised,
square-rooted; Arandjelovic & Zisserman, CVPR 2012), compared with the Euclidean distance,
which then equals the Hellinger kernel. A match must pass Lowe's ratio test (IJCV 2004, sec.
7.1) and be a mutual nearest neighbour.

Guided matching: once a prediction of where each narrow keypoint lands in the wide image
exists (a first homography, or the extrinsics), a narrow keypoint is compared only with the wide
keypoints within ``radius_px`` of its prediction. The narrow frame covers about a quarter of
the wide frame's width, so this removes most wrong candidates and most of the cost.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..io.cache import write_cache


@dataclass(frozen=True)
class SiftOptions:
    """Keypoint and matching options."""

    n_features: int = 0  # 0: keep all
    contrast_threshold: float = 0.02
    ratio: float = 0.8
    mutual: bool = True
    root_sift: bool = True


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints of one image: ``points_px`` (N, 2) distorted pixels, ``descriptors`` (N, 128)
    float32, ``sizes`` (N,) keypoint diameters in pixels."""

    points_px: np.ndarray
    descriptors: np.ndarray
    sizes: np.ndarray

    def __len__(self) -> int:
        return int(self.points_px.shape[0])

    def subset(self, index: np.ndarray) -> Features:
        return Features(self.points_px[index], self.descriptors[index], self.sizes[index])


def detect_features(image: np.ndarray, opt: SiftOptions | None = None,
                    mask: np.ndarray | None = None) -> Features:
    """SIFT keypoints and (Root)SIFT descriptors of a grey uint8 image."""
    opt = opt or SiftOptions()
    sift = cv2.SIFT_create(nfeatures=opt.n_features, contrastThreshold=opt.contrast_threshold,
                           enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(image, mask)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0))
    desc = desc.astype(np.float32)
    if opt.root_sift:
        desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        desc = np.sqrt(desc)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    sizes = np.array([k.size for k in kps], dtype=np.float64)
    return Features(pts, desc, sizes)


#: bump when the keypoints or descriptors change for the same image and options
FEATURES_VERSION = "1"


def features_cached(image: np.ndarray, opt: SiftOptions | None = None,
                    cache_dir: Path | None = None) -> tuple[Features, bool]:
    """:func:`detect_features` through the on-disk cache; (features, came from the cache).

    Keyed like the board detections: SHA-256 of the image's pixels and shape, the options, this
    module's version and OpenCV's, so a rerun with other homography options finds them.
    """
    opt = opt or SiftOptions()
    if cache_dir is None:
        return detect_features(image, opt), False
    img = np.ascontiguousarray(image)
    h = hashlib.sha256(img.tobytes())
    h.update(json.dumps([list(img.shape), str(img.dtype), asdict(opt), FEATURES_VERSION,
                         cv2.__version__], sort_keys=True).encode())
    key = h.hexdigest()
    path = cache_dir / "sift" / key[:2] / f"{key}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                return Features(z["points"], z["descriptors"], z["sizes"]), True
        except (OSError, KeyError, ValueError):
            pass  # a damaged entry is recomputed
    feats = detect_features(img, opt)
    buf = io.BytesIO()
    np.savez(buf, points=feats.points_px, descriptors=feats.descriptors, sizes=feats.sizes)
    write_cache(path, buf.getvalue())
    return feats, False


def _two_nearest(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (Q, 2) and distances (Q, 2) of the two nearest train descriptors (exact)."""
    if train.shape[0] < 2:
        idx = np.zeros((query.shape[0], 2), dtype=np.int64)
        dist = np.full((query.shape[0], 2), np.inf)
        if train.shape[0] == 1:
            dist[:, 0] = np.linalg.norm(query - train[0], axis=1)
        return idx, dist
    if query.shape[0] * train.shape[0] > 4e6:
        # randomised kd-trees (Muja & Lowe 2009): near-exact at a fraction of brute force's
        # cost; only first estimates are unguided, the final matches are guided and exact
        matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 128})
    else:
        matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = [m for m in matcher.knnMatch(query, train, k=2)]
    if any(len(m) < 2 for m in knn):
        knn = [m if len(m) == 2 else (m[0], m[0]) for m in knn]
    idx = np.array([[m[0].trainIdx, m[1].trainIdx] for m in knn], dtype=np.int64)
    dist = np.array([[m[0].distance, m[1].distance] for m in knn], dtype=np.float64)
    return idx, dist


def match_features(a: Features, b: Features, opt: SiftOptions | None = None,
                   predict: Callable[[np.ndarray], np.ndarray] | None = None,
                   radius_px: float = 40.0) -> np.ndarray:
    """Matches (M, 2) of indices into ``a`` and ``b``.

    Without ``predict``: exact nearest neighbours over all keypoints. With ``predict`` (a map of
    ``a``'s points to ``b``'s pixels): guided, each keypoint of ``a`` against the keypoints of
    ``b`` within ``radius_px`` of its prediction (and the reverse check over the same pairs).
    """
    opt = opt or SiftOptions()
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if predict is None:
        idx_ab, dist_ab = _two_nearest(a.descriptors, b.descriptors)
        keep = dist_ab[:, 0] < opt.ratio * dist_ab[:, 1]
        pairs = np.stack([np.nonzero(keep)[0], idx_ab[keep, 0]], axis=1)
        if opt.mutual and pairs.size:
            idx_ba, _ = _two_nearest(b.descriptors, a.descriptors)
            pairs = pairs[idx_ba[pairs[:, 1], 0] == pairs[:, 0]]
        return pairs
    pred = predict(a.points_px)
    ok = np.all(np.isfinite(pred), axis=1)
    ia = np.nonzero(ok)[0]
    if ia.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    # every candidate pair (a keypoint, b keypoint within radius_px of its prediction) at once;
    # the set is symmetric, so the reverse check runs over the same pairs
    near = cKDTree(pred[ok]).sparse_distance_matrix(cKDTree(b.points_px), radius_px,
                                                    output_type="ndarray")
    ii, jj = ia[near["i"]], near["j"].astype(np.int64)
    if ii.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d = _pair_distances(a.descriptors, b.descriptors, ii, jj)
    order = np.lexsort((d, ii))  # by a keypoint, nearest first
    ii, jj, d = ii[order], jj[order], d[order]
    first = np.r_[True, ii[1:] != ii[:-1]]
    start = np.nonzero(first)[0]
    has_second = np.r_[start[1:], ii.size] - start > 1
    d2 = np.full(start.size, np.inf)
    d2[has_second] = d[start[has_second] + 1]
    chosen = start[d[start] < opt.ratio * d2]  # Lowe's ratio test
    arr = np.stack([ii[chosen], jj[chosen]], axis=1)
    if opt.mutual and arr.size:
        # b's nearest among the a keypoints predicted within radius_px of it must be the one
        # that chose it
        rev = np.lexsort((d, jj))
        jfirst = rev[np.r_[True, jj[rev][1:] != jj[rev][:-1]]]
        best_a = np.full(len(b), -1, dtype=np.int64)
        best_a[jj[jfirst]] = ii[jfirst]
        arr = arr[best_a[arr[:, 1]] == arr[:, 0]]
    return arr.reshape(-1, 2)


def _pair_distances(da: np.ndarray, db: np.ndarray, ii: np.ndarray, jj: np.ndarray,
                    chunk: int = 65536) -> np.ndarray:
    """Euclidean distances between descriptors ``da[ii]`` and ``db[jj]``, in chunks (memory)."""
    out = np.empty(ii.size, dtype=np.float64)
    for k in range(0, ii.size, chunk):
        diff = da[ii[k:k + chunk]] - db[jj[k:k + chunk]]
        out[k:k + chunk] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    return out
