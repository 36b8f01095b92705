"""C3 on adaptive cells: root cells from the manifest's grid, split where a check fails only inconclusively.

A leaf is a box in the joint space (x, x_hat, u_hat): per dimension d a level k_d and an index i_d, the
interval [low_d + i_d w_d, low_d + (i_d + 1) w_d] with w_d = root_step_d / 2**k_d. Children halve one
dimension, so the leaves of a root always tile it exactly, whatever was split (docs/certificate-spec.md,
"Adaptive cells"). Each leaf is checked on its own with the better of two sound bounds per margin
(``certifier.margins``): Lipschitz radii per subsystem, or interval bounds (IBP) of the networks over the
leaf's box, and for z and K a linear relaxation (``certifier.bounds.relaxation``) where those two fail.

Outcome of a leaf: dropped (misses T), out (no point in R), exempt (the source has left Xh), passed,
failed (violated at its centre, non-finite, or inconclusive at the minimum size) or split (inconclusive
with room to split: its children are checked instead). The split dimension is, in each group (x, x_hat,
u_hat), the widest one with room, scored by the group's largest ``grid.split_weights`` entry times its
width (ties: the lowest d); a leaf far from passing is halved up to 4 times at once (``_halvings``). Both
are functions of the leaf alone, so the tree, and with it every count and margin, is the same for any chunk size, worker
count or order of processing. Each root is refined depth-first in batches of at most ``chunk`` leaves:
memory is bounded by ``chunk * (16 depth + 2)`` leaves (a batch halved up to 4 times at once), the depth by
the manifest's minimum steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cases.system import closed_loop_step
from certifier import margins as M
from certifier.bounds import successors
from certifier.bounds.relaxation import interval_bounds, linear_lower, linear_lower_form, supports
from certifier.bounds.rows import row_max, row_max_abs
from certifier.cover import levels
from certifier.cover.coordinates import Frame
from certifier.results import WORST, StepResult, TreeStats
from formats.network import widen

INF = np.inf
BOUND_LEVELS = ("interval", "linear", "closed-loop")


@dataclass(frozen=True)
class Refinement:
    """How root cells are split: the joint box's lows, the root widths, the most halvings and the weights
    per dimension (x, then x_hat, then u_hat)."""

    low: np.ndarray
    steps: np.ndarray
    mag: np.ndarray
    max_level: np.ndarray
    weights: np.ndarray
    n: int
    nh: int
    bounds: str = "closed-loop"  # "interval", "linear" (then the relaxation) or "closed-loop" (then affine successors)
    closed_loop_note: str | None = None  # why the closed loop cannot be bounded for this problem (None: it can)
    frame: Frame | None = None  # relation coordinates: leaves are boxes in xi (then u_hat), not in (x, x_hat)

    @staticmethod
    def of(state_grid, input_grid, n: int, nh: int, grid, bounds: str = "closed-loop", frame=None) -> Refinement:
        """From the root grids (``AxisGrid`` over X x Xh, or over Xi with a ``frame``, and over Uh) and the
        manifest's ``Grid``."""
        low = np.r_[state_grid.low, input_grid.low].astype(np.float64)
        steps = np.r_[state_grid.steps, input_grid.steps].astype(np.float64)
        high = low + steps * np.r_[state_grid.counts, input_grid.counts]
        finest = np.r_[
            np.full(n + nh, grid.finest_state_step if grid.min_state_step is not None else np.inf),
            np.full(input_grid.steps.size, grid.finest_input_step if grid.min_input_step is not None else np.inf),
        ]
        levels = np.zeros(steps.size, dtype=np.int64)
        for d in range(steps.size):
            while levels[d] < 60 and steps[d] / 2.0 ** (levels[d] + 1) >= finest[d] * (1 - 1e-12):
                levels[d] += 1
        weights = np.ones(steps.size) if grid.split_weights is None else np.asarray(grid.split_weights, np.float64)
        if bounds not in BOUND_LEVELS:
            raise ValueError(f"bounds must be one of {BOUND_LEVELS}, got {bounds!r}")
        return Refinement(
            low, steps, np.maximum(np.abs(low), np.abs(high)), levels, weights, n, nh, bounds, None, frame
        )

    @property
    def linear(self) -> bool:
        """Escalate to the linear relaxation where intervals do not decide."""
        return self.bounds in ("linear", "closed-loop")

    @property
    def closed_loop(self) -> bool:
        """Then bound the successors by the closed loop in affine arithmetic (``certifier.bounds.successors``)."""
        return self.bounds == "closed-loop" and self.closed_loop_note is None

    def for_problem(self, p) -> Refinement:
        """This refinement with the closed loop's availability for problem ``p`` recorded."""
        from certifier.bounds.successors import available

        note = available(p) if self.bounds == "closed-loop" else None
        return dataclasses.replace(self, closed_loop_note=note)

    @property
    def dims(self) -> int:
        return int(self.steps.size)

    @property
    def max_depth(self) -> int:
        return int(self.max_level.sum())

    def finest_half_widths(self) -> np.ndarray:
        """The finest leaf's half-widths in (x, x_hat, u_hat) (with a frame: of its bounding box in v)."""
        hw = self.half_widths(self.max_level[None, :])[0]
        if self.frame is None:
            return hw
        ns = self.n + self.nh
        return np.r_[self.frame.half_widths(hw[:ns]), hw[ns:]]

    def boxes(self, c: np.ndarray, hw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centres, half-widths, empty) in (x, x_hat, u_hat) of leaves with centres ``c`` and half-widths
        ``hw`` in the leaves' own coordinates: the leaves themselves without a frame; with one, each
        parallelepiped's bounding box intersected with X x X_hat (``empty``: it misses X x X_hat)."""
        if self.frame is None:
            return c, hw, np.zeros(len(c), bool)
        ns = self.n + self.nh
        cb, hb, empty = self.frame.clipped(*self.frame.boxes(c[:, :ns], hw[:, :ns]))
        return np.concatenate([cb, c[:, ns:]], axis=1), np.concatenate([hb, hw[:, ns:]], axis=1), empty

    def widths(self, lvl: np.ndarray) -> np.ndarray:
        return self.steps * np.ldexp(1.0, -lvl)

    def half_widths(self, lvl: np.ndarray) -> np.ndarray:
        """Half the width, widened by 4 ulps of itself and of the box's magnitude (the centres are rounded)."""
        w = self.widths(lvl)
        return np.nextafter(w / 2.0 * (1.0 + 4 * M.EPS) + 4 * M.EPS * self.mag, INF)

    def centres(self, lvl: np.ndarray, idx: np.ndarray) -> np.ndarray:
        return self.low + (idx + 0.5) * self.widths(lvl)

    @property
    def groups(self) -> list[np.ndarray]:
        """The dimensions of x, of x_hat and of u_hat: each system's constants see only the largest
        half-width among its own coordinates."""
        n, ns = self.n, self.n + self.nh
        if self.frame is not None:  # xi's coordinates mix the systems' own: each is its own group
            return [np.array([d]) for d in range(ns)] + [np.arange(ns, self.dims)]
        return [np.arange(0, n), np.arange(n, ns), np.arange(ns, self.dims)]

    def choose(self, lvl: np.ndarray, room: np.ndarray) -> np.ndarray:
        """The dimension to halve per row: in each group (x, x_hat, u_hat) the widest dimension with room
        (ties: the lowest), scored by the group's largest weight times that width; the best score wins
        (ties: the lowest dimension). A function of the levels and the manifest alone."""
        widths = np.where(room, self.widths(lvl), -1.0)
        best = np.full(len(lvl), -np.inf)
        pick = np.zeros(len(lvl), dtype=np.int64)
        for g in self.groups:
            if not len(g):
                continue
            j = g[np.argmax(widths[:, g], axis=1)]
            w = widths[np.arange(len(lvl)), j]
            score = np.where(w > 0, float(self.weights[g].max()) * w, -np.inf)
            better = score > best
            best = np.where(better, score, best)
            pick = np.where(better, j, pick)
        return pick

    def split(self, lvl: np.ndarray, idx: np.ndarray, times=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(splittable rows, children's levels, children's indices): each splittable row is halved along
        its best dimension, and its halves again ``times - 1`` more times (per row, 1 when None) without
        being checked in between (they are predicted to fail); rows at the minimum size stay."""
        room = lvl < self.max_level
        can = room.any(axis=1)
        todo = np.ones(int(can.sum()), np.int64) if times is None else np.asarray(times, np.int64)[can]
        out_l, out_i = [lvl[:0]], [idx[:0]]
        cur_l, cur_i = lvl[can], idx[can]
        while len(cur_l):
            room = cur_l < self.max_level
            go = room.any(axis=1) & (todo > 0)
            out_l.append(cur_l[~go])
            out_i.append(cur_i[~go])
            cur_l, cur_i, todo = cur_l[go], cur_i[go], todo[go] - 1
            if not len(cur_l):
                break
            d = self.choose(cur_l, room[go])
            rows = np.arange(len(d))
            lo_l, lo_i = cur_l.copy(), cur_i.copy()
            lo_l[rows, d] += 1
            lo_i[rows, d] *= 2
            hi_i = lo_i.copy()
            hi_i[rows, d] += 1
            cur_l, cur_i, todo = (
                np.concatenate([lo_l, lo_l]),
                np.concatenate([lo_i, hi_i]),
                np.concatenate([todo, todo]),
            )
        return can, np.concatenate(out_l), np.concatenate(out_i)


def out_test(p, lo: np.ndarray, hi: np.ndarray, zc: np.ndarray, rx: np.ndarray, rxh: np.ndarray, stats: TreeStats):
    """Rows whose state box holds no point with z >= 0: the smallest of three upper bounds of the exact z
    over the box (Lipschitz from the centre; IBP and the linear relaxation only where the centre itself is
    below -delta and the cheaper bounds do not decide: elsewhere no upper bound can)."""
    dl = M.delta(p)
    ub = zc + M.leaf_out_radius(p, rx, rxh)
    out = np.isfinite(zc) & (ub + M.arithmetic(ub, dl) < -dl)
    wins = stats.wins.out
    wins.lipschitz += int(out.sum())
    hope = np.nonzero(~out & np.isfinite(zc) & (zc + M.z_rounding(p) + M.arithmetic(zc, dl) < -dl))[0]
    if len(hope):
        _, ibp = interval_bounds(p.z, lo[hope], hi[hope])
        ub_h = np.fmin(ub[hope], ibp[:, 0])
        ok = ub_h + M.arithmetic(ub_h, dl) < -dl
        wins.interval += int(ok.sum())
        rest = hope[~ok]
        if len(rest) and p.refine.linear and supports(p.z):
            lin = -linear_lower(p.z, lo[rest], hi[rest], -1.0)
            ub_l = np.fmin(ub_h[~ok], lin)
            ok_l = ub_l + M.arithmetic(ub_l, dl) < -dl
            wins.linear += int(ok_l.sum())
            out[rest[ok_l]] = True
        out[hope[ok]] = True
    return out


def form_drop(p, ref: Refinement, cx: np.ndarray, hx: np.ndarray, form=None) -> np.ndarray:
    """Rows (leaves in relation coordinates, state part: xi centres ``cx``, half-widths ``hx``) whose
    parallelepiped misses T: some coordinate of h(x) - h_hat(x_hat), bounded on the leaf's form, lies
    beyond eps by more than rounding on the whole leaf. Only for outputs that are projections (a type:
    their forms are exact selections of the state's, no case code runs); otherwise none. ``form``: the
    leaves' forms when already built (``ref.frame.form(cx, hx)``)."""
    ct, cs = p.target.output_coords, p.source.output_coords
    if ct is None or cs is None or not len(cx):
        return np.zeros(len(cx), bool)
    F = ref.frame.form(cx, hx) if form is None else form
    diff = F[:, list(ct)] - F[:, [ref.n + j for j in cs]]
    with np.errstate(invalid="ignore"):
        gap = np.maximum(diff.lower() - p.eps, -p.eps - diff.upper())
        beyond = row_max(gap - M.arithmetic(gap, p.eps))
    return beyond > 0


def form_out(p, ref: Refinement, cx: np.ndarray, hx: np.ndarray, stats: TreeStats, form=None) -> np.ndarray:
    """Rows (as in :func:`form_drop`) whose parallelepiped holds no point with z >= 0: z's linear
    relaxation maximised over the leaf's form (its first layer's pre-activations from the form itself),
    below -delta. Tried only where z at the form's centre is below -delta (elsewhere no upper bound can
    be); counted as the closed-loop level of the out test (it bounds z on the leaf's form)."""
    out = np.zeros(len(cx), bool)
    if not len(cx) or not (ref.linear and supports(p.z)):
        return out
    dl = M.delta(p)
    F = ref.frame.form(cx, hx) if form is None else form
    n = ref.n
    zc = p.zval(F.c[:, :n], F.c[:, n:])
    hope = np.nonzero(np.isfinite(zc) & (zc + M.z_rounding(p) + M.arithmetic(zc, dl) < -dl))[0]
    if len(hope):
        ub = -linear_lower_form(p.z, F[hope], -1.0)
        ok = ub + M.arithmetic(ub, dl) < -dl
        stats.wins.out.closed_loop += int(ok.sum())
        out[hope[ok]] = True
    return out


def _state_tests(p, ref: Refinement, cx, hx, c, hw, zc, cerr, tree: TreeStats) -> tuple[np.ndarray, np.ndarray]:
    """(dropped, out) of leaves' state parts (own coordinates ``cx``, ``hx``; boxes in (x, x_hat) ``c``,
    ``hw``, with z and the output error at the box centres): the keep test of T and the out test on the
    boxes, and with relation coordinates the same two on the leaves' forms."""
    n, ns = ref.n, ref.n + ref.nh
    x, xh = c[:, :n], c[:, n:ns]
    rx, rxh = hw[:, :n].max(axis=1), hw[:, n:ns].max(axis=1)
    hx_, hxh = p.target.output(x, np), p.source.output(xh, np)
    window = M.leaf_keep_window(p, rx, rxh)
    allow = M.case_rounding(hx_, x) + M.case_rounding(hxh, xh)
    allow = allow + M.arithmetic(cerr, window, row_max_abs(hx_), row_max_abs(hxh))
    dropped = np.isfinite(cerr) & (cerr > window + allow)
    out = np.zeros(len(c), bool)
    rest = np.nonzero(~dropped)[0]
    if ref.frame is not None and len(rest):  # the leaves' forms, built once for both tests
        F = ref.frame.form(cx[rest, :ns], hx[rest, :ns])
        gone = form_drop(p, ref, cx[rest, :ns], hx[rest, :ns], F)
        dropped[rest[gone]] = True
        keep = np.nonzero(~gone)[0]
        rest = rest[keep]
        out[rest[form_out(p, ref, cx[rest, :ns], hx[rest, :ns], tree, F[keep])]] = True
        rest = rest[~out[rest]]
    if len(rest):
        slo, shi = widen(c[rest, :ns], hw[rest, :ns])
        out[rest] = out_test(p, slo, shi, zc[rest], rx[rest], rxh[rest], tree)
    return dropped, out


def refine_block(p, start: int, stop: int, chunk: int, collect: int = 0) -> StepResult:
    """C3 on the root cells of base indices [start, stop) of the T-cover, refined (see the module doc)."""
    ref: Refinement = p.refine
    idx, X, XH = p.tcover.cells(start, stop)
    st = StepResult(cells=len(X), tree=TreeStats())
    if len(X) == 0:
        return st
    n, nh = ref.n, ref.nh
    ns = n + nh
    hw = ref.half_widths(np.zeros((1, ref.dims), dtype=np.int64))[0]
    if ref.frame is None:  # the T-cover kept these cells by the same keep test: only the out test
        zc = p.zval(X, XH)
        cerr = row_max_abs(p.target.output(X, np) - p.source.output(XH, np))
        rx, rxh = np.full(len(X), hw[:n].max()), np.full(len(X), hw[n:ns].max())
        st.nonfinite += int((~np.isfinite(zc) | ~np.isfinite(cerr)).sum())
        lo, hi = widen(np.concatenate([X, XH], axis=1), hw[:ns])
        out = out_test(p, lo, hi, zc, rx, rxh, st.tree)
    else:  # cells of Xi whose (wider) bounding box meets X x X_hat: tested here, as whole cells
        lvl0 = np.zeros((len(X), ref.dims), dtype=np.int64)
        cx = ref.centres(lvl0, np.concatenate([idx, lvl0[:, ns:]], axis=1))
        hx = np.broadcast_to(hw, cx.shape)
        c, hb, empty = ref.boxes(cx, hx)
        zc = p.zval(c[:, :n], c[:, n:ns])
        cerr = row_max_abs(p.target.output(c[:, :n], np) - p.source.output(c[:, n:ns], np))
        dropped, out = empty.copy(), np.zeros(len(X), bool)
        rest = np.nonzero(~empty)[0]
        dropped[rest], out[rest] = _state_tests(
            p, ref, cx[rest], hx[rest], c[rest], hb[rest], zc[rest], cerr[rest], st.tree
        )
        st.tree.dropped += int(dropped.sum())
        st.cells -= int(dropped.sum())
        st.nonfinite += int(((~np.isfinite(zc) | ~np.isfinite(cerr)) & ~dropped).sum())
        out &= ~dropped
    st.out_cells += int(out.sum())
    st.tree.finish(np.zeros((int(out.sum()), ref.dims), dtype=np.int64))
    act = np.nonzero(~out)[0] if ref.frame is None else np.nonzero(~out & ~dropped)[0]
    st.active_cells = len(act)
    J = len(p.ucentres)
    uidx = np.stack(np.unravel_index(np.arange(J), tuple(p.ugrid.counts)), axis=-1).astype(np.int64)
    per = max(1, chunk // J)
    for a0 in range(0, len(act), per):
        rows = act[a0 : a0 + per]
        ci = np.repeat(rows, J)
        leaf_idx = np.concatenate([idx[ci], np.tile(uidx, (len(rows), 1))], axis=1)
        st.tree.roots += len(ci)
        stack = [(np.zeros_like(leaf_idx), leaf_idx, np.ones(len(ci), dtype=bool))]
        while stack:
            st.tree.peak_leaves = max(st.tree.peak_leaves, sum(len(s[0]) for s in stack))
            lvl, li, is_root = stack.pop()
            split = _check_leaves(p, ref, lvl, li, is_root, st, collect)
            if split is not None and len(split[0]):
                l2, i2 = split
                for s0 in range(0, len(l2), chunk):
                    stack.append((l2[s0 : s0 + chunk], i2[s0 : s0 + chunk], np.zeros(len(l2[s0 : s0 + chunk]), bool)))
    return st


def _check_leaves(p, ref: Refinement, lvl, li, is_root, st: StepResult, collect: int, probe=None):
    """Check one batch of leaves; count the final ones into ``st``; return the children of the leaves to
    split (levels, indices). ``probe`` (an array, one entry per leaf) receives each checked leaf's
    smallest margin (+inf where the leaf is dropped, out or exempt): used to measure split weights."""
    tree = st.tree
    n, nh = ref.n, ref.nh
    ns = n + nh
    t, s = p.target, p.source
    # The leaves in their own coordinates (cx, hx: with relation coordinates xi, then u_hat) and as boxes
    # of (x, x_hat, u_hat) (c, hw: the leaves, or the parallelepipeds' bounding boxes within X x X_hat,
    # which hold every point of R in them); every box-based bound below runs on c, hw.
    cx, hx = ref.centres(lvl, li), ref.half_widths(lvl)
    c, hw, empty = ref.boxes(cx, hx)
    x, xh, uh = c[:, :n], c[:, n:ns], c[:, ns:]
    rx, rxh, ru = hw[:, :n].max(axis=1), hw[:, n:ns].max(axis=1), hw[:, ns:].max(axis=1)
    N = len(c)
    tree.tests += N
    depth = lvl.sum(axis=1)
    cerr = row_max_abs(t.output(x, np) - s.output(xh, np))
    zc = p.zval(x, xh)
    # A leaf that cannot meet T, or whose parallelepiped misses X x X_hat, holds no point of R; a leaf
    # with no point where z >= 0 is out. Roots were tested as whole cells (by the cover and refine_block).
    dropped, out = empty & ~is_root, np.zeros(N, dtype=bool)
    nr = np.nonzero(~is_root & ~empty)[0]
    if len(nr):
        dropped[nr], out[nr] = _state_tests(p, ref, cx[nr], hx[nr], c[nr], hw[nr], zc[nr], cerr[nr], tree)
    tree.dropped += int(dropped.sum())
    keep = np.nonzero(~dropped)[0]
    at = keep
    c, hw, x, xh, uh, cx, hx = c[keep], hw[keep], x[keep], xh[keep], uh[keep], cx[keep], hx[keep]
    rx, rxh, ru, lvl, li, depth, cerr = rx[keep], rxh[keep], ru[keep], lvl[keep], li[keep], depth[keep], cerr[keep]
    is_root, zc, out = is_root[keep], zc[keep], out[keep]
    # Roots' centres were counted non-finite at the cell level already.
    st.nonfinite += int(((~np.isfinite(zc) | ~np.isfinite(cerr)) & ~is_root).sum())
    n_out = int(out.sum())
    st.out_cells += n_out
    tree.finish(lvl[out])
    live = np.nonzero(~out)[0]
    at = at[live]
    if not len(live):
        return None
    c, hw, x, xh, uh, cx, hx = c[live], hw[live], x[live], xh[live], uh[live], cx[live], hx[live]
    rx, rxh, ru, lvl, li, depth = rx[live], rxh[live], ru[live], lvl[live], li[live], depth[live]
    zc, cerr = zc[live], cerr[live]
    st.evaluations += len(c)
    k, y, yh = closed_loop_step(t, s, p.interface, x, xh, uh)
    y_round = M.case_rounding(y, x, k)
    yh_round = M.case_rounding(yh, xh, uh)
    S_low, S_high = s.states.low, s.states.high
    # The source successor does not depend on K: exempt leaves are decided before anything else.
    _, rhoh = M.leaf_successor_radii(p, rx, rxh, ru, 0.0)
    S_mag = float(np.max(np.abs(S_low) + np.abs(S_high)))
    beyond = row_max(np.maximum(S_low - yh, yh - S_high))
    yh_mag = row_max_abs(yh)
    exrad = M.exemption_radius(p, rhoh)
    exempt = np.isfinite(yh_mag) & (beyond > exrad + yh_round + M.arithmetic(beyond, exrad, yh_mag, S_mag))
    tree.wins.exempt.lipschitz += int(exempt.sum())
    # Rows where the audit found the case's code outside its forms: C1 fails; they are final (never split:
    # finer leaves of a case that is not one function would only find the same).
    distrust = np.zeros(len(c), dtype=bool)
    if ref.closed_loop:  # the source successor's whole range, by affine arithmetic, where the box does not decide
        cand = np.nonzero(~exempt & np.isfinite(yh_mag) & (beyond > 0))[0]
        if len(cand):
            ex, audit = successors.source_exempt(p, cx[cand], hx[cand])
            exempt[cand[ex]] = True
            tree.wins.exempt.closed_loop += int(ex.sum())
            tree.note_audit(audit)
            distrust[cand[audit.miss]] = True
    st.exempt += int(exempt.sum())
    st.pairs += int(exempt.sum())
    tree.finish(lvl[exempt])
    L = np.nonzero(~exempt)[0]
    at = at[L]
    if not len(L):
        return None
    c, hw, x, xh, uh, k, y, yh, cx, hx = c[L], hw[L], x[L], xh[L], uh[L], k[L], y[L], yh[L], cx[L], hx[L]
    rx, rxh, ru, y_round, yh_round = rx[L], rxh[L], ru[L], y_round[L], yh_round[L]
    lvl, li, depth, zc, cerr, distrust = lvl[L], li[L], depth[L], zc[L], cerr[L], distrust[L]
    lip = levels.Lipschitz(p, x, k, y, yh, y_round, yh_round)
    # A centre pair in R whose source successor stays in Xh and whose radius-free check fails is a
    # genuine counterexample: it fails whatever the bounds, so no tighter bound is tried for it.
    genuine = (zc >= 0) & (cerr <= p.eps) & np.all((yh >= S_low) & (yh <= S_high), axis=1)
    viol = {
        "b_domain": genuine & (lip.room < 0),
        "c_output": genuine & (lip.err > p.eps),
        "d_relation": genuine & (lip.zy < 0),
    }
    any_viol = viol["b_domain"] | viol["c_output"] | viol["d_relation"]
    # The Lipschitz level's margins, then every further level on the rows still failing (certifier.cover.levels).
    rows = levels.Rows(p, cx, hx, c, hw, k, lip, any_viol)
    levels.escalate(rows, levels.levels_of(ref), tree, distrust)
    mb, mc, md, kappa = rows.mb, rows.mc, rows.md, rows.kappa
    margins = {"b_domain": mb, "c_output": mc, "d_relation": md}
    if probe is not None:
        probe[at] = np.where(np.isnan(mb) | np.isnan(mc) | np.isnan(md), -np.inf, np.minimum(np.minimum(mb, mc), md))
    failed = {"b_domain": ~(mb >= 0), "c_output": ~(mc >= 0), "d_relation": ~(md > 0)}
    nonfinite = ~np.isfinite(mb) | ~np.isfinite(mc) | ~np.isfinite(md)
    any_fail = failed["b_domain"] | failed["c_output"] | failed["d_relation"]
    inconclusive = any_fail & ~any_viol & ~nonfinite & ~distrust
    times = _halvings(
        p,
        rx[inconclusive],
        rxh[inconclusive],
        ru[inconclusive],
        kappa[inconclusive],
        {k: v[inconclusive] for k, v in margins.items()},
    )
    can, l2, i2 = ref.split(lvl[inconclusive], li[inconclusive], times)
    to_split = np.zeros(len(md), dtype=bool)
    to_split[np.nonzero(inconclusive)[0][can]] = True
    tree.split += int(to_split.sum())
    final = ~to_split
    st.nonfinite += int((nonfinite & final).sum())
    st.pairs += int(final.sum())
    tree.finish(lvl[final])
    if collect:
        bad = any_fail & final
        if bad.any() and sum(len(f) for f in st.failures) < collect:
            st.failures.append(np.concatenate([x[bad], xh[bad], uh[bad], hw[bad]], axis=1)[:collect])
    fi = np.nonzero(final)[0]
    if len(fi):

        def explain(name: str, j: int, margin: float) -> dict:
            """Leaf row ``j``'s margin as the terms of its Lipschitz-form bound with its kappa."""
            terms = lip.terms(rx, rxh, ru, kappa, np.array([j]))[name]
            kbound = levels.KAPPA_LEVELS[rows.kwin[j]]
            return M.breakdown(p, name, terms, 0, rx[j], rxh[j], ru[j], kappa[j], kbound, margin)

        _tally(st, fi, margins, failed, viol, lvl, li, depth, x, xh, uh, hw, ref, explain)
    return l2, i2


def measure_split_weights(p, samples: int = 512) -> np.ndarray:
    """Weights for ``grid.split_weights``: per dimension, the mean gain in the smallest margin from
    halving that dimension of a failing root leaf, per unit of its width (so that weight * width
    estimates what splitting a dimension gains). Measured on a deterministic sample of failing root
    leaves (the first T-cover cells in order); all ones when none fails. Written into the manifest by
    the trainer, so the certifier's tree does not depend on the machine that measured them."""
    ref: Refinement = p.refine
    roots = []
    J = len(p.ucentres)
    uidx = np.stack(np.unravel_index(np.arange(J), tuple(p.ugrid.counts)), axis=-1).astype(np.int64)
    for a, b in p.tcover.blocks(max(1, samples)):
        idx, _, _ = p.tcover.cells(a, b)
        if len(idx):
            roots.append(np.concatenate([np.repeat(idx, J, axis=0), np.tile(uidx, (len(idx), 1))], axis=1))
        if sum(len(r) for r in roots) >= 8 * samples:
            break
    if not roots:
        return np.ones(ref.dims)
    li = np.concatenate(roots)
    lvl = np.zeros_like(li)
    scratch = StepResult(tree=TreeStats())
    base = np.full(len(li), np.inf)
    _check_leaves(p, ref, lvl, li, np.zeros(len(li), bool), scratch, 0, base)
    bad = np.nonzero(np.isfinite(base) & (base < 0))[0]
    if not len(bad):
        return np.ones(ref.dims)
    bad = bad[np.linspace(0, len(bad) - 1, min(samples, len(bad))).astype(np.int64)]
    gains = np.zeros(ref.dims)
    for g in ref.groups:
        g = g[ref.max_level[g] > 0]
        if not len(g):
            continue
        # Halve every dimension of the group (its largest half-width is what the constants see).
        l2, i2 = lvl[bad], li[bad]
        for d in g:
            lo_i = i2.copy()
            lo_i[:, d] *= 2
            hi_i = lo_i.copy()
            hi_i[:, d] += 1
            l2 = l2.copy()
            l2[:, d] += 1
            l2, i2 = np.concatenate([l2, l2]), np.concatenate([lo_i, hi_i])
        m = np.full(len(l2), np.inf)
        _check_leaves(p, ref, l2, i2, np.zeros(len(l2), bool), scratch, 0, m)
        child = m.reshape(2 ** len(g), len(bad)).min(axis=0)
        gain = np.where(np.isfinite(child), child, 0.0) - base[bad]
        gains[g] = float(np.mean(np.maximum(gain, 0.0))) / float(ref.steps[g].max())
    if not np.any(gains > 0):
        return np.ones(ref.dims)
    w = gains / gains.max()
    return np.where(w > 0, np.maximum(w, 1e-6), 1e-6)


def split_weights(p) -> list[float]:
    """``measure_split_weights`` rounded to 6 significant digits, as manifests store them."""
    return [float(f"{w:.6g}") for w in measure_split_weights(p)]


SKIP = 4  # splits at most done at once without checking the halves in between
SPLITS_PER_HALVING = 3  # single-dimension splits counted per predicted halving of every dimension


def _halvings(p, rx, rxh, ru, kappa, margins) -> np.ndarray:
    """How many times to halve a failing leaf before checking again: its radius terms R scale at best
    with its half-widths, so a failing margin m needs R to shrink by -m, at least log2(R / (R + m))
    halvings of every dimension. Leaves far from passing skip the checks of halves that would fail
    anyway (only the work changes: every leaf that is kept is checked)."""
    rho, rhoh = M.leaf_successor_radii(p, rx, rxh, ru, kappa)
    radius = {
        "b_domain": rho,
        "c_output": M.successor_output_radius(p, rho, rhoh),
        "d_relation": M.leaf_successor_z_radius(p, rho, rhoh),
    }
    need = np.zeros(len(rx))
    with np.errstate(divide="ignore", invalid="ignore"):
        for name, m in margins.items():
            R = radius[name]
            k = np.where(m < 0, -np.log2(np.clip(1 + m / R, 2.0**-SKIP, 1.0)), 0.0)
            need = np.maximum(need, np.nan_to_num(k, nan=0.0))
    return 1 + np.clip(np.ceil(need * SPLITS_PER_HALVING) - 1, 0, SKIP - 1).astype(np.int64)


def _tally(st, fi, margins, failed, viol, lvl, li, depth, x, xh, uh, hw, ref: Refinement, explain) -> None:
    """Counts, minimum margins and worst rows of the final leaves ``fi``."""
    ns = ref.n + ref.nh

    def worst_first(sel, key):
        """The rows ``sel`` by (margin, levels, indices), candidates only (the merge's own order)."""
        if len(sel) > 4 * WORST:
            kth = np.partition(key[sel], WORST - 1)[WORST - 1]
            sel = sel[key[sel] <= kth]
        j = fi[sel]
        cols = [li[j, d] for d in range(li.shape[1] - 1, -1, -1)]
        cols += [lvl[j, d] for d in range(lvl.shape[1] - 1, -1, -1)]
        return sel[np.lexsort([*cols, key[sel]])]

    for name in margins:
        margin = margins[name][fi]

        def row(i, k, status, margin=margin, name=name):
            j = fi[i]
            out = {
                "key": (k, tuple(int(v) for v in np.r_[lvl[j], li[j]]), int(depth[j])),
                "x": x[j].tolist(),
                "x_hat": xh[j].tolist(),
                "u_hat": uh[j].tolist(),
                "half_width": float(hw[j, :ns].max()),
                "input_half_width": float(hw[j, ns:].max()),
                "half_widths": hw[j].tolist(),
                "depth": int(depth[j]),
                "margin": float(margin[i]),
                "status": status,
            }
            if status != "pass":
                out["terms"] = explain(name, int(j), out["margin"])
            return out

        st.tally(name).record(margin, failed[name][fi], viol[name][fi], worst_first, row)


__all__ = ["Refinement", "measure_split_weights", "out_test", "refine_block", "split_weights"]
