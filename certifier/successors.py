"""Successor sets of a leaf bounded through the closed loop, with correlations kept (affine arithmetic).

The Lipschitz and interval forms of C3 bound the target successor f(x, u) by a box around f at the
centre whose radius adds L_x r_x and L_u kappa: the interface's whole range over the leaf is charged as
if u could take any value in it at any x. An interface that cancels a mismatch (u moves *with* x) is
then charged twice for the same motion. Here the leaf is an affine form over its own coordinates
(one noise symbol per dimension of x, x_hat, u_hat), K is replaced by its linear relaxation over the
leaf (``certifier.relaxation.linear_bounds_form``: lower and upper linear functions, their gap and the
deployed float32 error e_K as a remainder, then K's trailing clamps), and the case's own ``step`` and
``output`` are evaluated on those forms (``certifier.affine``). The result encloses every exact
successor (f(x, u), f_hat(x_hat, u_hat)) of the leaf for every u the deployed K can return there, so:

* (b): the form's range inside X with margin delta;
* (c): the range of h(y) - h_hat(y_hat), evaluated on the forms, within eps - delta;
* (d): z's linear relaxation minimised over the form (its first layer's pre-activations from the form
  itself), above delta;
* exemption: the source successor's range misses X_hat by more than delta in some coordinate;

each a sound bound on the same exact quantity the Lipschitz margin bounds, taken where tighter.
A case whose code affine arithmetic does not model (``affine.Unsupported``) simply gets none of this.
At every leaf's centre the forms must hold nsr's own float64 evaluation of f, f_hat and h - h_hat at the
centre's successors (within their case-rounding allowances): a row where they do not is counted as a
mismatch and gets no closed-loop bound.
"""

from __future__ import annotations

import numpy as np

from certifier import affine
from certifier import margins as M
from certifier.affine import Form
from certifier.relaxation import _split_tail, linear_bounds_form, linear_lower_form, supports
from certifier.rows import row_max, row_min
from formats.network import blocked, up


def available(p) -> str | None:
    """None when the closed loop can be bounded for this problem; else the reason it cannot."""
    if not (supports(p.k) and supports(p.z)):
        return "the networks are not affine/ReLU chains"
    c = np.r_[(p.target.states.low + p.target.states.high) / 2, (p.source.states.low + p.source.states.high) / 2]
    c = np.r_[c, (p.source.inputs.low + p.source.inputs.high) / 2][None, :]
    try:
        _forms(p, c, np.full_like(c, 1e-3))
    except Exception as exc:  # noqa: BLE001 - any failure of the case's code on forms: not available
        return f"the case's dynamics are not supported by affine arithmetic ({type(exc).__name__}: {exc})"
    return None


def _interface(p, v: Form, lo: np.ndarray, hi: np.ndarray) -> Form:
    """The deployed K over the leaf: midpoint of its linear bounds, plus half their gap, plus e_K, clamped."""
    outs = []
    for j in range(p.k.out_dim):
        lam_lo, off_lo, lam_hi, off_hi = linear_bounds_form(p.k, lo, hi, j)
        low = v.dot(lam_lo) + off_lo
        high = v.dot(lam_hi) + off_hi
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
    v = Form.box(c, hw)
    lo, hi = np.nextafter(c - hw, -np.inf), np.nextafter(c + hw, np.inf)
    with np.errstate(all="ignore"):
        u = _interface(p, v, lo, hi)
        y = _as_form(p.target.step(v[:, :n], u, affine.xp), v, (len(c), n))
        yh = _as_form(p.source.step(v[:, n:ns], v[:, ns:], affine.xp), v, (len(c), nh))
    return u, y, yh


def _holds(f: Form, value: np.ndarray, allow: np.ndarray) -> np.ndarray:
    """Per row: the form at the centre (noise 0) holds ``value`` up to ``allow`` (case rounding)."""
    r = up(f.e + allow[:, None] + M.arithmetic(f.c, value, f.e))
    with np.errstate(invalid="ignore"):
        return np.all(np.abs(value - f.c) <= r, axis=1)


def source_exempt(p, c, hw, yh, yh_round) -> tuple[np.ndarray, np.ndarray]:
    """(exempt, mismatch) per row: every source successor of the leaf misses X_hat by more than delta
    (the form's range beyond a face), and rows whose form does not hold the centre's f_hat."""
    n, nh = p.target.n, p.source.n
    ns = n + nh
    S_low, S_high = p.source.states.low, p.source.states.high
    dl = M.delta(p)

    def one(c, hw, yh, yh_round):
        try:
            with np.errstate(all="ignore"):
                v = Form.box(c, hw)
                f = _as_form(p.source.step(v[:, n:ns], v[:, ns:], affine.xp), v, (len(c), nh))
        except Exception:  # noqa: BLE001 - the probe passed; a later failure only withholds the bound
            return np.zeros(len(c)), np.ones(len(c))
        lo, hi = f.lower(), f.upper()
        gap = np.maximum(S_low - hi, lo - S_high)
        beyond = row_max(gap - dl - M.arithmetic(gap, dl, S_low, S_high))
        ok = _holds(f, yh, yh_round)
        return (ok & (beyond > 0)).astype(float), (~ok).astype(float)

    if len(c) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    ex, bad = blocked(one, c, hw, yh, yh_round)
    return ex > 0, bad > 0


def margins(p, c, hw, y, yh, y_round, yh_round):
    """(mb, mc, md, mismatch) per row from the closed-loop successor forms (NaN where not bounded)."""
    X_low, X_high = p.target.states.low, p.target.states.high
    t, s = p.target, p.source
    dl = M.delta(p)

    def one(c, hw, y, yh, y_round, yh_round):
        nan = np.full(len(c), np.nan)
        try:
            _, fy, fyh = _forms(p, c, hw)
            with np.errstate(all="ignore"):
                diff = _as_form(t.output(fy, affine.xp), fy, (len(c), t.l)) - _as_form(
                    s.output(fyh, affine.xp), fyh, (len(c), s.l)
                )
        except Exception:  # noqa: BLE001 - the probe passed; a later failure only withholds the bound
            return nan, nan, nan, np.ones(len(c))
        with np.errstate(all="ignore"):
            hy, hyh = t.output(y, np), s.output(yh, np)
            dnum = hy - hyh
        h_round = M.case_rounding(hy, y) + M.case_rounding(hyh, yh)
        ok = _holds(fy, y, y_round) & _holds(fyh, yh, yh_round) & _holds(diff, dnum, h_round)
        with np.errstate(invalid="ignore"):
            lo, hi = fy.lower(), fy.upper()
            room = np.minimum(lo - X_low, X_high - hi)
            room = row_min(room - M.arithmetic(room, X_low, X_high))
            mb = room - dl - M.arithmetic(room, dl)
            err = row_max(np.maximum(np.abs(diff.lower()), np.abs(diff.upper())))
            mc = p.eps - dl - err - M.arithmetic(p.eps, dl, err)
            zlo = linear_lower_form(p.z, affine.concatenate([fy, fyh], axis=1))
            md = zlo - dl - M.arithmetic(zlo, dl)
        keep = ok & np.isfinite(mb) & np.isfinite(mc) & np.isfinite(md)
        return np.where(keep, mb, np.nan), np.where(keep, mc, np.nan), np.where(keep, md, np.nan), (~ok).astype(float)

    if len(c) == 0:
        e = np.zeros(0)
        return e, e, e, np.zeros(0, bool)
    mb, mc, md, bad = blocked(one, c, hw, y, yh, y_round, yh_round)
    return mb, mc, md, bad > 0


__all__ = ["available", "margins", "source_exempt"]
