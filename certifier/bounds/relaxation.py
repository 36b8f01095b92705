"""Bounds of a network's scalar output over boxes: interval propagation (IBP) and a linear relaxation of
the ReLUs propagated backwards (CROWN-style, with IBP's pre-activation bounds), both in NumPy and both
rigorous in floating point.

``interval_bounds(net, lo, hi)`` encloses the exact image of each box (rows of ``lo``/``hi``), rounded
outward (``formats.network``). ``linear_lower(net, lo, hi, sign)`` is a lower bound of
``sign * net(v)[0]`` over each box, from

* Affine ``W h + b``: the coefficients move through exactly in real arithmetic; the float64 products and
  sums of the backward pass err by at most gamma_k of the absolute products (Higham, Lemma 3.1), and
  that error is bounded with the magnitudes of the layer's exact inputs over the box (from IBP);
* ReLU with pre-activation bounds [l, u]: stable units are exact (relu(p) = p for l >= 0, 0 for u <= 0);
  an unstable unit with a non-negative coefficient uses relu(p) >= alpha p (alpha in {0, 1}, exact),
  one with a negative coefficient relu(p) <= s (p - l) with s >= u / (u - l) rounded up (valid for
  any larger s too);
* the input box: the minimum of the final linear form, sum of mu_i lo_i or mu_i hi_i by sign.

The accumulated rounding bound is subtracted and the result moved one float down. Every row is
computed in fixed blocks of rows (``formats.network.BLOCK``), so a row's bound does not depend on the
batch it came in (the certifier's numbers are identical for every chunk size).
Trailing clamps are monotone (clamp the bound); any other layer makes the relaxation unavailable
(``supports`` is False) and the caller keeps IBP.
"""

from __future__ import annotations

import numpy as np

from certifier.bounds.rows import row_dot, row_sum
from formats.network import U64, Affine, Clamp, Network, Relu, above, below, blocked, gamma, up


def _split_tail(net: Network) -> tuple[list, list]:
    """(the layers before the trailing clamps, the trailing clamps)."""
    layers = list(net.layers)
    tail = []
    while layers and isinstance(layers[-1], Clamp):
        tail.insert(0, layers.pop())
    return layers, tail


def supports(net: Network) -> bool:
    """The relaxation handles chains of affine maps and ReLUs, then any trailing clamps."""
    body, _ = _split_tail(net)
    return bool(body) and all(isinstance(layer, (Affine, Relu)) for layer in body)


def interval_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IBP over each row's box, in fixed blocks of rows."""
    return blocked(lambda a, b: net.interval(a, b), lo, hi)


def linear_lower(net: Network, lo: np.ndarray, hi: np.ndarray, sign: float = 1.0, output: int = 0) -> np.ndarray:
    """A rigorous lower bound of ``sign * net(v)[:, output]`` over each row's box [lo, hi] (shape (N,))."""
    if not supports(net):
        raise ValueError("the linear relaxation needs an affine/ReLU chain")
    (out,) = blocked(lambda a, b: (_linear_lower(net, _inputs(net, a, b), a, b, sign, output),), lo, hi)
    return out


def linear_range(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per output coordinate, rigorous lower and upper bounds over each row's box (shape (N, out_dim))."""
    if not supports(net):
        raise ValueError("the linear relaxation needs an affine/ReLU chain")

    def both(a, b):
        ins = _inputs(net, a, b)  # one forward pass for every output and both signs
        lows = [_linear_lower(net, ins, a, b, 1.0, j) for j in range(net.out_dim)]
        highs = [-_linear_lower(net, ins, a, b, -1.0, j) for j in range(net.out_dim)]
        return np.stack(lows, axis=1), np.stack(highs, axis=1)

    return blocked(both, lo, hi)


class BoxBounds:
    """A network's bounds over a batch of boxes ``[lo, hi]`` (rows), each pass computed once per row and
    reused by every bound that needs it: IBP's interval of every layer's input, where the interval bound
    ends and the linear relaxation starts. ``interval``, ``linear_lower`` and ``linear_range`` on rows
    ``rows`` equal ``interval_bounds``, ``linear_lower`` and ``linear_range`` on those boxes bit for bit:
    every pass runs in fixed blocks (``blocked``), so a row's result does not depend on which rows came
    with it, and the passes are the same functions on the same values."""

    def __init__(self, net: Network, lo: np.ndarray, hi: np.ndarray) -> None:
        self.net, self.lo, self.hi = net, lo, hi
        self.body, self.tail = _split_tail(net)
        # (low, high) of the input of each body layer after the first, all rows (the first's is the box)
        self._ins: list[np.ndarray] | None = None
        self._have = np.zeros(len(lo), dtype=bool)

    def inputs(self, rows: np.ndarray) -> list[np.ndarray]:
        """The body layers' input intervals on ``rows``, flat: low_0, high_0, low_1, high_1, ..."""
        box = [self.lo[rows], self.hi[rows]]
        if len(self.body) < 2:  # one layer (an affine K) or none: its input is the box, nothing to store
            return box if self.body else []
        need = rows[~self._have[rows]]
        if len(need) or self._ins is None:  # (on no rows: the arrays' shapes)

            def deeper(a, b):
                return tuple(v for ab in _inputs(self.net, a, b)[1:] for v in ab)

            flat = blocked(deeper, self.lo[need], self.hi[need])
            if self._ins is None:
                self._ins = [np.empty((len(self.lo), *f.shape[1:])) for f in flat]
            for store, f in zip(self._ins, flat):
                store[need] = f
            self._have[need] = True
        return box + [store[rows] for store in self._ins]

    def interval(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IBP's output interval on ``rows``: the last body layer on its input interval, then the clamps."""
        if not self.body:
            return interval_bounds(self.net, self.lo[rows], self.hi[rows])
        last = self.inputs(rows)[-2:]

        def finish(a, b):
            for layer in (self.body[-1], *self.tail):
                a, b = layer.interval(a, b)
            return a, b

        return blocked(finish, *last)

    def linear_lower(self, rows: np.ndarray, sign: float = 1.0, output: int = 0) -> np.ndarray:
        """``linear_lower`` on ``rows`` from the stored input intervals."""
        if not supports(self.net):
            raise ValueError("the linear relaxation needs an affine/ReLU chain")

        def one(a, b, *flat):
            return (_linear_lower(self.net, _pairs(flat), a, b, sign, output),)

        (out,) = blocked(one, self.lo[rows], self.hi[rows], *self.inputs(rows))
        return out

    def linear_range(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``linear_range`` on ``rows`` from the stored input intervals."""
        if not supports(self.net):
            raise ValueError("the linear relaxation needs an affine/ReLU chain")
        net = self.net

        def both(a, b, *flat):
            ins = _pairs(flat)
            lows = [_linear_lower(net, ins, a, b, 1.0, j) for j in range(net.out_dim)]
            highs = [-_linear_lower(net, ins, a, b, -1.0, j) for j in range(net.out_dim)]
            return np.stack(lows, axis=1), np.stack(highs, axis=1)

        return blocked(both, self.lo[rows], self.hi[rows], *self.inputs(rows))


def _pairs(flat) -> list:
    return [(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)]


def _inputs(net: Network, lo: np.ndarray, hi: np.ndarray) -> list:
    """The interval of every layer's input before the trailing clamps (IBP: exact values enclosed)."""
    layers, _ = _split_tail(net)
    ins = []
    a, b = lo, hi
    for layer in layers:
        ins.append((a, b))
        a, b = layer.interval(a, b)
    return ins


def _backward(layers: list, ins: list, lam: np.ndarray):
    """The relaxation propagated from the output coefficients ``lam`` back to the network's input:
    (input coefficients, constant, sum of the constant's terms' magnitudes, their count, rounding bound
    of the backward products). ``ins`` bounds every layer's input (IBP, or tighter)."""
    n = lam.shape[0]
    const = np.zeros(n)
    const_abs = np.zeros(n)  # sum of the magnitudes of every term added into const
    terms = 0  # how many terms were added into const (for its rounding bound)
    err = np.zeros(n)  # bound on the backward pass's rounding (without const's own sums)
    for layer, (pl, ph) in zip(reversed(layers), reversed(ins)):
        if isinstance(layer, Affine):
            mag = np.maximum(np.abs(pl), np.abs(ph))
            A, W, bias = np.abs(layer.W), layer.W, layer.b
            k = layer.out_dim + 2
            al = np.abs(lam)
            beta = lam @ bias
            err += gamma(k, U64) * (row_dot(al @ A, mag) + al @ np.abs(bias))
            const += beta
            const_abs += np.abs(beta)
            terms += 1
            lam = lam @ W
        else:  # Relu; pl, ph bound its input (pre-activations)
            unstable = (pl < 0) & (ph > 0)
            dead = ph <= 0
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(unstable, up(ph / np.where(unstable, ph - pl, 1.0)), 0.0)
            neg = lam < 0
            upper = unstable & neg
            alpha = (ph >= -pl).astype(np.float64)
            coef = np.where(dead, 0.0, np.where(unstable, np.where(neg, s, alpha), 1.0))
            shift = np.where(upper, -(lam * s) * pl, 0.0)  # lam s (p - l): the constant part
            mag = np.maximum(np.abs(pl), np.abs(ph))
            err += gamma(3, U64) * row_sum(np.where(upper, np.abs(lam) * s * (mag + np.abs(pl)), 0.0))
            sh = row_sum(shift)
            const += sh
            const_abs += row_sum(np.abs(shift))
            terms += lam.shape[1]
            lam = lam * coef
    return lam, const, const_abs, terms, err


def _finish(val: np.ndarray, val_err: np.ndarray, const, const_abs, terms: int, err) -> np.ndarray:
    """The lower bound ``val + const`` lowered by every rounding bound and moved one float down; a
    non-finite result is -inf (it decides nothing)."""
    total = val + const
    err = err + val_err + gamma(terms + 2, U64) * (const_abs + np.abs(val) + np.abs(total))
    bound = below(total - up(err))
    return np.where(np.isfinite(bound), bound, -np.inf)


def _start(net: Network, n: int, sign: float, output: int) -> np.ndarray:
    lam = np.zeros((n, net.out_dim))
    lam[:, output] = float(sign)
    return lam


def _linear_lower(net: Network, ins: list, lo: np.ndarray, hi: np.ndarray, sign: float, output: int) -> np.ndarray:
    layers, clamps = _split_tail(net)
    lam, const, const_abs, terms, err = _backward(layers, ins, _start(net, lo.shape[0], sign, output))
    # The input box: min of lam . v over [lo, hi].
    corner = np.where(lam >= 0, lo, hi)
    val = row_dot(lam, corner)
    val_err = gamma(lo.shape[1] + 2, U64) * row_dot(np.abs(lam), np.maximum(np.abs(lo), np.abs(hi)))
    bound = _finish(val, val_err, const, const_abs, terms, err)
    for clamp in clamps:  # monotone: the lower bound of sign * clamp(out), in order
        lo_c, hi_c = float(clamp.low[output]), float(clamp.high[output])
        bound = np.clip(bound, lo_c, hi_c) if sign > 0 else np.clip(bound, -hi_c, -lo_c)
    return bound


def linear_bounds_form(net: Network, lo: np.ndarray, hi: np.ndarray, output: int = 0):
    """Linear functions bounding output ``output`` of the network *before its trailing clamps* over each
    row's box: ``lam_lo . v + off_lo <= net_body(v) <= lam_hi . v + off_hi`` for every v in [lo, hi]
    (the offsets carry every rounding bound of the backward pass). Returns (lam_lo, off_lo, lam_hi,
    off_hi); the trailing clamps are ``_split_tail(net)[1]``, for the caller to apply."""
    if not supports(net):
        raise ValueError("the linear relaxation needs an affine/ReLU chain")
    layers, _ = _split_tail(net)
    n = lo.shape[0]

    def one(a, b):
        ins = _inputs(net, a, b)
        out = []
        for sign in (1.0, -1.0):
            lam, const, const_abs, terms, err = _backward(layers, ins, _start(net, a.shape[0], sign, output))
            # The offset alone (the caller evaluates lam . v rigorously): its own sums' rounding too.
            off = below(const - up(err + gamma(terms + 2, U64) * (const_abs + np.abs(const))))
            out += [sign * lam, sign * off] if sign > 0 else [-lam, above(-off)]
        return tuple(out)

    if n == 0:
        d = lo.shape[1]
        z = np.zeros((0, d))
        return z, np.zeros(0), z, np.zeros(0)
    return blocked(one, lo, hi)


def linear_lower_form(net: Network, form, sign: float = 1.0) -> np.ndarray:
    """A rigorous lower bound of ``sign * net(w)[:, 0]`` over every w of the affine form ``form`` (rows
    (N, D), ``certifier.bounds.affine.Form``): the first layer's pre-activations are bounded from the form itself
    (its correlations kept), the rest by IBP, then the relaxation is minimised over the form (sign -1: an
    upper bound of the output, negated)."""
    if not supports(net) or not isinstance(net.layers[0], Affine):
        raise ValueError("the linear relaxation needs an affine/ReLU chain starting with an affine layer")
    layers, clamps = _split_tail(net)
    first = layers[0]
    n = len(form)
    if n == 0:
        return np.zeros(0)

    def one(c, g, e):
        from certifier.bounds.affine import Form

        f = Form(c, g, e)
        hull = (f.lower(), f.upper())
        p1 = f.affine(first.W, first.b)
        ins = [hull]
        a, b = p1.lower(), p1.upper()
        for layer in layers[1:]:
            ins.append((a, b))
            a, b = layer.interval(a, b)
        lam, const, const_abs, terms, err = _backward(layers, ins, _start(net, c.shape[0], sign, 0))
        val = f.dot(lam).lower()  # rigorous: the minimum of lam . w over the form, rounded down
        bound = _finish(val, np.zeros_like(val), const, const_abs, terms, err)
        for clamp in clamps:  # monotone: the lower bound of sign * clamp(out), as in _linear_lower
            lo_c, hi_c = float(clamp.low[0]), float(clamp.high[0])
            bound = np.clip(bound, lo_c, hi_c) if sign > 0 else np.clip(bound, -hi_c, -lo_c)
        return (bound,)

    (out,) = blocked(one, form.c, form.g, form.e)
    return out


__all__ = ["interval_bounds", "linear_bounds_form", "linear_lower", "linear_lower_form", "linear_range", "supports"]
