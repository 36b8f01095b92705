"""The certifier's closed-loop bounds of a leaf box, in torch, so that training can push them.

The certifier decides a C3 leaf at its closed-loop level (``certifier.bounds.successors``) from

* K's linear relaxation over the leaf (CROWN-style: interval pre-activation bounds, ReLUs relaxed with
  the slopes of ``certifier.bounds.relaxation``), turned into an affine form over the leaf's own noise
  symbols, its gap and float32 error in the remainder, then K's clamps;
* the case's own ``step`` and ``output`` evaluated on affine forms (``certifier.bounds.affine``);
* z's linear relaxation minimised over the successor form (first layer from the form itself);
* z's linear relaxation maximised over the leaf box (the leaf is out of R when it is below -delta).

This module computes the same quantities with the same rules on torch tensors, differentiably in the
networks' parameters, in real arithmetic: without the certifier's outward rounding (a few units of
float64 roundoff, which the box losses' room covers), so each bound here equals the certifier's up to
that rounding (``tests/test_trainer_bounds.py`` compares them on every shipped pair). A box whose
losses are zero with that room is a leaf the certifier's closed-loop level passes. A case whose code
affine arithmetic does not model raises ``certifier.bounds.affine.Unsupported`` here as there.

Networks are read as the chain they export to: the trainer's :class:`trainer.nets.Net` (an MLP on
normalised inputs plus an affine skip path, then clamps) and :class:`trainer.nets.PolytopeZ` (its
exported ReLU chain, built from the parameters).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from certifier.bounds.affine import Form, Unsupported, _axis, _Namespace


class TForm:
    """An affine form over torch tensors: { c + g . eps + t : eps in [-1, 1]^k, |t| <= e }, as
    ``certifier.bounds.affine.Form`` with the same operations and linearisations, without outward rounding."""

    __slots__ = ("c", "g", "e")

    def __init__(self, c: torch.Tensor, g: torch.Tensor, e: torch.Tensor) -> None:
        self.c, self.g, self.e = c, g, e

    @staticmethod
    def box(centre: torch.Tensor, half: torch.Tensor) -> TForm:
        """The boxes ``centre +- half`` (rows (N, D)), one noise symbol per column."""
        return TForm(centre, torch.diag_embed(half), torch.zeros_like(centre))

    @property
    def k(self) -> int:
        return int(self.g.shape[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.c.shape)

    @property
    def ndim(self) -> int:
        return self.c.ndim

    def __len__(self) -> int:
        return len(self.c)

    def radius(self) -> torch.Tensor:
        return self.g.abs().sum(-1) + self.e

    def lower(self) -> torch.Tensor:
        return self.c - self.radius()

    def upper(self) -> torch.Tensor:
        return self.c + self.radius()

    def __bool__(self) -> bool:
        raise Unsupported("a case branched on a value (bool of an affine form)")

    def __float__(self) -> float:
        raise Unsupported("a case converted a value to float")

    __eq__ = __ne__ = __lt__ = __le__ = __gt__ = __ge__ = Form._compared  # refused, as the certifier's forms
    __hash__ = object.__hash__

    def _like(self, v) -> TForm:
        if isinstance(v, TForm):
            if v.k != self.k:
                raise Unsupported("forms of different evaluations mixed")
            return v
        if isinstance(v, bool):
            raise Unsupported("a boolean in arithmetic")
        try:
            a = torch.as_tensor(v, dtype=self.c.dtype, device=self.c.device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise Unsupported(f"operand of type {type(v).__name__}") from exc
        return TForm(a, torch.zeros((*a.shape, self.k), dtype=a.dtype, device=a.device), torch.zeros_like(a))

    # The operations mirror certifier.bounds.affine.Form's, term for term, less the rounding slack.
    __array_ufunc__ = None

    def __add__(self, other) -> TForm:
        b = self._like(other)
        return TForm(self.c + b.c, self.g + b.g, self.e + b.e)

    __radd__ = __add__

    def __neg__(self) -> TForm:
        return TForm(-self.c, -self.g, self.e)

    def __pos__(self) -> TForm:
        return self

    def __sub__(self, other) -> TForm:
        return self + (-self._like(other))

    def __rsub__(self, other) -> TForm:
        return self._like(other) + (-self)

    def _scale(self, s) -> TForm:
        s = torch.as_tensor(s, dtype=self.c.dtype, device=self.c.device)
        return TForm(s * self.c, s[..., None] * self.g, s.abs() * self.e)

    def __mul__(self, other) -> TForm:
        if not isinstance(other, TForm):
            self._like(other)
            return self._scale(other)
        b = self._like(other)
        ga, gb = self.g.abs().sum(-1), b.g.abs().sum(-1)
        c = self.c * b.c
        g = self.c[..., None] * b.g + b.c[..., None] * self.g
        e = self.c.abs() * b.e + b.c.abs() * self.e + (ga + self.e) * (gb + b.e)
        return TForm(c, g, e)

    __rmul__ = __mul__

    def __truediv__(self, other) -> TForm:
        if isinstance(other, TForm):
            raise Unsupported("division by a state- or input-dependent value")
        d = self._like(other).c
        if not bool(torch.all(torch.isfinite(d))) or bool(torch.any(d == 0)):
            raise Unsupported("division by zero or a non-finite number")
        return self._scale(1.0 / d)

    def __rtruediv__(self, other) -> TForm:
        raise Unsupported("division by a state- or input-dependent value")

    def __pow__(self, p) -> TForm:
        if isinstance(p, int) and not isinstance(p, bool) and 0 <= p <= 8:
            out = self._like(torch.ones(self.shape, dtype=self.c.dtype, device=self.c.device))
            for _ in range(p):
                out = out * self
            return out
        raise Unsupported(f"power {p!r} (only integers 0..8)")

    def __getitem__(self, key) -> TForm:
        key = key if isinstance(key, tuple) else (key,)
        if any(k is Ellipsis for k in key) or any(isinstance(k, TForm) for k in key):
            raise Unsupported("indexing with an ellipsis or a form")
        c = self.c[key]
        g = self.g[(*key, slice(None))]
        if tuple(g.shape) != (*c.shape, self.k):
            raise Unsupported("indexing that moves the generator axis")
        return TForm(c, g, self.e[key])

    def _unary(self, value, slope, curvature) -> TForm:
        rad = self.radius()
        d = slope(self.c)
        taylor = 0.5 * curvature(self.lower(), self.upper()) * rad * rad
        return TForm(value(self.c), d[..., None] * self.g, d.abs() * self.e + taylor)

    def sin(self) -> TForm:
        return self._unary(torch.sin, torch.cos, lambda lo, hi: torch.clamp(torch.maximum(lo.abs(), hi.abs()), max=1.0))

    def cos(self) -> TForm:
        return self._unary(torch.cos, lambda v: -torch.sin(v), lambda lo, hi: torch.ones_like(lo))

    def sqrt(self) -> TForm:
        def curv(lo, hi):
            safe = torch.clamp(lo, min=1e-300)
            return torch.where(lo > 0, 0.25 / (safe * torch.sqrt(safe)), torch.full_like(lo, math.inf))

        return self._unary(torch.sqrt, lambda v: 0.5 / torch.sqrt(v), curv)

    def __abs__(self) -> TForm:
        lo, hi = self.lower(), self.upper()
        s = torch.where(hi <= 0, -1.0, 1.0).to(self.c.dtype)
        lin = TForm(s * self.c, s[..., None] * self.g, self.e)
        mid = torch.maximum(-lo, hi) / 2
        hull = TForm(mid, torch.zeros_like(self.g), mid)
        return _where(~((lo >= 0) | (hi <= 0)), hull, lin)

    def clip(self, low, high) -> TForm:
        if isinstance(low, TForm) or isinstance(high, TForm):
            raise Unsupported("clip with state-dependent bounds")
        like = self.c
        a = torch.as_tensor(-math.inf if low is None else low, dtype=like.dtype, device=like.device).expand(like.shape)
        b = torch.as_tensor(math.inf if high is None else high, dtype=like.dtype, device=like.device).expand(like.shape)
        lo, hi = self.lower(), self.upper()
        zero = torch.zeros_like(self.g)
        hl, hh = torch.maximum(lo, a), torch.minimum(hi, b)
        mid = (hl + hh) / 2
        hull = TForm(mid, zero, torch.maximum(hh - mid, mid - hl))
        out = _where((lo >= a) & (hi <= b), self, hull)
        out = _where(lo >= b, TForm(b, zero, torch.zeros_like(like)), out)
        return _where(hi <= a, TForm(a, zero, torch.zeros_like(like)), out)

    def affine(self, W: torch.Tensor, b: torch.Tensor | None = None) -> TForm:
        """``W v + b`` for rows v (N, D), W (H, D)."""
        c = self.c @ W.T + (0 if b is None else b)
        return TForm(c, torch.einsum("ndk,hd->nhk", self.g, W), self.e @ W.abs().T)

    def __matmul__(self, other) -> TForm:
        if isinstance(other, TForm) or self.ndim != 2:
            raise Unsupported("matmul other than (N, D) form @ constant (D, H) matrix")
        m = torch.as_tensor(other, dtype=self.c.dtype, device=self.c.device)
        if m.ndim != 2:
            raise Unsupported("matmul other than (N, D) form @ constant (D, H) matrix")
        return self.affine(m.T)

    def dot(self, lam: torch.Tensor) -> TForm:
        """sum_j lam[:, j] * self[:, j] (rows of coefficients (N, D))."""
        return TForm((lam * self.c).sum(1), torch.einsum("nd,ndk->nk", lam, self.g), (lam.abs() * self.e).sum(1))


def _where(mask: torch.Tensor, a: TForm, b: TForm) -> TForm:
    return TForm(torch.where(mask, a.c, b.c), torch.where(mask[..., None], a.g, b.g), torch.where(mask, a.e, b.e))


def _forms(items) -> list[TForm]:
    items = list(items)
    first = next((v for v in items if isinstance(v, TForm)), None)
    if first is None:
        raise Unsupported("stack of constants only")
    return [first._like(v) for v in items]


def stack(items, axis: int = 0) -> TForm:
    fs = _forms(items)
    ax = _axis(axis, fs[0].ndim + 1)
    return TForm(*(torch.stack([getattr(f, a) for f in fs], dim=ax) for a in ("c", "g", "e")))


def concatenate(items, axis: int = 0) -> TForm:
    fs = _forms(items)
    ax = _axis(axis, fs[0].ndim)
    return TForm(*(torch.cat([getattr(f, a) for f in fs], dim=ax) for a in ("c", "g", "e")))


def _method(name: str, args: int = 0):
    """``xp.NAME(v, ...)`` as the form's own method (refused for a constant or other arguments)."""

    def call(v, *rest, **kwargs):
        if not isinstance(v, TForm) or len(rest) != args or kwargs:
            raise Unsupported(f"xp.{name.strip('_')} of a constant or with other arguments")
        return getattr(v, name)(*rest)

    return call


txp = _Namespace(
    stack=stack,
    concatenate=concatenate,
    sin=_method("sin"),
    cos=_method("cos"),
    sqrt=_method("sqrt"),
    abs=_method("__abs__"),
    clip=_method("clip", 2),
    pi=math.pi,
)
"""The array module to pass to a case's ``step``/``output`` to evaluate it on :class:`TForm` values."""


# ----------------------------------------------------------------------------------- networks


@dataclass
class Chain:
    """A network as it exports: ``skip(v) + W_L relu(... relu(W_1 v + b_1))``, then clamps."""

    layers: list[tuple[torch.Tensor, torch.Tensor]]
    skip: tuple[torch.Tensor, torch.Tensor] | None
    clamp: tuple[torch.Tensor, torch.Tensor] | None

    @staticmethod
    def of(net) -> Chain:
        if hasattr(net, "folded"):  # trainer.nets.Net
            skip = (net.skip.weight, net.skip.bias) if net.skip is not None else None
            clamp = (net.clamp_low, net.clamp_high) if net.has_clamp else None
            return Chain(net.folded(), skip, clamp)
        return Chain(net.chain(), None, None)  # trainer.nets.PolytopeZ

    def pre_activations(self, first: tuple[torch.Tensor, torch.Tensor], lo=None, hi=None) -> list:
        """Interval bounds of every ReLU's input; ``first`` bounds layer 1's pre-activations."""
        pres = []
        for i in range(len(self.layers) - 1):
            if i == 0:
                lo_p, hi_p = first
            else:
                W, b = self.layers[i]
                mid, rad = (lo + hi) / 2, (hi - lo) / 2
                cm, r = mid @ W.T + b, rad @ W.abs().T
                lo_p, hi_p = cm - r, cm + r
            pres.append((lo_p, hi_p))
            lo, hi = torch.relu(lo_p), torch.relu(hi_p)
        return pres

    def box_pre(self, lo: torch.Tensor, hi: torch.Tensor) -> list:
        W, b = self.layers[0]
        mid, rad = (lo + hi) / 2, (hi - lo) / 2
        cm, r = mid @ W.T + b, rad @ W.abs().T
        return self.pre_activations((cm - r, cm + r))

    def backward(self, pres: list, lam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A linear lower bound ``lam_in . v + const`` of ``lam . body(v)`` (body: before the clamps),
        valid where every ReLU input lies in ``pres``; the ReLU slopes of certifier.bounds.relaxation."""
        const = torch.zeros(lam.shape[0], dtype=lam.dtype, device=lam.device)
        for i in reversed(range(len(self.layers))):
            W, b = self.layers[i]
            const = const + lam @ b
            lam = lam @ W
            if i == 0:
                break
            pl, ph = pres[i - 1]
            unstable = (pl < 0) & (ph > 0)
            s = torch.where(unstable, ph / torch.where(unstable, ph - pl, torch.ones_like(ph)), torch.zeros_like(ph))
            neg = lam < 0
            alpha = (ph >= -pl).to(lam.dtype)
            coef = torch.where(ph <= 0, 0.0, torch.where(unstable, torch.where(neg, s, alpha), 1.0))
            const = const + torch.where(unstable & neg, -(lam * s) * pl, torch.zeros_like(lam)).sum(1)
            lam = lam * coef
        return lam, const

    def lower(self, pres: list, lam_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``backward`` plus the skip path (exact): a lower bound of ``lam_out . body(v)``."""
        lam, const = self.backward(pres, lam_out)
        if self.skip is not None:
            A, c = self.skip
            lam = lam + lam_out @ A
            const = const + lam_out @ c
        return lam, const


def _unit(n: int, out: int, j: int, sign: float, like: torch.Tensor) -> torch.Tensor:
    lam = torch.zeros((n, out), dtype=like.dtype, device=like.device)
    lam[:, j] = sign
    return lam


def interface_form(k, v: TForm, lo: torch.Tensor, hi: torch.Tensor, k_error: float) -> TForm:
    """K over the leaf as the certifier's ``successors._interface`` builds it."""
    ch = Chain.of(k)
    pres = ch.box_pre(lo, hi)
    out_dim = ch.layers[-1][0].shape[0]
    n = len(v)
    outs = []
    for j in range(out_dim):
        lam_lo, off_lo = ch.lower(pres, _unit(n, out_dim, j, 1.0, lo))
        lam_m, off_m = ch.lower(pres, _unit(n, out_dim, j, -1.0, lo))
        low = v.dot(lam_lo) + off_lo
        high = v.dot(-lam_m) + (-off_m)
        mid = (low + high) * 0.5
        gap = ((high - low) * 0.5).upper()
        outs.append(TForm(mid.c, mid.g, mid.e + torch.clamp(gap, min=0.0)))
    u = stack(outs, axis=1)
    if ch.clamp is not None:
        u = u.clip(ch.clamp[0], ch.clamp[1])
    return TForm(u.c, u.g, u.e + k_error)


def z_upper_box(z, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """z's linear relaxation maximised over each box (the certifier's out test at its linear level)."""
    ch = Chain.of(z)
    lam, const = ch.lower(ch.box_pre(lo, hi), _unit(len(lo), 1, 0, -1.0, lo))
    low = (lam * torch.where(lam >= 0, lo, hi)).sum(1) + const
    return -low


def z_lower_form(z, f: TForm) -> torch.Tensor:
    """z's linear relaxation minimised over the form (``certifier.bounds.relaxation.linear_lower_form``)."""
    ch = Chain.of(z)
    W, b = ch.layers[0]
    p1 = f.affine(W, b)
    pres = ch.pre_activations((p1.lower(), p1.upper()))
    lam, const = ch.lower(pres, _unit(len(f), 1, 0, 1.0, f.c))
    return f.dot(lam).lower() + const


@dataclass
class LeafBounds:
    """Per leaf box: z's upper bound on the box, and the closed-loop margins of (b), (c), (d) as the
    certifier computes them (positive: holds), and whether the leaf is exempt (source successor off X_hat)."""

    z_up: torch.Tensor
    mb: torch.Tensor
    mc: torch.Tensor
    md: torch.Tensor
    exempt: torch.Tensor


def leaf_bounds(
    z, k, target, source, centre: torch.Tensor, half: torch.Tensor, eps: float, delta: float, k_error: float
) -> LeafBounds:
    """The certifier's closed-loop bounds of the leaves ``centre +- half`` (rows over (x, x_hat, u_hat))."""
    n, nh = target.n, source.n
    lo, hi = centre - half, centre + half
    v = TForm.box(centre, half)
    u = interface_form(k, v, lo, hi, k_error)
    y = target.step(v[:, :n], u, txp)
    yh = source.step(v[:, n : n + nh], v[:, n + nh :], txp)
    if not isinstance(y, TForm) or not isinstance(yh, TForm):
        raise Unsupported("the case's step returned no form")
    diff = target.output(y, txp) - source.output(yh, txp)
    t_lo = torch.tensor(target.states.low, dtype=centre.dtype, device=centre.device)
    t_hi = torch.tensor(target.states.high, dtype=centre.dtype, device=centre.device)
    s_lo = torch.tensor(source.states.low, dtype=centre.dtype, device=centre.device)
    s_hi = torch.tensor(source.states.high, dtype=centre.dtype, device=centre.device)
    room = torch.minimum(y.lower() - t_lo, t_hi - y.upper()).min(dim=1).values
    err = torch.maximum(diff.lower().abs(), diff.upper().abs()).max(dim=1).values
    zlo = z_lower_form(z, concatenate([y, yh], axis=1))
    exempt = ((yh.upper() + delta < s_lo) | (yh.lower() - delta > s_hi)).any(dim=1)
    ns = n + nh
    z_up = z_upper_box(z, lo[:, :ns], hi[:, :ns])
    return LeafBounds(z_up, room - delta, eps - delta - err, zlo - delta, exempt)


__all__ = ["Chain", "LeafBounds", "TForm", "interface_form", "leaf_bounds", "txp", "z_lower_form", "z_upper_box"]
