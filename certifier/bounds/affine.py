"""Affine arithmetic: a rigorous enclosure of a case's dynamics over a whole leaf, correlations kept.

A case writes its dynamics once with the array module passed in (``step(x, u, xp)``); passing
:data:`xp` (this module's namespace) instead of numpy evaluates the same code on :class:`Form` values.
A form stands for the set

    { c + g . eps + t :  eps in [-1, 1]^k (shared by every form of one evaluation),  |t| <= e }

with centre ``c`` (shape S), generators ``g`` (shape S + (k,)) and an independent remainder ``e >= 0``
(shape S). Every operation returns a form holding the exact real-arithmetic image of its operands' sets:
linear operations move the generators through (so ``x - x`` is 0 and cancellations survive, which
intervals lose), nonlinear ones linearise at the centre and put a rigorous bound on the Taylor
remainder into ``e``. The float64 rounding of every coefficient computed here, and the error of the
library's ``sin``/``cos``/``sqrt``, are bounded and added to ``e`` too (``_slack``), so the enclosure
holds for the exact functions, not only for their float64 evaluation.

Supported: ``+ - *`` (with forms, numbers or arrays), ``/`` by a number or array, ``**`` with a small
non-negative integer, unary ``-``, ``abs``, indexing that keeps the last axis (``x[:, 0]``,
``x[:, 0:1]``, ``x[:, None]``), ``.shape``/``.ndim``, and ``xp.stack``, ``xp.concatenate``, ``xp.sin``,
``xp.cos``, ``xp.sqrt``, ``xp.abs``, ``xp.clip`` (number bounds), ``xp.pi``. Anything else raises
:class:`Unsupported` (NumPy's own ufuncs refuse forms, ``bool(form)`` is an error), and the certifier
then keeps its other bounds: a case that uses something this module does not know never gets a bound it
did not earn.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from certifier.bounds.rows import abs_sum, row_dot
from formats.network import above, below, up

U = 2.0**-53  # float64 unit roundoff
TINY = 2.0**-1022  # an underflowing operation errs by at most this much
LIB_ULPS = 128  # allowance for numpy's sin / cos / sqrt and one rounding around them, in ulps of the result


class Unsupported(TypeError):
    """The case's code did something affine arithmetic does not model."""


def _gamma(k: int) -> float:
    return k * U / (1.0 - k * U)


def _abs_sum(g: np.ndarray) -> np.ndarray:
    """An upper bound of the exact sum of |g| over the last axis, whatever order numpy adds in (pairwise,
    SIMD lanes): a float64 sum of k non-negative terms is within gamma(k - 1) of the exact sum,
    relatively, so the float sum times (1 + gamma(k + 1)), rounded up, holds it. A fixed allowance does
    not: the 8 units radius had were exceeded by numpy's pairwise sum from k = 23 to 31 on, depending on
    the values, and by a sequential sum from k = 11 (tests/test_closed_loop.py)."""
    k = g.shape[-1]
    with np.errstate(over="ignore", invalid="ignore"):
        return up(abs_sum(g) * (1.0 + _gamma(k + 1)))


class Form:
    """An affine form (see the module doc). Arithmetic is rigorous; values are never compared."""

    __array_ufunc__ = None  # numpy's ufuncs (np.sin(form), array + form via numpy) refuse forms
    __slots__ = ("c", "g", "e", "_gs")

    def __init__(self, c, g, e) -> None:
        self.c = np.asarray(c, np.float64)
        self.g = np.asarray(g, np.float64)
        self.e = np.asarray(e, np.float64)
        self._gs = None  # the bound of sum |g| (_abs_sum), computed once: g is never changed in place

    def gsum(self) -> np.ndarray:
        """An upper bound of the exact sum of |g| over the generators (any order), computed once."""
        if self._gs is None:
            self._gs = _abs_sum(self.g)
        return self._gs

    # -------------------------------------------------------------------- construction and reading

    @staticmethod
    def box(centre: np.ndarray, half: np.ndarray) -> Form:
        """The box [centre - half, centre + half] (rows: (N, D)), one noise symbol per column."""
        centre = np.asarray(centre, np.float64)
        half = np.asarray(half, np.float64)
        n, d = centre.shape
        g = np.zeros((n, d, d))
        g[:, np.arange(d), np.arange(d)] = np.broadcast_to(half, (n, d))
        return Form(centre, g, np.zeros((n, d)))

    @property
    def k(self) -> int:
        return int(self.g.shape[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return self.c.shape

    @property
    def ndim(self) -> int:
        return self.c.ndim

    def __len__(self) -> int:
        return len(self.c)

    def radius(self) -> np.ndarray:
        """An upper bound of |value - c| over the set."""
        return up(self.gsum() + self.e)

    def lower(self) -> np.ndarray:
        """A lower bound of every value in the set (elementwise)."""
        return below(self.c - self.radius())

    def upper(self) -> np.ndarray:
        return above(self.c + self.radius())

    def __bool__(self) -> bool:
        raise Unsupported("a case branched on a value (bool of an affine form)")

    def __float__(self) -> float:
        raise Unsupported("a case converted a value to float")

    def _compared(self, other) -> bool:
        raise Unsupported("a case compared a value (==, <, ... of an affine form)")

    # Comparing forms has no meaning here: without these, == and != would compare identities and give a
    # bool the case could branch on silently (numpy's arrays raise on that only when N > 1).
    __eq__ = __ne__ = __lt__ = __le__ = __gt__ = __ge__ = _compared
    __hash__ = object.__hash__

    def __array__(self, *args, **kwargs):
        raise Unsupported("a case converted an affine form to a numpy array")

    def __repr__(self) -> str:
        return f"Form(shape={self.shape}, k={self.k})"

    # -------------------------------------------------------------------- helpers

    def _like(self, v) -> Form:
        """A constant (number or array) as a form with this form's symbols."""
        if isinstance(v, Form):
            if v.k != self.k:
                raise Unsupported("forms of different evaluations mixed")
            return v
        if isinstance(v, (bool, np.bool_)):
            raise Unsupported("a boolean in arithmetic")
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise Unsupported(f"operand of type {type(v).__name__}") from exc
        return Form(a, np.zeros((*a.shape, self.k)), np.zeros(a.shape))

    @staticmethod
    def _slack(c, g, e, mag, ops: int) -> Form:
        """A form whose remainder also covers the rounding of computing ``c`` and ``g`` (each entry at
        most ``ops`` rounded operations over terms of total magnitude ``mag``, per element and summed over
        the generators) and of ``e`` itself."""
        with np.errstate(over="ignore", invalid="ignore"):
            extra = _gamma(ops + 4) * mag + (g.shape[-1] + 1) * ops * TINY
            return Form(c, g, up(e + extra))

    def _mag(self) -> np.ndarray:
        return np.abs(self.c) + self.gsum() + self.e

    # -------------------------------------------------------------------- linear operations

    def __add__(self, other) -> Form:
        b = self._like(other)
        return Form._slack(self.c + b.c, self.g + b.g, self.e + b.e, self._mag() + b._mag(), 1)

    __radd__ = __add__

    def __neg__(self) -> Form:
        return Form(-self.c, -self.g, self.e.copy())

    def __pos__(self) -> Form:
        return self

    def __sub__(self, other) -> Form:
        return self + (-self._like(other))

    def __rsub__(self, other) -> Form:
        return self._like(other) + (-self)

    def _scale(self, s) -> Form:
        s = np.asarray(s, np.float64)
        sa = np.abs(s)
        with np.errstate(over="ignore", invalid="ignore"):
            return Form._slack(s * self.c, s[..., None] * self.g, sa * self.e, sa * self._mag(), 1)

    def __mul__(self, other) -> Form:
        if not isinstance(other, Form):
            self._like(other)  # refuse what is not a number or an array
            return self._scale(other)
        b = self._like(other)
        ga, gb = self.gsum(), b.gsum()
        ac, bc = np.abs(self.c), np.abs(b.c)
        c = self.c * b.c
        g = self.c[..., None] * b.g + b.c[..., None] * self.g
        # (ca + da)(cb + db) = ca cb + ca db + cb da + da db, with |da db| <= (ga + ea)(gb + eb).
        e = ac * b.e + bc * self.e + (ga + self.e) * (gb + b.e)
        mag = ac * bc + ac * gb + bc * ga
        return Form._slack(c, g, e, mag + e, 3)

    __rmul__ = __mul__

    def __truediv__(self, other) -> Form:
        if isinstance(other, Form):
            raise Unsupported("division by a state- or input-dependent value")
        d = np.asarray(self._like(other).c)
        if not np.all(np.isfinite(d)) or np.any(d == 0):
            raise Unsupported("division by zero or a non-finite number")
        inv = 1.0 / d  # rounded: its error is covered by treating it as a second scaling
        f = self._scale(inv)
        return Form(f.c, f.g, up(f.e + _gamma(2) * np.abs(inv) * self._mag()))

    def __rtruediv__(self, other) -> Form:
        raise Unsupported("division by a state- or input-dependent value")

    def __pow__(self, p) -> Form:
        if isinstance(p, (int, np.integer)) and not isinstance(p, bool) and 0 <= int(p) <= 8:
            out = self._like(np.ones(self.shape))
            for _ in range(int(p)):
                out = out * self
            return out
        raise Unsupported(f"power {p!r} (only integers 0..8)")

    # -------------------------------------------------------------------- shape operations

    def __getitem__(self, key) -> Form:
        key = key if isinstance(key, tuple) else (key,)
        if any(k is Ellipsis for k in key) or any(isinstance(k, Form) for k in key):
            raise Unsupported("indexing with an ellipsis or a form")
        c = self.c[key]
        g = self.g[(*key, slice(None))]
        if g.shape != (*c.shape, self.k):
            raise Unsupported("indexing that moves the generator axis")
        return Form(c, g, self.e[key])

    # -------------------------------------------------------------------- nonlinear operations

    def _unary(self, value, slope, curvature) -> Form:
        """f at the centre plus slope times the deviation, with the Taylor remainder
        |f''|max / 2 * radius^2 and the library's and our rounding in the remainder."""
        rad = self.radius()
        lo, hi = self.lower(), self.upper()
        with np.errstate(all="ignore"):
            fc = value(self.c)
            d = slope(self.c)
            m2 = curvature(lo, hi)
            lib = LIB_ULPS * U * (np.abs(fc) + np.abs(d) * rad) + 2 * TINY
            taylor = up(0.5 * m2 * rad * rad)
            g = d[..., None] * self.g
            e = np.abs(d) * self.e + taylor + lib
            out = Form._slack(fc, g, e, np.abs(d) * self._mag() + np.abs(fc), 2)
        bad = ~(np.isfinite(out.c) & np.isfinite(out.e) & np.isfinite(lo) & np.isfinite(hi))
        if bad.any():  # no enclosure: NaN makes every check that uses it fail
            out.c[bad] = np.nan
            out.e[bad] = np.inf
        return out

    def sin(self) -> Form:
        # |sin''| = |sin v| <= min(1, |v|) on the range.
        return self._unary(np.sin, np.cos, lambda lo, hi: np.minimum(1.0, np.maximum(np.abs(lo), np.abs(hi))))

    def cos(self) -> Form:
        return self._unary(np.cos, lambda v: -np.sin(v), lambda lo, hi: np.ones_like(lo))

    def sqrt(self) -> Form:
        lo = self.lower()

        def curv(lo, hi):  # |sqrt''| = v^(-3/2) / 4, largest at the low end; none for lo <= 0
            low = np.nextafter(lo, -np.inf)
            with np.errstate(all="ignore"):
                den = np.nextafter(low * np.sqrt(low) * (1.0 - 8 * U), -np.inf)
                return np.where(low > 0, up(0.25 / den), np.inf)

        out = self._unary(np.sqrt, lambda v: 0.5 / np.sqrt(v), curv)
        bad = ~(lo > 0)
        out.c[bad] = np.nan
        out.e[bad] = np.inf
        return out

    def __abs__(self) -> Form:
        lo, hi = self.lower(), self.upper()
        pos, neg = lo >= 0, hi <= 0
        s = np.where(neg, -1.0, 1.0)
        lin = Form(s * self.c, s[..., None] * self.g, self.e.copy())
        # Straddling 0: |v| in [0, max(-lo, hi)], kept as a remainder around its midpoint.
        top = up(np.maximum(-lo, hi))
        mid = top / 2.0
        hull = Form(mid, np.zeros_like(self.g), up(mid))
        both = ~(pos | neg)
        return _where(both, hull, lin)

    def clip(self, low, high) -> Form:
        """Clamp into [low, high] (numbers or arrays, not forms): identity where the range is inside,
        the bound where it is beyond, the clipped hull where it straddles."""
        if isinstance(low, Form) or isinstance(high, Form):
            raise Unsupported("clip with state-dependent bounds")
        a = np.broadcast_to(np.asarray(-np.inf if low is None else low, np.float64), self.shape)
        b = np.broadcast_to(np.asarray(np.inf if high is None else high, np.float64), self.shape)
        if not np.all(a <= b):  # numpy then returns high everywhere; a hull of [low, high] would be inverted
            raise Unsupported("clip with a lower bound above the upper one (or NaN bounds)")
        lo, hi = self.lower(), self.upper()
        inside = (lo >= a) & (hi <= b)
        if inside.all():  # the common case: nothing to clamp (the same form as the selection below)
            return self
        top, bot = lo >= b, hi <= a
        zero = np.zeros_like(self.g)
        hl, hh = np.maximum(lo, a), np.minimum(hi, b)
        mid = (hl + hh) / 2.0
        hull = Form(mid, zero, up(np.maximum(hh - mid, mid - hl)))
        out = _where(inside, self, hull)
        out = _where(top, Form(b, zero, np.zeros(self.shape)), out)
        return _where(bot, Form(a, zero, np.zeros(self.shape)), out)

    def affine(self, W: np.ndarray, b: np.ndarray | None = None) -> Form:
        """``W v + b`` for rows v of a form (N, D), W of shape (H, D): the same map for every row."""
        W = np.asarray(W, np.float64)
        A = np.abs(W)
        bias = np.zeros(W.shape[0]) if b is None else np.asarray(b, np.float64)
        c = self.c @ W.T + bias
        g = np.matmul(W, self.g)  # (H, D) @ (N, D, k): rounding bounded for any order by _slack
        e = self.e @ A.T
        mag = self._mag() @ A.T + np.abs(bias)
        return Form._slack(c, g, e, mag, W.shape[1] + 3)

    def __matmul__(self, other) -> Form:
        if isinstance(other, Form) or np.ndim(other) != 2 or self.ndim != 2:
            raise Unsupported("matmul other than (N, D) form @ constant (D, H) matrix")
        return self.affine(np.asarray(other, np.float64).T)

    def dot(self, lam: np.ndarray) -> Form:
        """sum_j lam[:, j] * self[:, j] for rows of coefficients ``lam`` (N, D) and a form (N, D)."""
        lam = np.asarray(lam, np.float64)
        la = np.abs(lam)
        c = row_dot(lam, self.c)
        g = np.einsum("nd,ndk->nk", lam, self.g)
        e = row_dot(la, self.e)
        mag = row_dot(la, self._mag())
        return Form._slack(c, g, e, mag, self.shape[1] + 1)


def _where(mask, a: Form, b: Form) -> Form:
    mask = np.asarray(mask, bool)
    return Form(np.where(mask, a.c, b.c), np.where(mask[..., None], a.g, b.g), np.where(mask, a.e, b.e))


def _forms(items) -> list[Form]:
    items = list(items)
    first = next((v for v in items if isinstance(v, Form)), None)
    if first is None:
        raise Unsupported("stack of constants only")
    return [first._like(v) for v in items]


def _axis(axis: int, ndim: int) -> int:
    """``axis`` of an array of ``ndim`` dimensions as numpy reads it (negative from the end); a form's
    generator axis (its last) is never one of them."""
    ax = axis if axis >= 0 else ndim + axis
    if not 0 <= ax < ndim:
        raise Unsupported(f"axis {axis}")
    return ax


def stack(items, axis: int = 0) -> Form:
    fs = _forms(items)
    ax = _axis(axis, fs[0].ndim + 1)  # an axis of the result
    return Form(
        np.stack([f.c for f in fs], axis=ax), np.stack([f.g for f in fs], axis=ax), np.stack([f.e for f in fs], axis=ax)
    )


def concatenate(items, axis: int = 0) -> Form:
    fs = _forms(items)
    ax = _axis(axis, fs[0].ndim)
    return Form(
        np.concatenate([f.c for f in fs], axis=ax),
        np.concatenate([f.g for f in fs], axis=ax),
        np.concatenate([f.e for f in fs], axis=ax),
    )


def _fn(name: str):
    def call(v, *args, **kwargs):
        if not isinstance(v, Form):
            raise Unsupported(f"xp.{name} of a constant")
        if args or kwargs:
            raise Unsupported(f"xp.{name} with extra arguments")
        return getattr(v, name)()

    return call


def clip(v, low, high) -> Form:
    if not isinstance(v, Form):
        raise Unsupported("xp.clip of a constant")
    return v.clip(low, high)


def _abs(v) -> Form:
    if not isinstance(v, Form):
        raise Unsupported("xp.abs of a constant")
    return abs(v)


class _Namespace(SimpleNamespace):
    def __getattr__(self, name: str):  # only called for names not defined below
        raise Unsupported(f"xp.{name} is not supported by affine arithmetic")


xp = _Namespace(
    stack=stack,
    concatenate=concatenate,
    sin=_fn("sin"),
    cos=_fn("cos"),
    sqrt=_fn("sqrt"),
    abs=_abs,
    clip=clip,
    pi=math.pi,
)
"""The array module to pass to a case's ``step``/``output`` (``xp`` in the case's code)."""

__all__ = ["Form", "Unsupported", "xp"]
