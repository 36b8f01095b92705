"""Relation coordinates (spec v1.6, manifest ``grid.coordinates``): cells that are boxes in xi = M v.

A relation that is thin along a direction such as e = th - th_hat is straddled by every axis-aligned cell
of (x, x_hat) near its boundary. In coordinates xi = M v (v = (x, x_hat)) chosen along the relation, the
cover's root cells and leaves are boxes of xi; in v a leaf is the parallelepiped P (xi_c + diag(r) eps),
eps in [-1, 1]^D, with P = M^-1 exactly (the manifest is refused otherwise). This module is that map:

* the root box Xi: the interval hull of M (X x X_hat), computed exactly in rational arithmetic and
  rounded outward, so every v of X x X_hat has M v in Xi and v = P (M v): the leaves of Xi's grid cover
  X x X_hat (their parallelepipeds may reach outside it; those points are checked too, conservatively);
* a leaf's bounding box in v (outward, by the affine layer P's rigorous interval bound), and that box
  intersected with X x X_hat: every point of R in the leaf lies in it, so every box-based bound of C3
  (Lipschitz, interval, linear) runs on it unchanged (an empty intersection holds no point of R);
* the leaf as an affine form in v (``certifier.bounds.affine``), which the out test, the drop test and the closed
  loop use: it keeps the parallelepiped's shape, which is where the gain is;
* the audit points of a leaf in v and the bound on their noise's uncertainty (through M, the exact inverse).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from cases.system import Box
from certifier.bounds import affine
from certifier.bounds.affine import Form
from formats.errors import FormatError
from formats.manifest import MAX_CELLS_PER_DIMENSION, MIN_STEP, Coordinates
from formats.network import Affine, above, gamma, widen

U = 2.0**-53


@dataclass(frozen=True)
class Frame:
    """The change of coordinates of a certificate: xi = M v and v = P xi over v = (x, x_hat) (D = n + nh)."""

    M: np.ndarray
    P: np.ndarray
    n: int
    nh: int
    low: np.ndarray  # X x X_hat
    high: np.ndarray
    root: Box  # Xi, the outward hull of M (X x X_hat)

    @staticmethod
    def of(coords: Coordinates, states: Box, source_states: Box, step: float, file: str = "manifest.json") -> Frame:
        """The frame of a manifest's (already checked: M P = I exactly) ``grid.coordinates`` over X x X_hat;
        FormatError when Xi cannot be gridded at ``step`` (a width below 2^-900 or over 2^40 cells)."""
        M = np.array(coords.matrix, dtype=np.float64)
        P = np.array(coords.inverse, dtype=np.float64)
        low = np.r_[states.low, source_states.low].astype(np.float64)
        high = np.r_[states.high, source_states.high].astype(np.float64)
        lo, hi = [], []
        for row in coords.matrix:  # exact: sum over j of min / max of M_ij [low_j, high_j], then outward
            a = sum(
                (
                    min(Fraction(m) * Fraction(float(l)), Fraction(m) * Fraction(float(h)))
                    for m, l, h in zip(row, low, high)
                ),
                Fraction(0),
            )
            b = sum(
                (
                    max(Fraction(m) * Fraction(float(l)), Fraction(m) * Fraction(float(h)))
                    for m, l, h in zip(row, low, high)
                ),
                Fraction(0),
            )
            lo.append(_down(a))
            hi.append(_up(b))
        root = Box(np.array(lo), np.array(hi))
        for i, w in enumerate(root.width.tolist()):
            if not w >= MIN_STEP or not w / step < float(MAX_CELLS_PER_DIMENSION):
                raise FormatError(
                    file,
                    f"grid.coordinates.matrix[{i}]",
                    f"maps X x X_hat onto a width of {w!r}, which grid.state_step = {step!r} cannot grid "
                    "(widths below 2**-900 or over 2**40 cells are refused)",
                )
        return Frame(M, P, states.dim, source_states.dim, low, high, root)

    @property
    def dim(self) -> int:
        return int(self.M.shape[0])

    def boxes(self, c: np.ndarray, hw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) per leaf (xi centres ``c``, half-widths ``hw``, rows (N, D)): a box in v holding the whole
        parallelepiped P [c - hw, c + hw], rounded outward (the interval bound of the affine layer P)."""
        lo, hi = widen(c, hw)
        return Affine(self.P, np.zeros(self.dim)).interval(lo, hi)

    def clipped(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre, half-width, empty) of each box [lo, hi] intersected with X x X_hat: the centre lies in
        the intersection, the half-width reaches both its ends (rounded up); ``empty`` where it is empty."""
        a, b = np.maximum(lo, self.low), np.minimum(hi, self.high)
        empty = np.any(a > b, axis=1)  # NaN ends are not empty: they stay NaN and fail as non-finite
        b = np.where(empty[:, None], a, b)
        c = (a + b) / 2.0  # in [a, b]: rounding is monotone
        hw = above(np.maximum(c - a, b - c))
        return c, hw, empty

    def form(self, c: np.ndarray, hw: np.ndarray) -> Form:
        """The leaves (rows (N, D + m): xi, then u_hat) as affine forms in v, u_hat: P (c + diag(hw) eps) in
        the state part, the box in the input part, one noise symbol per column."""
        D = self.dim
        box = Form.box(c, hw)
        v = box[:, :D].affine(self.P)
        return affine.concatenate([v, box[:, D:]], axis=1) if c.shape[1] > D else v

    def points(
        self, c: np.ndarray, hw: np.ndarray, eps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """(points, live, fuzz): the leaves' points at noise ``eps`` (P, D + m) in v, u_hat (rows point-major,
        (P * N, D + m)); ``live`` (N, D + m) the noise coordinates used (None: all; an input coordinate too
        thin to resolve in float64 keeps the centre, noise 0, as for boxes); and per row and noise
        coordinate a bound, for every point at once, on how far the noise of the computed point lies from
        the one used. A computed state point w = fl(P fl(c + hw eps)) is exactly P xi' with xi' = M w (M P = I
        exactly), and |xi' - (c + hw eps)| = |M (w - P (c + hw eps))| <= |M| |P| (|c| + hw) (3u + 2 gamma_D):
        the fuzz is that over hw, times 4 (room for computing it); an input coordinate's is 4u (|c| + 2 hw) /
        hw, as for boxes (xi's widths are at least 2^-900: the manifest refuses narrower ones)."""
        D = self.dim
        Pn, N = len(eps), len(c)
        thin = hw[:, D:] <= 2.0**-30 * np.abs(c[:, D:])
        xi = c[None, :, :D] + hw[None, :, :D] * eps[:, None, :D]  # (P, N, D)
        parts = [xi @ self.P.T]
        if c.shape[1] > D:
            noise = np.where(thin[None], 0.0, eps[:, None, D:])
            parts.append(c[None, :, D:] + hw[None, :, D:] * noise)
        pts = np.concatenate(parts, axis=2).reshape(Pn * N, -1)
        mag = (np.abs(c[:, :D]) + hw[:, :D]) @ np.abs(self.P).T @ np.abs(self.M).T
        with np.errstate(divide="ignore", invalid="ignore"):
            fx = 4 * (3 * U + 2 * gamma(D + 2, U)) * mag / hw[:, :D]
            fu = np.where(thin, 0.0, 4 * U * (np.abs(c[:, D:]) + 2 * hw[:, D:]) / hw[:, D:])
        live = None
        if thin.any():
            live = np.concatenate([np.ones((N, D), bool), ~thin], axis=1)
        return pts, live, np.concatenate([fx, fu], axis=1)

    def half_widths(self, hw: np.ndarray) -> np.ndarray:
        """An upper bound of the half-widths in (x, x_hat) of every leaf's box (:meth:`boxes`, then
        :meth:`clipped`) for xi half-widths at most ``hw`` (D,) anywhere in Xi (the cover's reach for z's
        rounding bound, and C0's output slack of the finest leaves). ``boxes`` is P's interval bound:
        |P| hw (1 + gamma_D) plus rounding slack of at most (D + 16) u |P| (|xi| + hw) (the ends' widening,
        the centre's rounding, gamma_(D+5) of the magnitudes, the outward gap), and the clipped box adds
        a few ulps; this takes 16 (D + 8) u |P| (|xi| + hw), |xi| at most Xi's magnitude."""
        D = self.dim
        A = np.abs(self.P)
        mag = np.maximum(np.abs(self.root.low), np.abs(self.root.high))
        return above((A @ hw) * (1 + 2 * gamma(D + 2, U)) + 16 * (D + 8) * U * (A @ (mag + hw)))

    def to_json(self) -> dict:
        return {"matrix": self.M.tolist(), "inverse": self.P.tolist(), "root": self.root.to_json()}


def _down(q: Fraction) -> float:
    f = float(q)
    return f if Fraction(f) <= q else float(np.nextafter(f, -np.inf))


def _up(q: Fraction) -> float:
    f = float(q)
    return f if Fraction(f) >= q else float(np.nextafter(f, np.inf))


__all__ = ["Frame"]
