"""C3's bound levels on a batch of (leaf, input) rows: one object per level with the same methods, run in
the order ``levels_of`` gives (data, not code paths of the adaptive check in ``certifier.cover.refine``).

The Lipschitz level is where every row starts (``Rows``: the margins (b), (c), (d) with kappa from K's
Lipschitz bound). A row that still fails goes on to the next level, unless its centre is a genuine
counterexample. Each further level bounds what it can, asked in this order (``escalate``):

- ``margins``: all three margins from the closed loop's successor forms (``certifier.bounds.successors``);
  first, because in every adaptive run measured it decided every row that any level decided (the
  others then run only on what it leaves open, docs/reproduction.md section 9);
- ``kappa``: K's range over the leaf's box (a tighter kappa in every successor radius of the Lipschitz
  form): the interval level by IBP, the linear level by the linear relaxation;
- ``z_lower``: a lower bound of z over the successor box, check (d): IBP, then the linear relaxation.

Every bound is of the same exact quantity over a set holding the leaf, so the pass set and the margins
of the rows left failing are the same in any order; only the margins of rows that pass, and the wins,
depend on it.

A level without a bound returns None for it; ``candidates`` narrows the rows a level may help. A bound
replaces the row's margin only where tighter, so adding a level never loses a pass. What levels share is
computed once per row: K's IBP over the leaf's box (``BoxBounds``: the interval bound and the linear
relaxation's pre-activation bounds) and z's over the successor box. Which level gave a tighter bound is
counted in the report's ``wins`` under the level's name.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from certifier import margins as M
from certifier.bounds import successors
from certifier.bounds.relaxation import BoxBounds, supports
from certifier.bounds.rows import row_max_abs, row_min
from formats.network import widen


class Lipschitz:
    """The margins (b), (c) and (d) of a batch of rows for a given kappa: the centre's values and the
    Lipschitz form's radii (the spec's terms, ``certifier.margins``)."""

    def __init__(self, p, x, k, y, yh, y_round, yh_round) -> None:
        t, s = p.target, p.source
        self.p, self.y, self.yh, self.y_round, self.yh_round = p, y, yh, y_round, yh_round
        self.X_low, self.X_high = t.states.low, t.states.high
        self.X_mag = float(np.max(np.abs(self.X_low) + np.abs(self.X_high)))
        self.y_mag, self.yh_mag = row_max_abs(y), row_max_abs(yh)
        finite_k = np.isfinite(row_max_abs(k))
        self.finite_b = finite_k & np.isfinite(self.y_mag)
        self.room = row_min(np.minimum(y - self.X_low, self.X_high - y))
        hy, hyh = t.output(y, np), s.output(yh, np)
        self.err = row_max_abs(hy - hyh)
        self.out_round = (
            M.case_rounding(hy, y) + t.lipschitz.h * y_round + M.case_rounding(hyh, yh) + s.lipschitz.h * yh_round
        )
        self.h_mags = (row_max_abs(hy), row_max_abs(hyh))
        self.finite_c = self.finite_b & np.isfinite(self.yh_mag) & np.isfinite(self.err)
        self.zy = p.zval(y, yh)
        self.finite_d = finite_k & np.isfinite(self.zy)

    def terms(self, rx, rxh, ru, kappa, rows=None) -> dict:
        """The signed terms of (b), (c) and the Lipschitz (d) on ``rows`` (all when None)."""
        p = self.p
        sel = slice(None) if rows is None else rows
        rho, rhoh = M.leaf_successor_radii(p, rx[sel], rxh[sel], ru[sel], kappa[sel])
        dl = M.delta(p)
        room, err, zy = self.room[sel], self.err[sel], self.zy[sel]
        orad = M.successor_output_radius(p, rho, rhoh)
        zrad = M.leaf_successor_z_radius(p, rho, rhoh)
        return {
            "b_domain": M.domain_terms(room, rho, dl, self.y_round[sel], self.y_mag[sel], self.X_mag),
            "c_output": M.output_terms(p.eps, dl, err, orad, self.out_round[sel], *(h[sel] for h in self.h_mags)),
            "d_relation": M.relation_terms(zy, zrad, dl, self.y_round[sel], self.yh_round[sel], p.Lz),
        }

    def margins(self, rx, rxh, ru, kappa, rows=None):
        """(mb, mc, md, z(y, yh), room, output error) on ``rows`` (all when None)."""
        sel = slice(None) if rows is None else rows
        t = self.terms(rx, rxh, ru, kappa, rows)
        mb = np.where(self.finite_b[sel], M.total(t["b_domain"]), np.nan)
        mc = np.where(self.finite_c[sel], M.total(t["c_output"]), np.nan)
        md = np.where(self.finite_d[sel], M.total(t["d_relation"]), np.nan)
        return mb, mc, md, self.zy[sel], self.room[sel], self.err[sel]


KAPPA_LEVELS = ("lipschitz", "interval", "linear")  # Rows.kwin's codes: the level that gave kappa


@dataclass
class Rows:
    """The rows of one batch at the margin stage: leaves (``cx``, ``hx`` in their own coordinates; ``c``,
    ``hw`` their boxes of (x, x_hat, u_hat)), K and the successors at the centres, the margins so far and
    what the levels share. ``settled`` rows get no tighter bound (genuine counterexamples)."""

    p: object
    cx: np.ndarray
    hx: np.ndarray
    c: np.ndarray
    hw: np.ndarray
    k: np.ndarray
    lip: Lipschitz
    settled: np.ndarray
    kappa: np.ndarray = field(init=False)
    kwin: np.ndarray = field(init=False)
    mb: np.ndarray = field(init=False)
    mc: np.ndarray = field(init=False)
    md: np.ndarray = field(init=False)
    joint: np.ndarray = field(init=False)
    k_box: BoxBounds = field(init=False)

    def __post_init__(self) -> None:
        n, nh = self.p.target.n, self.p.source.n
        hw = self.hw
        self.rx, self.rxh, self.ru = hw[:, :n].max(axis=1), hw[:, n : n + nh].max(axis=1), hw[:, n + nh :].max(axis=1)
        self.kappa = M.leaf_kappa_lipschitz(self.p, self.rx, self.rxh, self.ru)
        self.kwin = np.zeros(len(self.kappa), np.int8)
        self.mb, self.mc, self.md, _, _, _ = self.lip.margins(self.rx, self.rxh, self.ru, self.kappa)
        self.joint = np.full((3, len(self.kappa)), np.nan)  # (b), (c), (d) of the margins levels
        self.k_box = BoxBounds(self.p.k, *widen(self.c, self.hw))

    def passing(self) -> np.ndarray:
        j = self.joint
        return (np.fmax(self.mb, j[0]) >= 0) & (np.fmax(self.mc, j[1]) >= 0) & (np.fmax(self.md, j[2]) > 0)

    def merge(self) -> None:
        """The margins levels' margins merged into ``mb``, ``mc``, ``md`` (fmax: nan where neither has one)."""
        self.mb, self.mc, self.md = (np.fmax(m, j) for m, j in zip((self.mb, self.mc, self.md), self.joint))

    def remargin(self, rows: np.ndarray) -> None:
        """The Lipschitz form's margins on ``rows`` again, with their kappa now."""
        if len(rows):
            self.mb[rows], self.mc[rows], self.md[rows], _, _, _ = self.lip.margins(
                self.rx, self.rxh, self.ru, self.kappa, rows
            )

    def successor_box(self, rows: np.ndarray) -> BoxBounds:
        """z over the successor boxes of ``rows`` (the Lipschitz form's, with their kappa now)."""
        p, lip = self.p, self.lip
        rho, rhoh = M.leaf_successor_radii(p, self.rx[rows], self.rxh[rows], self.ru[rows], self.kappa[rows])
        v = np.concatenate([lip.y[rows], lip.yh[rows]], axis=1)
        blo, bhi = M.successor_box(v, rho, rhoh, lip.y_round[rows], lip.yh_round[rows], lip.y.shape[1])
        return BoxBounds(p.z, blo, bhi)


class Level:
    """A bound level: every method answers for rows ``rows`` of a ``Rows`` batch, None where it has no
    such bound (a network the relaxation does not support, say). ``gives`` names the bounds it has
    ("kappa", "z", "margins"); ``name`` is the report's field for it; ``code`` its number in
    ``KAPPA_LEVELS``."""

    name = ""
    code: int | None = None  # only the levels that give kappa have one
    gives: tuple[str, ...] = ()

    def candidates(self, r: Rows, rows: np.ndarray) -> np.ndarray:
        return rows

    def kappa(self, r: Rows, rows: np.ndarray) -> np.ndarray | None:
        return None

    def z_lower(self, r: Rows, z: BoxBounds, rows: np.ndarray) -> np.ndarray | None:
        return None

    def margins(self, r: Rows, rows: np.ndarray):
        return None


class Interval(Level):
    """IBP: K's range over the leaf's box, z's lower bound over the successor box."""

    name, code, gives = "interval", 1, ("kappa", "z")

    def kappa(self, r: Rows, rows: np.ndarray) -> np.ndarray:
        lo, hi = r.k_box.interval(rows)
        return M.leaf_kappa_interval(r.p, r.k[rows], lo, hi)

    def z_lower(self, r: Rows, z: BoxBounds, rows: np.ndarray) -> np.ndarray:
        return z.interval(rows)[0][:, 0]


class Linear(Level):
    """The linear relaxation (CROWN-style, on IBP's pre-activation bounds) of K's range and of z; only for
    networks it supports, and only on rows whose (d) is finite (a row that is not cannot pass)."""

    name, code, gives = "linear", 2, ("kappa", "z")

    def candidates(self, r: Rows, rows: np.ndarray) -> np.ndarray:
        return rows[r.lip.finite_d[rows]]

    def kappa(self, r: Rows, rows: np.ndarray) -> np.ndarray | None:
        if not supports(r.p.k):
            return None
        lo, hi = r.k_box.linear_range(rows)
        return M.leaf_kappa_interval(r.p, r.k[rows], lo, hi)

    def z_lower(self, r: Rows, z: BoxBounds, rows: np.ndarray) -> np.ndarray | None:
        return z.linear_lower(rows, 1.0) if supports(r.p.z) else None


class ClosedLoop(Level):
    """The successors bounded through the closed loop in affine arithmetic, with the audit of the case's
    forms; only on rows whose radius-free margins pass at the centre (the closed loop bounds sets that
    hold the centre's successor, so it cannot pass the others: skipping them only saves work)."""

    name, gives = "closed_loop", ("margins",)

    def candidates(self, r: Rows, rows: np.ndarray) -> np.ndarray:
        lip, dl, eps = r.lip, M.delta(r.p), r.p.eps
        ok = lip.finite_c & lip.finite_d & (lip.room >= dl) & (lip.err <= eps - dl) & (lip.zy > dl)
        return rows[ok[rows]]

    def margins(self, r: Rows, rows: np.ndarray):
        return successors.margins(r.p, r.cx[rows], r.hx[rows])


INTERVAL, LINEAR, CLOSED_LOOP = Interval(), Linear(), ClosedLoop()


def levels_of(ref) -> tuple[Level, ...]:
    """The levels after the Lipschitz one that a refinement escalates through, in order."""
    out: list[Level] = [INTERVAL]
    if ref.linear:
        out.append(LINEAR)
    if ref.closed_loop:
        out.append(CLOSED_LOOP)
    return tuple(out)


def _asked(levels: tuple[Level, ...], bound: str, r: Rows, open_):
    """The levels that give ``bound``, in order, each with its candidates among the rows open when it is
    reached (``open_()`` is asked again after every level: the one before may have decided rows)."""
    for lv in levels:
        if bound in lv.gives:
            rows = lv.candidates(r, open_())
            if len(rows):
                yield lv, rows


def escalate(r: Rows, levels: tuple[Level, ...], tree, distrust: np.ndarray) -> None:
    """Every level in order on the rows still failing, the levels that bound all three margins first
    (the closed loop: in every adaptive run measured it decided every row that any level decided, so
    the cheaper levels run only on the rows it leaves open, docs/reproduction.md section 9), then kappa
    (the Lipschitz form's margins redone with a tighter kappa), then (d)'s lower bound of z over the
    successor box. The first phase's margins are kept apart and merged at the end, so a row left open
    gets the same margins in either order; a row it decides keeps the Lipschitz form's with K's
    Lipschitz kappa. Counts into ``tree`` (``TreeStats``: the wins, the audit); rows whose case code the
    closed loop's audit found outside its forms are marked in ``distrust``."""
    wins, cl = tree.wins, r.joint
    open_ = lambda: np.nonzero(~r.passing() & ~r.settled)[0]  # noqa: E731
    decided = []  # (level, rows, its passes of (b), (c), (d)): counted once the other levels have run
    for lv, rows in _asked(levels, "margins", r, open_):
        got = lv.margins(r, rows)
        if got is None:
            continue
        cb, cc, cd, audit = got
        tree.note_audit(audit)
        distrust[rows[audit.miss]] = True
        decided.append((lv, rows, (cb >= 0, cc >= 0, cd > 0)))
        for i, new in enumerate((cb, cc, cd)):
            cl[i, rows] = np.fmax(cl[i, rows], new)
    for lv, rows in _asked(levels, "kappa", r, open_):
        kap = lv.kappa(r, rows)
        if kap is None:
            continue
        kap = np.fmin(r.kappa[rows], kap)
        better = kap < r.kappa[rows]
        assert lv.code is not None, f"level {lv.name} gives kappa but has no code in KAPPA_LEVELS"
        r.kwin[rows[better]] = lv.code
        r.kappa[rows] = kap
        r.remargin(rows[better])
    for code, name in enumerate(KAPPA_LEVELS):
        wins.kappa.add(name, int((r.kwin == code).sum()))
    wins.b.add("lipschitz", int((r.mb >= 0).sum()))
    wins.c.add("lipschitz", int((r.mc >= 0).sum()))
    wins.d.add("lipschitz", int((r.md > 0).sum()))
    hope = open_()
    hope = hope[~(r.md[hope] > 0) & r.lip.finite_d[hope]]
    if len(hope):
        z = r.successor_box(hope)  # z's bounds over the successor boxes, shared by the levels
        dl = M.delta(r.p)
        for lv in (lv for lv in levels if "z" in lv.gives):
            at = np.nonzero(np.isin(hope, lv.candidates(r, hope)) & ~(r.md[hope] > 0))[0]
            if not len(at):
                continue
            zlo = lv.z_lower(r, z, at)
            if zlo is None:
                continue
            new = np.fmax(r.md[hope[at]], zlo - dl - M.arithmetic(zlo, dl))
            wins.d.add(lv.name, int((new > 0).sum()))
            r.md[hope[at]] = new
    r.md = np.where(r.lip.finite_d, r.md, np.nan)
    # A margin the Lipschitz form left failing (with the kappa and z levels, on the rows they ran on) is
    # won by the first margins level that passes it: each margin of each row is won once, by one level.
    claimed = [r.mb >= 0, r.mc >= 0, r.md > 0]
    for lv, rows, passes in decided:
        for w, got, ok in zip((wins.b, wins.c, wins.d), claimed, passes):
            w.add(lv.name, int((ok & ~got[rows]).sum()))
            got[rows] |= ok
    r.merge()
