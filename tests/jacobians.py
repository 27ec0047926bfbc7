"""A solver's block Jacobian against central differences of its residual function."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def assert_block_jacobian(fun: Callable[[np.ndarray], np.ndarray], jac: Callable, x0: np.ndarray) -> None:
    """Every column of ``jac(x0)`` (a block_solver.BlockJacobian) within 1e-6 of the largest entry of
    the central difference of ``fun`` at ``x0``; central differences carry ~1e-16 |r| / h of
    rounding (|r| ~ 1e3 weighted), hence the 1e-10 / h."""
    J = jac(x0)
    dense = np.zeros(J.shape)
    dense[:, :J.globals_.shape[1]] = J.globals_
    dense[np.arange(J.shape[0])[:, None], J.cols[J.row_block]] = J.blocks
    for j in range(x0.size):
        h = 1e-5 * max(abs(x0[j]), 1e-2)
        e = np.zeros_like(x0)
        e[j] = h
        col = (fun(x0 + e) - fun(x0 - e)) / (2 * h)
        assert np.abs(col - dense[:, j]).max() <= 1e-6 * np.abs(col).max() + 1e-10 / h, j
