"""The symmetry solve of one image's corners and the covariance of each position.

:func:`gauss_newton` minimises the symmetry cost (1) of :mod:`.corners` for all corners of an
image at once, as (N, samples) arrays; :func:`symmetry_covariance` is the position's sandwich
covariance.

Sampling. OpenCV's bicubic interpolation (Keys' kernel, a = -0.75) is not second-order
accurate: it returns a linear ramp shifted by ``t (t - 1/2)(t - 1)`` px (``t`` the sub-pixel
phase; the kernel's first moment). Bilinear interpolation has no such shift but a
phase-dependent blur. The fine pass therefore samples the image upsampled by ``cv2.pyrUp``
(its 5-tap binomial kernel puts every output sample exactly on a whole or half pixel and blurs
by sigma 0.5 px, a symmetric blur) bilinearly on the half-pixel grid (:func:`gauss_newton`'s
``scale`` 2). Gradients by central differences along the sample grid, mapped to image axes by
``M^-1``.

Uncertainty. The sandwich ``A^-1 B A^-1`` of the Gauss-Newton normal matrix ``A = J^T W J``
with the score covariance ``B`` estimated from the corner's own residuals and their correlation
over ~2 px (a 2-D Bartlett-kernel HAC estimate, Newey & West 1987; the pairs that read the same
pixels across the window's centre line included). With independent residuals this is the
``s^2 (J^T W J)^-1`` with the per-corner residual variance ``s^2`` that Schöps et al. use; the
correlation term covers samples that share pixels (interpolation, pyrUp) and misfit correlated
along an edge (aliasing, JPEG blocks). A smooth shading ramp is regressed out of the residuals
first (it is no noise and barely moves the centre). Residuals at the optimum are orthogonal to
the Jacobian, which biases such an estimate low: the caller scales the reported sigma
(``ModelRefineOptions.sigma_scale``; measured in ``bench/RESULTS.md``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import cv2
import numpy as np


def solve_batched(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-row solutions of the small systems ``A x = y`` ((n, k, k), (n, k)); NaN where singular."""
    out = np.full(y.shape, np.nan)
    try:
        return np.linalg.solve(A, y[..., None])[..., 0]
    except np.linalg.LinAlgError:
        for k in range(A.shape[0]):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[k] = np.linalg.solve(A[k], y[k])
        return out


@dataclass(frozen=True, eq=False)
class SymmetryFit:
    """One pass of :func:`gauss_newton` over an image's corners, with the statistics of each
    corner's final linearisation that :func:`symmetry_covariance` needs."""

    c: np.ndarray  # (n, 2) crop pixels
    p: np.ndarray  # (n, 2)
    converged: np.ndarray  # (n,)
    normal: np.ndarray  # (n, P, P) J^T W J
    score: np.ndarray  # (n, P, half) per-sample w r J (last iteration)
    residual: np.ndarray  # (n,) RMS residual
    contrast: np.ndarray  # (n,) variance of the samples over half the residual variance
    used: np.ndarray  # (n,) number of pairs with weight
    iterations: int


def _sample_bilinear(image: np.ndarray, scale: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples (exactly first-order: a linear ramp comes back unshifted at every phase) of
    ``image`` at ``(scale x, scale y)``; ``x``, ``y`` float32 arrays of one shape."""
    if scale != 1.0:
        x, y = x * np.float32(scale), y * np.float32(scale)
    return cv2.remap(image, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def gauss_newton(crop: np.ndarray, scale: float, c0: np.ndarray, M: np.ndarray, p0: np.ndarray,
                 Q: np.ndarray,
                 s_all: np.ndarray, weight: np.ndarray, K: int, step: np.ndarray, free_p: np.ndarray,
                 tolerance: float, max_iterations: int, shading: bool = True) -> SymmetryFit:
    """Minimise (1) over ``c``, ``b`` (and ``p`` where ``free_p`` (n,)) for all corners at once.

    ``crop`` is sampled bilinearly at ``scale`` times the crop coordinates (2 for its pyrUp).
    The warp is ``y(s) = c + (M s + Q q(s)) / (1 + p . s)``; ``s_all`` (n, K*K, 2) the sample grid
    (its second half mirrors the first), ``weight`` (n, K*K/2) per pair, ``step`` (n,) grid step.
    The parameters are ``(c, p, b)``; where ``p`` is fixed its Jacobian rows are zero and its
    block of the normal equations the identity. Per-sample arrays are float32 and planar (one
    (n, samples) array per coordinate; positions within 1e-4 px in any image OpenCV can remap),
    the normal equations float64.
    """
    n = c0.shape[0]
    half = K * K // 2
    c, p, b = c0.copy(), p0.copy(), np.zeros((n, 2))
    su = s_all[..., 0].astype(np.float32)
    sv = s_all[..., 1].astype(np.float32)
    M32 = M.astype(np.float32)
    Q32 = Q.astype(np.float32)
    # linear part M s over the full grid and the even part Q q(s) (the same for s and -s)
    lx = M32[:, 0, 0, None] * su + M32[:, 0, 1, None] * sv
    ly = M32[:, 1, 0, None] * su + M32[:, 1, 1, None] * sv
    quad = (su * su, su * sv, sv * sv)
    ex = sum(Q32[:, 0, j, None] * quad[j] for j in range(3))
    ey = sum(Q32[:, 1, j, None] * quad[j] for j in range(3))
    offx, offy = lx + ex, ly + ey
    # dI/ds = (dy/ds)^T grad I with dy/ds ~ M / w: the grid's finite differences, per square,
    # map to image gradients by M^-T (the warp's curvature only changes the Jacobian at second
    # order, and the Jacobian only the path to the minimum of (1), not the minimum)
    Minv = (np.linalg.inv(M) / step[:, None, None]).astype(np.float32)
    fixed_p = (~free_p).astype(np.float64)[:, None, None] * np.diag([0, 0, 1, 1, 0, 0.0])[None]
    if not shading:
        fixed_p = fixed_p + np.diag([0, 0, 0, 0, 1, 1.0])[None]
    limit = ((crop.shape[1] - 1) / scale - 1, (crop.shape[0] - 1) / scale - 1)
    active = np.ones(n, dtype=bool)
    converged = np.zeros(n, dtype=bool)
    normal = np.zeros((n, 6, 6))
    score = np.zeros((n, 6, half), dtype=np.float32)
    residual = np.full(n, np.nan)
    contrast = np.zeros(n)
    used = np.zeros(n)
    idx = np.arange(n)
    gathered: tuple | None = None
    it = 0
    for it in range(1, max_iterations + 1):
        if gathered is None or gathered[0].size != idx.size:
            # the per-corner constants of the corners still iterating, gathered once per change
            Jc = np.zeros((idx.size, 6, half), dtype=np.float32)
            if shading:
                Jc[:, 4] = -lx[idx, :half]
                Jc[:, 5] = -ly[idx, :half]
            gathered = (idx, su[idx], sv[idx], offx[idx], offy[idx], ex[idx, :half], ey[idx, :half],
                        Minv[idx], weight[idx].astype(np.float32), free_p[idx], fixed_p[idx], Jc)
        _, su_i, sv_i, ox, oy, eqx, eqy, minv, wt, fp, fixp, J = gathered
        m = idx.size
        anyp = bool(fp.any())
        cx = c[idx, 0, None].astype(np.float32)
        cy = c[idx, 1, None].astype(np.float32)
        if anyp:
            pi = p[idx].astype(np.float32)
            wv = np.maximum(1.0 + pi[:, 0, None] * su_i + pi[:, 1, None] * sv_i, 0.2)
            yx, yy = ox / wv + cx, oy / wv + cy
        else:
            yx, yy = ox + cx, oy + cy
        inb = (yx >= 1) & (yy >= 1) & (yx <= limit[0]) & (yy <= limit[1])
        values = _sample_bilinear(crop, scale, yx, yy)
        gv = values.reshape(m, K, K)  # [v index, u index]
        du = np.empty_like(gv)
        du[:, :, 1:-1] = 0.5 * (gv[:, :, 2:] - gv[:, :, :-2])
        du[:, :, 0] = gv[:, :, 1] - gv[:, :, 0]
        du[:, :, -1] = gv[:, :, -1] - gv[:, :, -2]
        dv = np.empty_like(gv)
        dv[:, 1:-1] = 0.5 * (gv[:, 2:] - gv[:, :-2])
        dv[:, 0] = gv[:, 1] - gv[:, 0]
        dv[:, -1] = gv[:, -1] - gv[:, -2]
        du, dv = du.reshape(m, -1), dv.reshape(m, -1)
        gx = du * minv[:, 0, 0, None] + dv * minv[:, 1, 0, None]
        gy = du * minv[:, 0, 1, None] + dv * minv[:, 1, 1, None]
        if anyp:
            gx *= wv
            gy *= wv
        gpx, gmx = gx[:, :half], gx[:, half:][:, ::-1]
        gpy, gmy = gy[:, :half], gy[:, half:][:, ::-1]
        w = wt * (inb[:, :half] & inb[:, half:][:, ::-1])
        bb = b[idx].astype(np.float32)
        r = values[:, :half] - values[:, half:][:, ::-1] + J[:, 4] * bb[:, 0, None] + J[:, 5] * bb[:, 1, None]
        np.subtract(gpx, gmx, out=J[:, 0])
        np.subtract(gpy, gmy, out=J[:, 1])
        if anyp:
            # d y(+-s) / d p = -(+-M s + Q q) (+-s)^T / w^2
            wp, wm = wv[:, :half], wv[:, half:][:, ::-1]
            msx, msy = -J[:, 4], -J[:, 5]
            dp = ((gpx * (msx + eqx) + gpy * (msy + eqy)) / (wp * wp)
                  - (gmx * (msx - eqx) + gmy * (msy - eqy)) / (wm * wm)) * -fp[:, None].astype(np.float32)
            np.multiply(dp, su_i[:, :half], out=J[:, 2])
            np.multiply(dp, sv_i[:, :half], out=J[:, 3])
        Jw = J * w[:, None, :]
        A = np.matmul(Jw, np.transpose(J, (0, 2, 1))).astype(np.float64)
        g = np.matmul(Jw, r[..., None])[..., 0].astype(np.float64)
        tr = np.trace(A, axis1=1, axis2=2)
        delta = -solve_batched(A + (1e-9 * tr + 1e-12)[:, None, None] * np.eye(6)[None]
                                + tr[:, None, None] * fixp, g)
        # a step of more than half a pixel is cut to it: far from the optimum the linearisation
        # of a sharp edge holds over about a pixel
        norm = np.linalg.norm(delta[:, :2], axis=1)
        fin = np.all(np.isfinite(delta), axis=1)
        cut = np.where(fin, np.minimum(1.0, 0.5 / np.maximum(norm, 1e-12)), 0.0)
        delta = np.where(fin[:, None], delta * cut[:, None], 0.0)
        c[idx] += delta[:, :2]
        p[idx] += delta[:, 2:4]
        b[idx] += delta[:, 4:6]
        done = fin & (norm * cut < tolerance)
        converged[idx[done]] = True
        last = done | ~fin | (it == max_iterations)
        if last.any():
            # the statistics of the fit at its final linearisation, for the covariance
            k, wl = idx[last], w[last]
            # residuals after this step by the linear model (r + J delta): the fit stops one step
            # short of re-evaluating, and a residual 0.01 px off the optimum carries J times that
            rl = r[last] + np.einsum("npk,np->nk", J[last], delta[last].astype(np.float32))
            if not shading:
                # a shading ramp across the window (vignetting) leaves an odd, smooth residual that
                # hardly moves the centre but is no noise: regressed out of the residuals the
                # uncertainty is estimated from (with c held), not fitted with c
                rl = _without_ramp(rl, wl, lx[k, :half], ly[k, :half])
            nw = wl.sum(axis=1).astype(np.float64)
            dof = np.maximum(nw - 4 - 2 * fp[last], 1.0)
            normal[k] = A[last] + tr[last, None, None] * fixp[last]
            residual[k] = np.sqrt((wl * rl * rl).sum(axis=1) / dof)
            # the window's own contrast against the residual: a corner is far more varied than
            # the asymmetry left by noise; a blank or noisy patch is not
            vpl, vml = values[last, :half], values[last, half:][:, ::-1]
            mu = (wl * (vpl + vml)).sum(axis=1) / np.maximum(2 * nw, 1.0)
            spread = (wl * ((vpl - mu[:, None]) ** 2 + (vml - mu[:, None]) ** 2)).sum(axis=1) / np.maximum(
                2 * nw, 1.0)
            contrast[k] = spread / np.maximum(0.5 * residual[k] ** 2, 1e-12)
            score[k] = Jw[last] * (rl * np.sqrt(nw / dof).astype(np.float32)[:, None])[:, None, :]
            used[k] = nw
            active[k] = False
            idx = np.nonzero(active)[0]
            if idx.size == 0:
                break
    return SymmetryFit(c, p, converged, normal, score, residual, contrast, used, it)


def _without_ramp(r: np.ndarray, w: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Residuals (n, P) less their weighted least-squares fit ``b . (mx, my)`` (the pair offsets)."""
    wx, wy = w * mx, w * my
    a11, a12, a22 = (wx * mx).sum(axis=1), (wx * my).sum(axis=1), (wy * my).sum(axis=1)
    g1, g2 = (wx * r).sum(axis=1), (wy * r).sum(axis=1)
    det = a11 * a22 - a12 * a12
    ok = det > 1e-12 * np.maximum(a11 * a22, 1e-30)
    det = np.where(ok, det, 1.0)
    b1 = np.where(ok, (a22 * g1 - a12 * g2) / det, 0.0)
    b2 = np.where(ok, (a11 * g2 - a12 * g1) / det, 0.0)
    return (r - b1[:, None] * mx - b2[:, None] * my).astype(np.float32)


def _hac(g: np.ndarray, lag_v: int, lag_u: int) -> np.ndarray:
    """``sum_ij k(i - j) g_i g_j^T`` over grid samples within ``lag_v`` rows and ``lag_u`` columns,
    Bartlett weights ``k = (1 - |du| / (lag_u + 1)) (1 - |dv| / (lag_v + 1))`` (positive
    semi-definite); ``g`` (n, 2, rows, columns) -> (n, 2, 2).

    As ``sum_x g(x) (k * g)(x)^T`` with the separable triangle ``k`` applied by shifted sums
    (zero beyond the grid, as the pairs of samples it counts)."""
    sm = g.astype(np.float64)
    for axis, lag in ((3, lag_u), (2, lag_v)):
        acc = sm.copy()
        for d in range(1, lag + 1):
            w = 1.0 - d / (lag + 1)
            lo = [slice(None)] * 4
            hi = [slice(None)] * 4
            lo[axis], hi[axis] = slice(None, -d), slice(d, None)
            acc[tuple(lo)] += w * sm[tuple(hi)]
            acc[tuple(hi)] += w * sm[tuple(lo)]
        sm = acc
    n = g.shape[0]
    return np.matmul(g.reshape(n, 2, -1).astype(np.float64), np.transpose(sm.reshape(n, 2, -1), (0, 2, 1)))


def symmetry_covariance(normal: np.ndarray, score: np.ndarray, K: int, lag_v: int, lag_u: int) -> np.ndarray:
    """Sandwich covariance ``A^-1 B A^-1`` of the corner position, (n, 2, 2).

    ``A = J^T W J``; ``B`` the covariance of the score ``J^T W r`` estimated from the residuals
    themselves with their correlation between neighbouring samples (a 2-D Bartlett-kernel HAC
    estimate, Newey & West 1987): samples closer than a pixel share pixels, and misfit (aliasing,
    JPEG blocks) is correlated along the edges. With independent residuals it is the usual
    ``s^2 (J^T W J)^-1`` with the corner's own residual variance ``s^2``. Only the rows of
    ``A^-1`` for the position are needed: the per-sample scores are projected on them first.
    """
    n, npar, _ = score.shape
    eye = np.eye(npar)[None]
    tr = np.trace(normal, axis1=1, axis2=2)[:, None, None]
    inv = np.full_like(normal, np.nan)
    good = np.all(np.isfinite(normal), axis=(1, 2)) & (tr[:, 0, 0] > 0)
    if good.any():
        try:
            inv[good] = np.linalg.inv(normal[good] + 1e-12 * tr[good] * eye)
        except np.linalg.LinAlgError:
            inv[good] = np.linalg.pinv(normal[good])
    h = np.matmul(inv[:, :2].astype(np.float32), score)  # (n, 2, half): position part of each score
    # each residual reads the image at s and at -s: scores whose samples sit across the centre line
    # from each other share pixels too (the rows next to v = 0, along an edge). On the full grid,
    # with every score also at its mirror position, all such pairs are neighbours, each counted
    # twice
    h = h.reshape(n, 2, K // 2, K)
    full = np.concatenate([h, h[:, :, ::-1, ::-1]], axis=2)
    return 0.5 * _hac(full, lag_v, lag_u)
