"""A starting point from control theory: the Girard-Pappas interface of the linearised pair, and a
polytope relation on its error coordinates.

Both systems are linearised at their box centres (central differences of the case's own ``step``):
x' ~ A x + B u + d, xh' ~ Ah xh + Bh uh + dh, y = C x, yh = Ch xh. The matching equations of an
approximate simulation for linear systems (Girard and Pappas, 2009),

    C Pi = Ch,    A Pi + B Q = Pi Ah,    B R = Pi Bh,    B k0 = Pi dh - d,

are solved in least squares; then with the interface u = R uh + Q xh + F (x - Pi xh) + k0 the error
w = x - Pi xh moves as w' = (A + B F) w (exactly when the residual is 0). F places the closed loop's
poles at (0, ..., 0, lam) (Ackermann, one input; a discrete Riccati gain otherwise), so the output error
faces f_k = C (A + B F)^k, k < n, map onto each other: |f_k w| <= eps rho^k is invariant with room
(rho = 1/2). Where K's range on that set would leave U, each coordinate of w gets a face too, at twice
its largest image. The relation is z = min_j (b_j - |g_j (x - Pi xh)|): for the pendulum and a
double integrator this is the hand-written certificate of cases/pendulum.py (e, s = e + tau e_w).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cases.system import System


@dataclass(frozen=True)
class LinearGuess:
    """The interface K(x, xh, uh) = gains . (x, xh, uh) + bias and the relation's faces on (x, xh)."""

    gains: np.ndarray  # (m, n + nh + mh)
    bias: np.ndarray  # (m,)
    faces: np.ndarray  # (k, n + nh): rows g_j (x - Pi xh) as functions of (x, xh)
    bounds: np.ndarray  # (k,)
    residual: float  # of the matching equations (0: the linearised systems match exactly)
    lam: float
    pi: np.ndarray | None = None  # (n, nh): the relation's error coordinates are w = x - Pi xh

    def inputs_outside(self, v: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[float, np.ndarray] | None:
        """Of the rows v = (x, x_hat, u_hat) inside the guess's relation (|faces . (x, x_hat)| <= bounds),
        the share where the guess's interface, unclamped, leaves the target's input box [low, high], and its
        largest |u| per input there; None when no row is inside. Where it leaves U, K's clamp saturates and
        cannot cancel the mismatch: a target input box too small for the pair."""
        nx = self.faces.shape[1]
        inside = np.all(np.abs(v[:, :nx] @ self.faces.T) <= self.bounds, axis=1)
        if not inside.any():
            return None
        u = v[inside] @ self.gains.T + self.bias
        out = np.any((u < low) | (u > high), axis=1)
        return float(out.mean()), np.abs(u).max(axis=0)

    def target_reach(self, source_box: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
        """An outer box of the target states the relation holds for some source state in ``source_box``
        (low, high): Pi xh over the box plus the error polytope's bounding box (each coordinate's
        largest |w_i| over any n independent faces, a parallelepiped that contains the polytope, and
        over a face of w_i alone). None when the faces do not bound every error coordinate."""
        if self.pi is None:
            return None
        n = self.pi.shape[0]
        G, b = self.faces[:, :n], self.bounds
        wmax = np.full(n, np.inf)
        chain = G[:n]
        if np.linalg.matrix_rank(chain) == n:
            wmax = np.abs(np.linalg.inv(chain)) @ b[:n]
        for row, bound in zip(G[n:], b[n:]):
            nz = np.flatnonzero(row)
            if len(nz) == 1:
                wmax[nz[0]] = min(wmax[nz[0]], bound / abs(row[nz[0]]))
        if not np.all(np.isfinite(wmax)):
            return None
        lo, hi = np.asarray(source_box[0], float), np.asarray(source_box[1], float)
        centre, half = self.pi @ ((lo + hi) / 2), np.abs(self.pi) @ ((hi - lo) / 2)
        return centre - half - wmax, centre + half + wmax


def _jacobian(fn, x0: np.ndarray, u0: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B and the offset d of f(x, u) ~ A x + B u + d at (x0, u0), by central differences."""
    f0 = fn(x0[None], u0[None], np)[0]
    A = np.stack(
        [
            (fn((x0 + h * e)[None], u0[None], np)[0] - fn((x0 - h * e)[None], u0[None], np)[0]) / (2 * h)
            for e in np.eye(len(x0))
        ],
        axis=1,
    )
    B = np.stack(
        [
            (fn(x0[None], (u0 + h * e)[None], np)[0] - fn(x0[None], (u0 - h * e)[None], np)[0]) / (2 * h)
            for e in np.eye(len(u0))
        ],
        axis=1,
    )
    return A, B, f0 - A @ x0 - B @ u0


def _output_matrix(sys: System, x0: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return np.stack(
        [
            (sys.output((x0 + h * e)[None], np)[0] - sys.output((x0 - h * e)[None], np)[0]) / (2 * h)
            for e in np.eye(sys.n)
        ],
        axis=1,
    )


def _solve_matching(A, B, C, Ah, Bh, Ch):
    """Least squares for (Pi, Q, R) in the matching equations; returns them and the residual."""
    n, m = B.shape
    nh, mh = Bh.shape
    sizes = (n * nh, m * nh, m * mh)

    def residual(theta):
        Pi = theta[: sizes[0]].reshape(n, nh)
        Q = theta[sizes[0] : sizes[0] + sizes[1]].reshape(m, nh)
        R = theta[sizes[0] + sizes[1] :].reshape(m, mh)
        return np.concatenate([(C @ Pi).ravel(), (A @ Pi + B @ Q - Pi @ Ah).ravel(), (B @ R - Pi @ Bh).ravel()])

    total = sum(sizes)
    rhs = -residual(np.zeros(total))
    rhs[: C.shape[0] * nh] += Ch.ravel()
    M = np.stack([residual(e) - residual(np.zeros(total)) for e in np.eye(total)], axis=1)
    theta = np.linalg.lstsq(M, rhs, rcond=None)[0]
    res = float(np.max(np.abs(M @ theta - rhs), initial=0.0))
    return (
        theta[: sizes[0]].reshape(n, nh),
        theta[sizes[0] : sizes[0] + sizes[1]].reshape(m, nh),
        theta[sizes[0] + sizes[1] :].reshape(m, mh),
        res,
    )


def _feedback(A: np.ndarray, B: np.ndarray, lam: float) -> np.ndarray:
    """F with A + B F's poles at (0, ..., 0, lam): Ackermann for one input, else a Riccati (LQR) gain."""
    n, m = B.shape
    if m == 1:
        ctrb = np.concatenate([np.linalg.matrix_power(A, k) @ B for k in range(n)], axis=1)
        if np.linalg.matrix_rank(ctrb) == n:
            pA = np.linalg.matrix_power(A, n - 1) @ (A - lam * np.eye(n))
            return -(np.linalg.solve(ctrb.T, np.eye(n)[:, -1]) @ pA)[None, :]
    P = np.eye(n)
    for _ in range(500):  # discrete Riccati iteration, Q = I, R = I
        Kf = np.linalg.solve(np.eye(m) + B.T @ P @ B, B.T @ P @ A)
        P = np.eye(n) + A.T @ P @ (A - B @ Kf)
    return -Kf


ERROR_MAP_BITS = 12  # Pi's entries rounded to multiples of 2^-12 (exact in every product with the boxes)


def error_map(target: System, source: System) -> np.ndarray:
    """Pi of the matching equations for the pair linearised at its box centres (``C Pi = Ch``, ...; the
    least-squares solution when they cannot hold), rounded to multiples of 2^-ERROR_MAP_BITS: the map
    behind the error coordinates w = x - Pi xh, which the relation is thin along."""
    xc, uc = (target.states.low + target.states.high) / 2, (target.inputs.low + target.inputs.high) / 2
    xhc, uhc = (source.states.low + source.states.high) / 2, (source.inputs.low + source.inputs.high) / 2
    A, B, _ = _jacobian(target.step, xc, uc)
    Ah, Bh, _ = _jacobian(source.step, xhc, uhc)
    Pi = _solve_matching(A, B, _output_matrix(target, xc), Ah, Bh, _output_matrix(source, xhc))[0]
    scale = 2.0**ERROR_MAP_BITS
    Pi = np.round(Pi * scale) / scale
    if not np.all(np.isfinite(Pi)) or np.any(np.abs(Pi) > 2.0**20):
        raise ValueError("the linearised pair's matching map Pi is not finite or not bounded")
    return Pi


def error_coordinates(pi: np.ndarray) -> tuple[tuple[tuple[float, ...], ...], tuple[tuple[float, ...], ...]]:
    """(M, P) of the relation coordinates xi = (xh, x - Pi xh) over v = (x, xh) (manifest
    ``grid.coordinates``): M = [[0, I], [I, -Pi]], P = [[Pi, I], [I, 0]]. M P = I exactly for every Pi
    (its off-diagonal block is Pi - Pi), so no rounding can make P another matrix's inverse; the
    certifier checks it again in rational arithmetic."""
    n, nh = pi.shape
    D = n + nh
    M, P = np.zeros((D, D)), np.zeros((D, D))
    M[:nh, n:] = np.eye(nh)
    M[nh:, :n] = np.eye(n)
    M[nh:, n:] = -pi
    P[:n, :nh] = pi
    P[:n, nh:] = np.eye(n)
    P[n:, :nh] = np.eye(nh)
    rows = lambda a: tuple(tuple(float(v) + 0.0 for v in r) for r in a)  # noqa: E731 (+ 0.0: no -0.0 in the file)
    return rows(M), rows(P)


def linear_guess(target: System, source: System, eps: float, lam: float = 0.5, rho: float = 0.5) -> LinearGuess:
    """The guess for a pair on the given boxes (see the module doc)."""
    xc, uc = (target.states.low + target.states.high) / 2, (target.inputs.low + target.inputs.high) / 2
    xhc, uhc = (source.states.low + source.states.high) / 2, (source.inputs.low + source.inputs.high) / 2
    A, B, d = _jacobian(target.step, xc, uc)
    Ah, Bh, dh = _jacobian(source.step, xhc, uhc)
    C, Ch = _output_matrix(target, xc), _output_matrix(source, xhc)
    Pi, Q, R, res = _solve_matching(A, B, C, Ah, Bh, Ch)
    k0 = np.linalg.lstsq(B, Pi @ dh - d, rcond=None)[0]
    F = _feedback(A, B, lam)
    Acl = A + B @ F
    n = target.n
    chain = [C @ np.linalg.matrix_power(Acl, k) for k in range(n)]
    G = np.concatenate(chain, axis=0)  # (l n, n) faces on w
    b = np.concatenate([np.full(C.shape[0], eps * rho**k) for k in range(n)])
    rank_ok = np.linalg.matrix_rank(G) == n
    gains = np.concatenate([F, Q - F @ Pi, R], axis=1)
    if rank_ok:
        # The parallelepiped's support: max over {|G w| <= b} of |c w| is sum |c G^+|_k b_k.
        Gp = np.linalg.pinv(G)
        span = np.abs(F @ Gp) @ b  # |F w| on the relation
        reach = np.abs(Q) @ np.maximum(np.abs(source.states.low), np.abs(source.states.high)) + np.abs(R) @ np.maximum(
            np.abs(source.inputs.low), np.abs(source.inputs.high)
        )
        umax = np.maximum(np.abs(target.inputs.low - k0), np.abs(target.inputs.high - k0))
        if np.any(span + reach > umax):  # K would leave U on the relation: bound each w coordinate too
            img = 2 * (np.abs(Acl @ Gp) @ b)
            keep = img < np.abs(Gp) @ b
            G = np.concatenate([G, np.eye(n)[keep]], axis=0)
            b = np.concatenate([b, img[keep]])
    faces = np.concatenate([G, -G @ Pi], axis=1)
    faces[np.abs(faces) < 1e-12] = 0.0  # rounding noise of the differences, not structure
    gains[np.abs(gains) < 1e-12] = 0.0
    return LinearGuess(gains, k0, faces, b, res, lam, Pi)
