"""Successor sets of a leaf bounded through the closed loop, with correlations kept (affine arithmetic).

The Lipschitz and interval forms of C3 bound the target successor f(x, u) by a box around f at the
centre whose radius adds L_x r_x and L_u kappa: the interface's whole range over the leaf is charged as
if u could take any value in it at any x. An interface that cancels a mismatch (u moves *with* x) is
then charged twice for the same motion. Here the leaf is an affine form over its own coordinates
(one noise symbol per dimension of x, x_hat, u_hat), K is replaced by its linear relaxation over the
leaf (``certifier.bounds.relaxation.linear_bounds_form``: lower and upper linear functions, their gap and the
deployed float32 error e_K as a remainder, then K's trailing clamps), and the case's own ``step`` and
``output`` are evaluated on those forms (``certifier.bounds.affine``). The result encloses every exact
successor (f(x, u), f_hat(x_hat, u_hat)) of the leaf for every u the deployed K can return there, so:

* (b): the form's range inside X with margin delta;
* (c): the range of h(y) - h_hat(y_hat), evaluated on the forms, within eps - delta;
* (d): z's linear relaxation minimised over the form (its first layer's pre-activations from the form
  itself), above delta;
* exemption: the source successor's range misses X_hat by more than delta in some coordinate;

each a sound bound on the same exact quantity the Lipschitz margin bounds, taken where tighter.
A case whose code affine arithmetic does not model (``affine.Unsupported``) simply gets none of this.
The forms are audited where they are used, as the declared constants are: at a fixed set of points of
every leaf whose closed-loop bounds are computed (its centre, four pulled-in corners and eight Halton
points, the same in every leaf's own coordinates: :func:`audit_noise`), nsr's own float64 f, f_hat and
h - h_hat (K evaluated in float64 at the point) must lie inside the forms' enclosures at that point,
within their case-rounding allowances. A row where they do not gets no closed-loop bound, and the worst
such point fails C1 (a case whose code computes another function under forms is not one function).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cases.system import closed_loop_step
from certifier import margins as M
from certifier.bounds import affine
from certifier.bounds.affine import Form
from certifier.bounds.relaxation import _split_tail, linear_bounds_form, linear_lower_form, supports
from certifier.bounds.rows import row_max, row_min
from formats.network import blocked, up, widen


def available(p) -> str | None:
    """None when the closed loop can be bounded for this problem; else the reason it cannot."""
    if not (supports(p.k) and supports(p.z)):
        return "the networks are not affine/ReLU chains"
    c = np.r_[(p.target.states.low + p.target.states.high) / 2, (p.source.states.low + p.source.states.high) / 2]
    c = np.r_[c, (p.source.inputs.low + p.source.inputs.high) / 2][None, :]
    fr = _frame(p)
    if fr is not None:  # the same centre in the leaves' coordinates (approximately: a probe)
        c[:, : fr.dim] = c[:, : fr.dim] @ fr.M.T
    try:
        _forms(p, c, np.full_like(c, 1e-3))
    except Exception as exc:  # noqa: BLE001 - any failure of the case's code on forms: not available
        return f"the case's dynamics are not supported by affine arithmetic ({type(exc).__name__}: {exc})"
    return None


def _frame(p):
    """The problem's relation coordinates (``certifier.cover.coordinates.Frame``), None when leaves are boxes of
    (x, x_hat): then a leaf's rows (centres, half-widths) are in (x, x_hat, u_hat), else in (xi, u_hat)."""
    return None if p.refine is None else p.refine.frame


def _leaf(p, c: np.ndarray, hw: np.ndarray) -> tuple[Form, np.ndarray, np.ndarray]:
    """(form, lo, hi): the leaves with centres ``c`` and half-widths ``hw`` as affine forms over (x, x_hat,
    u_hat), one noise symbol per leaf dimension, and a box [lo, hi] holding every point of each (K's
    relaxation is computed over it): the boxes themselves, or with relation coordinates the
    parallelepipeds and their (unclipped) bounding boxes."""
    fr = _frame(p)
    if fr is None:
        return (Form.box(c, hw), *widen(c, hw))
    D = fr.dim
    lo, hi = fr.boxes(c[:, :D], hw[:, :D])
    ulo, uhi = widen(c[:, D:], hw[:, D:])
    return fr.form(c, hw), np.concatenate([lo, ulo], axis=1), np.concatenate([hi, uhi], axis=1)


def _interface(p, v: Form, lo: np.ndarray, hi: np.ndarray) -> Form:
    """The deployed K over the leaf: midpoint of its linear bounds, plus half their gap, plus e_K, clamped."""
    outs = []
    for j in range(p.k.out_dim):
        lam_lo, off_lo, lam_hi, off_hi = linear_bounds_form(p.k, lo, hi, j)
        base = v.dot(lam_lo)
        # The same coefficients on both sides (no unstable ReLU, an affine K): the product once.
        low = base + off_lo
        high = (base if np.array_equal(lam_lo, lam_hi) else v.dot(lam_hi)) + off_hi
        mid = (low + high) * 0.5
        gap = ((high - low) * 0.5).upper()
        outs.append(Form(mid.c, mid.g, up(mid.e + np.maximum(gap, 0.0))))
    u = affine.stack(outs, axis=1)
    for clamp in _split_tail(p.k)[1]:
        u = u.clip(clamp.low, clamp.high)
    return Form(u.c, u.g, up(u.e + M.k_rounding(p)))


def _as_form(v, like: Form, shape: tuple[int, ...]) -> Form:
    f = v if isinstance(v, Form) else like._like(v)
    if f.shape != shape:
        raise affine.Unsupported(f"the case returned shape {f.shape}, expected {shape}")
    return f


def _forms(p, c: np.ndarray, hw: np.ndarray) -> tuple[Form, Form, Form]:
    """(u, y, y_hat) forms over the leaves with centres ``c`` and half-widths ``hw`` (rows (N, D))."""
    n, nh = p.target.n, p.source.n
    ns = n + nh
    v, lo, hi = _leaf(p, c, hw)
    with np.errstate(all="ignore"):
        u = _interface(p, v, lo, hi)
        y = _as_form(p.target.step(v[:, :n], u, affine.xp), v, (len(c), n))
        yh = _as_form(p.source.step(v[:, n:ns], v[:, ns:], affine.xp), v, (len(c), nh))
    return u, y, yh


HALTON_BASES_FIRST = 3  # Halton bases are the primes from 3 on: no audit coordinate is a dyadic fraction
PULL_IN = 1.0 - 2.0**-10  # corners pulled into the leaf, so a rounded point never leaves it
CORNERS = 4
HALTON = 8


def _primes(count: int, first: int) -> list[int]:
    out, n = [], first
    while len(out) < count:
        if all(n % p for p in range(2, int(n**0.5) + 1)):
            out.append(n)
        n += 1
    return out


def _halton(index: int, base: int) -> float:
    """The radical inverse of ``index`` in ``base``, as one correctly rounded division (the same everywhere)."""
    num, den = 0, 1
    while index:
        index, digit = divmod(index, base)
        num, den = num * base + digit, den * base
    return num / den


@functools.cache
def _audit_noise(d: int) -> np.ndarray:
    out = audit_noise(d)
    out.flags.writeable = False
    return out


def audit_noise(d: int) -> np.ndarray:
    """The audit points of a leaf in its noise coordinates (rows in [-1, 1]^d): the centre, four corners
    (all +, all -, alternating from + and from -) pulled in by 2^-10, and Halton points 1..8 in the prime
    bases from 3 (non-dyadic: none sits on a centre or edge of the leaf's own subdivisions). The same on
    every machine (integer arithmetic and one correctly rounded division per coordinate)."""
    alt = np.where(np.arange(d) % 2 == 0, 1.0, -1.0)
    corners = np.stack([np.ones(d), -np.ones(d), alt, -alt]) * PULL_IN
    bases = _primes(d, HALTON_BASES_FIRST)
    halton = np.array([[2.0 * _halton(j, b) - 1.0 for b in bases] for j in range(1, HALTON + 1)])
    return np.vstack([np.zeros((1, d)), corners, halton])  # Halton points lie in [-7/9, 7/9]: inside


FUNCTIONS = ("f", "f_hat", "h - h_hat")  # what a miss names: index 0, 1, 2


@dataclass(frozen=True)
class _Noise:
    """The audit points of a batch of leaves in their noise coordinates: the same points ``eps`` (P, D) in
    every leaf, ``live`` (N, D) the dimensions wide enough to resolve in float64 (a thin one keeps the
    centre's coordinate: noise 0 there; None when all are), and ``fuzz`` (N, D) a bound, for every point
    at once, on how far the noise of the computed point lies from the one it was computed from."""

    eps: np.ndarray
    live: np.ndarray | None
    fuzz: np.ndarray


def _points(c: np.ndarray, hw: np.ndarray, frame=None) -> tuple[np.ndarray, _Noise]:
    """(points, noise): per row of ``c``, ``hw`` (N, D) and audit point j, the point v = c + hw * noise
    (rows j-major: (P * N, D)), and the noise used (:class:`_Noise`). The computed v_d is within
    u (|v_d| + hw_d) of the exact one, |v_d| <= |c_d| + hw_d, so its noise is within u (|c_d| + 2 hw_d) / hw_d
    of eps: ``fuzz`` is 4 times that (room for its own rounding; half-widths are at least 2^-901, as every
    manifest's steps are at least 2^-900, so 8 u hw does not underflow; if it did, the tolerance would only
    shrink: a miss reported, never one hidden)."""
    eps = _audit_noise(c.shape[1])  # (P, D), computed once per D
    if frame is not None:  # the points P (c + hw eps) of parallelepipeds, their fuzz through M
        pts, live, fuzz = frame.points(c, hw, eps)
        return pts, _Noise(eps, live, fuzz)
    thin = hw <= 2.0**-30 * np.abs(c)
    live = ~thin if thin.any() else None
    noise = eps[:, None, :] if live is None else np.where(live[None], eps[:, None, :], 0.0)  # (P, N or 1, D)
    v = c[None] + hw[None] * noise
    with np.errstate(divide="ignore", invalid="ignore"):
        fuzz = 4 * affine.U * (np.abs(c) + 2 * hw) / hw
    fuzz = np.where(thin, 0.0, fuzz)
    return v.reshape(-1, c.shape[1]), _Noise(eps, live, fuzz)


def _at(f: Form, nz: _Noise) -> tuple[np.ndarray, np.ndarray]:
    """(centre, radius) of the form's set at the audit points (P, N, S): c + g . noise, within its
    remainder, the noise's own uncertainty and the rounding of that dot product. The points are shared by
    every row, so both products over the points are one matrix product each."""
    g = f.g if nz.live is None else np.where(nz.live[:, None, :], f.g, 0.0)  # noise 0 in thin dimensions
    N, S, k = g.shape
    P = len(nz.eps)

    def at_points(h: np.ndarray, e: np.ndarray) -> np.ndarray:  # sum_k h[n, s, k] e[p, k] as (P, N, S)
        return (h.reshape(N * S, k) @ e.T).T.reshape(P, N, S)

    # The dot product's rounding, in any order: gamma (|c| + |g| . |noise|), with two more roundings'
    # room for computing that bound; |g| . fuzz (fuzz has 4x room itself) is the same at every point.
    gam = affine._gamma(f.k + 2)
    ag = np.abs(g)
    centre = f.c[None] + at_points(g, nz.eps)
    rad = (f.e + gam * np.abs(f.c) + np.einsum("nsk,nk->ns", ag, nz.fuzz))[None] + gam * at_points(ag, np.abs(nz.eps))
    return centre, up(rad)


def _misses(parts: list[tuple[Form, np.ndarray, np.ndarray]], nz: _Noise) -> list[np.ndarray]:
    """Per part (form, value (P * N, S), allowance (P * N,)) and per (point, row): how far ``value`` lies
    outside the form's set at the point, beyond the allowance; > 0 is a miss, +inf a non-finite value.
    NaN never hides a miss. The parts' forms (one evaluation, the same symbols) are read in one pass."""
    P, N = len(nz.eps), len(nz.fuzz)
    forms = [f for f, _, _ in parts]
    values = [v.reshape(P, N, -1) for _, v, _ in parts]
    widths = [v.shape[2] for v in values]
    f = forms[0] if len(forms) == 1 else affine.concatenate(forms, axis=1)
    centre, rad = _at(f, nz)
    value = values[0] if len(values) == 1 else np.concatenate(values, axis=2)
    allow = np.concatenate(
        [np.broadcast_to(a.reshape(P, N, 1), (P, N, w)) for (_, _, a), w in zip(parts, widths)], axis=2
    )
    with np.errstate(invalid="ignore", over="ignore"):
        tol = M.arithmetic(centre, value, rad)
        tol += rad
        tol += allow
        gap = value - centre
        np.abs(gap, out=gap)
        gap -= up(tol)
        gap = np.where(np.isfinite(value), gap, np.inf)
    out, first = [], 0
    for w in widths:  # the largest gap per part: a loop over its few coordinates beats numpy's reduce; NaN kept
        g = gap[:, :, first].copy()
        for j in range(first + 1, first + w):
            np.maximum(g, gap[:, :, j], out=g)
        out.append(g)
        first += w
    return out


@dataclass
class Audit:
    """Per row: whether the case's float64 code left its forms at some audit point, and the worst such
    point (which function, by how much, where)."""

    miss: np.ndarray  # bool (N,)
    excess: np.ndarray  # (N,) the largest gap (+inf: a non-finite value), -inf where no point was audited
    function: np.ndarray  # (N,) index into FUNCTIONS of that gap
    point: np.ndarray  # (N, D) the point of that gap

    @staticmethod
    def none(n: int, d: int) -> Audit:
        return Audit(np.zeros(n, bool), np.full(n, -np.inf), np.zeros(n, np.int64), np.zeros((n, d)))

    @staticmethod
    def of(gaps: list[np.ndarray], points: np.ndarray, rows: np.ndarray) -> Audit:
        """From per-function gaps (P, N) at ``points`` (P * N, D), audited on rows where ``rows`` holds."""
        G = np.stack(gaps)  # (F, P, N)
        F, P, N = G.shape
        G = np.where(np.isnan(G), np.inf, G)  # a gap that could not be computed is a miss (argmax stops at NaN)
        G = np.where(rows[None, None, :], G, -np.inf)
        flat = G.transpose(2, 0, 1).reshape(N, F * P)
        best = np.argmax(flat, axis=1)  # the first of equal gaps: deterministic
        excess = flat[np.arange(N), best]
        fn, pt = np.divmod(best, P)
        point = points.reshape(P, N, -1)[pt, np.arange(N)]
        return Audit(excess > 0, excess, fn, point)


def _audited_forms(p, c: np.ndarray, hw: np.ndarray, source_only: bool = False):
    """The forms (u, y, y_hat, h(y) - h_hat(y_hat)) over the leaves with centres ``c`` and half-widths
    ``hw``, with the audit's gaps of f, f_hat and h - h_hat at the audit points (for :meth:`Audit.of`;
    with ``source_only`` only y_hat's form and gap, f's gap -inf)."""
    n, nh = p.target.n, p.source.n
    ns = n + nh
    t, s = p.target, p.source
    pts, nz = _points(c, hw, _frame(p))
    with np.errstate(all="ignore"):
        if source_only:
            v = _leaf(p, c, hw)[0]
            fyh = _as_form(s.step(v[:, n:ns], v[:, ns:], affine.xp), v, (len(c), nh))
            yh = s.step(pts[:, n:ns], pts[:, ns:], np)
            gaps = _misses([(fyh, yh, M.case_rounding(yh, pts[:, n:ns], pts[:, ns:]))], nz)
            gaps = [np.full_like(gaps[0], -np.inf), gaps[0]]
            return (None, None, fyh, None), gaps, pts
        fu, fy, fyh = _forms(p, c, hw)
        diff = _as_form(t.output(fy, affine.xp), fy, (len(c), t.l)) - _as_form(
            s.output(fyh, affine.xp), fyh, (len(c), s.l)
        )
        k, y, yh = closed_loop_step(t, s, p.interface, pts[:, :n], pts[:, n:ns], pts[:, ns:])
        y_round = M.case_rounding(y, pts[:, :n], k)
        yh_round = M.case_rounding(yh, pts[:, n:ns], pts[:, ns:])
        hy, hyh = t.output(y, np), s.output(yh, np)
        # h at the computed successors: within L_h c(y) of h at the exact ones, plus h's own rounding
        h_round = (
            M.case_rounding(hy, y) + M.case_rounding(hyh, yh) + up(t.lipschitz.h * y_round + s.lipschitz.h * yh_round)
        )
        gaps = _misses([(fy, y, y_round), (fyh, yh, yh_round), (diff, hy - hyh, h_round)], nz)
    return (fu, fy, fyh, diff), gaps, pts


def _audit_arrays(a: Audit) -> tuple[np.ndarray, ...]:
    return a.miss.astype(float), a.excess, a.function.astype(float), a.point


def _audit_from(miss, excess, function, point) -> Audit:
    return Audit(miss > 0, excess, function.astype(np.int64), point)


def source_exempt(p, c, hw) -> tuple[np.ndarray, Audit]:
    """(exempt, audit) per row: every source successor of the leaf misses X_hat by more than delta (the
    form's range beyond a face), and the audit of the form of f_hat (a row that misses is not exempt)."""
    S_low, S_high = p.source.states.low, p.source.states.high
    dl = M.delta(p)
    d = c.shape[1]

    def one(c, hw):
        try:
            (_, _, f, _), gaps, pts = _audited_forms(p, c, hw, source_only=True)
        except Exception:  # noqa: BLE001 - the probe passed; a later failure only withholds the bound
            return (np.zeros(len(c)), *_audit_arrays(Audit.none(len(c), d)))
        lo, hi = f.lower(), f.upper()
        gap = np.maximum(S_low - hi, lo - S_high)
        beyond = row_max(gap - dl - M.arithmetic(gap, dl, S_low, S_high))
        used = beyond > 0
        audit = Audit.of(gaps, pts, used)
        return ((used & ~audit.miss).astype(float), *_audit_arrays(audit))

    if len(c) == 0:
        return np.zeros(0, bool), Audit.none(0, d)
    ex, *rest = blocked(one, c, hw)
    return ex > 0, _audit_from(*rest)


def margins(p, c, hw):
    """(mb, mc, md, audit) per row from the closed-loop successor forms (NaN where not bounded: the forms
    could not be evaluated, a margin is not finite, or the audit found the case's code outside them)."""
    X_low, X_high = p.target.states.low, p.target.states.high
    dl = M.delta(p)
    d = c.shape[1]

    def one(c, hw):
        nan = np.full(len(c), np.nan)
        try:
            (_, fy, fyh, diff), gaps, pts = _audited_forms(p, c, hw)
        except Exception:  # noqa: BLE001 - the probe passed; a later failure only withholds the bound
            return (nan, nan, nan, *_audit_arrays(Audit.none(len(c), d)))
        with np.errstate(invalid="ignore"):
            lo, hi = fy.lower(), fy.upper()
            room = np.minimum(lo - X_low, X_high - hi)
            room = row_min(room - M.arithmetic(room, X_low, X_high))
            mb = room - dl - M.arithmetic(room, dl)
            err = row_max(np.maximum(np.abs(diff.lower()), np.abs(diff.upper())))
            mc = p.eps - dl - err - M.arithmetic(p.eps, dl, err)
            zlo = linear_lower_form(p.z, affine.concatenate([fy, fyh], axis=1))
            md = zlo - dl - M.arithmetic(zlo, dl)
        finite = np.isfinite(mb) & np.isfinite(mc) & np.isfinite(md)
        audit = Audit.of(gaps, pts, finite)
        keep = finite & ~audit.miss
        return (
            np.where(keep, mb, np.nan),
            np.where(keep, mc, np.nan),
            np.where(keep, md, np.nan),
            *_audit_arrays(audit),
        )

    if len(c) == 0:
        e = np.zeros(0)
        return e, e, e, Audit.none(0, d)
    mb, mc, md, *rest = blocked(one, c, hw)
    return mb, mc, md, _audit_from(*rest)


__all__ = ["FUNCTIONS", "Audit", "audit_noise", "available", "margins", "source_exempt"]
