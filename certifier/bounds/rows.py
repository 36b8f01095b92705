"""Row-wise reductions over arrays with few columns (states, outputs: 1-10 coordinates).

NumPy's reduce along a short last axis is several times slower than a loop of elementwise maxima over
the columns; C3 does it a dozen times per (cell, input) pair. NaN propagates as in ``np.max``.
"""

from __future__ import annotations

import math

import numpy as np

SHORT = 8  # up to this many columns a loop over them beats numpy's reduce (abs_sum; 3-6x at 5 columns)


def row_max(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        return a.copy()
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        np.maximum(out, a[:, j], out=out)
    return out


def row_min(a: np.ndarray) -> np.ndarray:
    return -row_max(-np.asarray(a, dtype=np.float64))


def row_max_abs(*arrays: np.ndarray) -> np.ndarray:
    """max over all columns of all arrays of |value|, per row (NaN if any is NaN). Any number of rows,
    none included (a block of the cover may hold no cell); at least one column among the arrays."""
    out = None
    for a in arrays:
        a = np.asarray(a, dtype=np.float64)
        cols = a.reshape(a.shape[0], math.prod(a.shape[1:]))  # -1 cannot be inferred with no rows
        for j in range(cols.shape[1]):
            v = np.abs(cols[:, j])
            out = v if out is None else np.maximum(out, v, out=out)
    return out


def row_sum(a: np.ndarray) -> np.ndarray:
    """The sum of each row of a 2-D array (NumPy's reduce along a short axis is 4x slower than einsum's
    loop; the order of the sum is einsum's: callers that bound a sum's rounding allow for any order)."""
    return np.einsum("ni->n", np.asarray(a, dtype=np.float64))


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_j a[n, j] b[n, j] per row (as ``np.sum(a * b, axis=1)``, without the temporary; any order)."""
    return np.einsum("ni,ni->n", np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


def abs_sum(a: np.ndarray) -> np.ndarray:
    """The sum of |a| over the last axis, in float64, in an order that depends on the number of columns
    only (callers that need a bound of the exact sum allow for any order: ``certifier.bounds.affine``)."""
    a = np.abs(np.asarray(a, dtype=np.float64))
    k = a.shape[-1]
    if k == 0 or k > SHORT:
        return np.sum(a, axis=-1)
    out = a[..., 0].copy()
    for j in range(1, k):
        out += a[..., j]
    return out
