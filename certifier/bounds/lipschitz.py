"""Sound upper bounds on a ReLU network's infinity-norm Lipschitz constant (spec: "Bounds").

(a) prod_j ||W_j||_inf; (b) || |W_L| ... |W_1| ||_inf; (c) sqrt(n_in) prod_j ||W_j||_2.
ReLU and clamps are 1-Lipschitz per coordinate; scaling and bias layers count as layers. The smallest
of the three is used, rounded upward: each bound is multiplied by (1 + ROUND) and moved one float up,
which covers the rounding of the float64 products, sums and SVDs (all far below 1e-9 relative here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formats.network import Network

ROUND = 1e-9


def _up(v: float) -> float:
    return float(np.nextafter(v * (1.0 + ROUND), np.inf))


@dataclass(frozen=True)
class Bounds:
    row_sum_product: float  # (a)
    abs_product: float  # (b)
    spectral: float  # (c)

    @property
    def used(self) -> float:
        return min(self.row_sum_product, self.abs_product, self.spectral)

    @property
    def which(self) -> str:
        vals = {"a": self.row_sum_product, "b": self.abs_product, "c": self.spectral}
        return min(vals, key=vals.get)

    def to_json(self) -> dict:
        return {
            "a_row_sum_product": self.row_sum_product,
            "b_abs_product": self.abs_product,
            "c_spectral_sqrt_n": self.spectral,
            "used": self.used,
            "which": self.which,
        }


def lipschitz_bounds(net: Network) -> Bounds:
    """The three bounds of the spec for ``net`` (float64 arithmetic on the stored weights)."""
    mats = [layer.W for layer in net.affine_layers()]
    a = 1.0
    c = 1.0
    for W in mats:
        a *= float(np.max(np.sum(np.abs(W), axis=1)))
        c *= float(np.linalg.norm(W, 2))
    P = np.abs(mats[0])
    for W in mats[1:]:
        P = np.abs(W) @ P
    b = float(np.max(np.sum(P, axis=1)))
    c *= float(np.sqrt(mats[0].shape[1]))
    return Bounds(_up(a), _up(b), _up(c))
