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

from formats.network import U64, Affine, Clamp, Network, Relu, blocked, gamma, up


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


def _inputs(net: Network, lo: np.ndarray, hi: np.ndarray) -> list:
    """The interval of every layer's input before the trailing clamps (IBP: exact values enclosed)."""
    layers, _ = _split_tail(net)
    ins = []
    a, b = lo, hi
    for layer in layers:
        ins.append((a, b))
        a, b = layer.interval(a, b)
    return ins


def _linear_lower(net: Network, ins: list, lo: np.ndarray, hi: np.ndarray, sign: float, output: int) -> np.ndarray:
    layers, clamps = _split_tail(net)
    n = lo.shape[0]
    lam = np.zeros((n, net.out_dim))
    lam[:, output] = float(sign)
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
            err += gamma(k, U64) * (np.sum((al @ A) * mag, axis=1) + al @ np.abs(bias))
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
            err += gamma(3, U64) * np.sum(np.where(upper, np.abs(lam) * s * (mag + np.abs(pl)), 0.0), axis=1)
            sh = np.sum(shift, axis=1)
            const += sh
            const_abs += np.sum(np.abs(shift), axis=1)
            terms += lam.shape[1]
            lam = lam * coef
    # The input box: min of lam . v over [lo, hi].
    corner = np.where(lam >= 0, lo, hi)
    val = np.sum(lam * corner, axis=1)
    err += gamma(lo.shape[1] + 2, U64) * np.sum(np.abs(lam) * np.maximum(np.abs(lo), np.abs(hi)), axis=1)
    total = val + const
    err += gamma(terms + 2, U64) * (const_abs + np.abs(val) + np.abs(total))
    bound = np.nextafter(total - up(err), -np.inf)
    bound = np.where(np.isfinite(bound), bound, -np.inf)
    for clamp in clamps:  # monotone: the lower bound of sign * clamp(out), in order
        lo_c, hi_c = float(clamp.low[output]), float(clamp.high[output])
        bound = np.clip(bound, lo_c, hi_c) if sign > 0 else np.clip(bound, -hi_c, -lo_c)
    return bound


__all__ = ["interval_bounds", "linear_lower", "linear_range", "supports"]
