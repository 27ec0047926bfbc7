"""The block-form bundle adjustment solves the same normal equations as the dense one.

A random Jacobian of the bundle-adjustment shape (global columns plus one 6-column pose block
per row, rows not sorted by block) is expanded to its dense matrix; the damped step, the
Schur-complement information and a whole Levenberg-Marquardt solve must agree with the dense
computation.
"""

from __future__ import annotations

import numpy as np
import pytest

from dualcam_calib.calib.block_solver import BlockJacobian, _damped_solver, levenberg_marquardt


def _random_block(rng: np.random.Generator, n_g: int, n_b: int, rows_per_block: int) -> BlockJacobian:
    row_block = rng.permutation(np.repeat(np.arange(n_b), rows_per_block))
    cols = n_g + rng.permutation(6 * n_b).reshape(n_b, 6)  # pose columns anywhere after the globals
    return BlockJacobian(rng.normal(size=(row_block.size, n_g)), rng.normal(size=(row_block.size, 6)),
                         row_block, cols, n_g + 6 * n_b)


def _dense(J: BlockJacobian) -> np.ndarray:
    D = np.zeros(J.shape)
    n_g = J.globals_.shape[1]
    D[:, :n_g] = J.globals_
    D[np.arange(J.shape[0])[:, None], J.cols[J.row_block]] = J.blocks
    return D


@pytest.mark.parametrize(("n_g", "n_b"), [(9, 7), (0, 5), (23, 3)])
def test_block_step_equals_the_dense_step(n_g: int, n_b: int) -> None:
    rng = np.random.default_rng(n_g + n_b)
    J = _random_block(rng, n_g, n_b, 30)
    r = rng.normal(size=J.shape[0])
    dense = _dense(J)
    for lam in (1e-6, 1e-2, 10.0):
        np.testing.assert_allclose(_damped_solver(J, r)(lam), _damped_solver(dense, r)(lam),
                                   rtol=1e-9, atol=1e-12)
    if n_g:
        JtJ = dense.T @ dense
        A, B, C = JtJ[:n_g, :n_g], JtJ[:n_g, n_g:], JtJ[n_g:, n_g:]
        np.testing.assert_allclose(J.marginal_information(), A - B @ np.linalg.solve(C, B.T),
                                   rtol=1e-9, atol=1e-9)


def test_levenberg_marquardt_block_and_dense_reach_the_same_minimum() -> None:
    # a small nonlinear least-squares problem with the bundle structure: two global parameters,
    # six per block, each row depending on the globals and its own block only
    rng = np.random.default_rng(3)
    n_b, per = 6, 20
    block = np.repeat(np.arange(n_b), per)
    xs = rng.uniform(-1, 1, n_b * per)
    truth = np.concatenate([[0.3, -0.2], rng.uniform(0.5, 1.5, 6 * n_b)])
    cols = 2 + np.arange(6 * n_b).reshape(n_b, 6)

    def model(p: np.ndarray) -> np.ndarray:
        a = p[cols][block]  # (R, 6)
        basis = np.stack([xs**2, xs**3, np.sin(2 * xs), np.cos(3 * xs), xs**4], axis=1)
        return a[:, 0] * np.exp(p[0] * xs) + p[1] * xs + 0.1 * np.sum(a[:, 1:] * basis, axis=1)

    y = model(truth) + rng.normal(0, 1e-3, xs.size)

    def fun(p: np.ndarray) -> np.ndarray:
        return model(p) - y

    def jac_dense(p: np.ndarray) -> np.ndarray:
        J = np.zeros((xs.size, p.size))
        for j in range(p.size):
            e = np.zeros_like(p)
            e[j] = 1e-7
            J[:, j] = (fun(p + e) - fun(p - e)) / 2e-7
        return J

    def jac_block(p: np.ndarray) -> BlockJacobian:
        D = jac_dense(p)
        return BlockJacobian(D[:, :2], D[np.arange(xs.size)[:, None], cols[block]], block, cols, p.size)

    x0 = truth + rng.normal(0, 0.05, truth.size)
    a = levenberg_marquardt(fun, jac_dense, x0)
    b = levenberg_marquardt(fun, jac_block, x0)
    assert a.success and b.success
    assert b.cost == pytest.approx(a.cost, rel=1e-9)
    # both stop when the cost no longer changes (1e-12 relative); in this valley (condition
    # number ~2e4) that leaves ~1e-5 between the two, far below the parameters' noise (~1e-3)
    np.testing.assert_allclose(b.x, a.x, atol=1e-4)
