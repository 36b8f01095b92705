"""The checks C0-C3 of docs/certificate-spec.md, on NumPy arrays.

Every comparison keeps the margin delta. Margins are reported with the sign convention "a check
holds when its margin is >= 0" (C3 (d) and C2's z-part: "> 0"). A failure is *violated* when the
radius-free version already fails at a centre that is itself a genuine counterexample, and
*inconclusive* otherwise (the centre passes; the Lipschitz margin does not).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from cases.audit import audit_system
from cases.system import System, closed_loop_step
from certifier import margins as M
from certifier.bounds.lipschitz import Bounds, lipschitz_bounds
from certifier.bounds.rows import row_max, row_max_abs, row_min
from certifier.cover.grids import t_cover
from certifier.cover.refine import Refinement, refine_block
from certifier.load import Loaded, with_spec
from certifier.machine import require_ieee
from certifier.problem import Problem
from certifier.results import GROUPS, SUBCHECKS, WORST, InitialResult, StepResult, total
from formats.model import clamp_range


@dataclass
class CheckResult:
    """The outcome of one check: passed or not, with the reasons, counts and worst cells."""

    name: str
    title: str
    passed: bool | None  # None: not run (an earlier check failed)
    reasons: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    margins: dict = field(default_factory=dict)
    worst: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        status = "not run" if self.passed is None else ("pass" if self.passed else "fail")
        return {
            "name": self.name,
            "title": self.title,
            "status": status,
            "reasons": self.reasons,
            "counts": self.counts,
            "margins": self.margins,
            "worst": self.worst,
            "details": self.details,
        }


# --------------------------------------------------------------------------------------------- C0


def finest_radii(refine: Refinement, n: int, nh: int) -> tuple[float, float, float]:
    """(r_x, r_xh, rho) of the finest leaves a refinement allows: the radii C0's output slack is of."""
    fine = refine.finest_half_widths()
    return float(fine[:n].max()), float(fine[n : n + nh].max()), float(fine[n + nh :].max())


def check_c0(loaded: Loaded, refine: bool = False) -> tuple[CheckResult, Bounds, Bounds]:
    """Recompute L_z and L_K; check the output slack of the smallest cells (with refinement: the finest
    leaves the manifest allows, per subsystem)."""
    m = loaded.manifest
    zb, kb = lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k)
    r, rho = loaded.grids.r, loaded.grids.rho
    rx = rxh = r
    if refine:
        n, nh = m.target.states.dim, m.source.states.dim
        state, frame = loaded.grids.state, None
        if m.grid.coordinates is not None:  # the finest leaves' bounding boxes in (x, x_hat)
            cover = t_cover(
                with_spec(loaded.pair.target, m.target), with_spec(loaded.pair.source, m.source), m.grid, m.epsilon
            )
            state, frame = cover.grid, cover.frame
        rx, rxh, rho = finest_radii(Refinement.of(state, loaded.grids.inputs, n, nh, m.grid, frame=frame), n, nh)
        r = max(rx, rxh)
    slack_used = M.output_slack(m.target.lipschitz, m.source.lipschitz, rx, rho, rxh)
    res = CheckResult("C0", "static: network bounds and output slack", True)
    res.details = {
        "L_z": zb.to_json(),
        "L_K": kb.to_json(),
        "L_V": zb.used / 4.0,
        "claims": m.claims,
        "output_slack": {"needed": slack_used, "epsilon": m.epsilon, "r": r, "rho": rho},
    }
    res.margins = {"output_slack": m.epsilon - slack_used}
    if not slack_used < m.epsilon:
        res.passed = False
        res.reasons.append(
            f"the smallest cells leave no output slack: L_h L_x r + L_hh (L_xh r + L_uh rho) = {slack_used!r} >= epsilon = {m.epsilon!r}"
        )
    for key, bound in (("L_z", zb), ("L_K", kb)):
        claim = m.claims.get(key)
        if claim is not None and claim < bound.used * (1 - 1e-9):
            res.details.setdefault("notes", []).append(
                f"the manifest claims {key} = {claim:.6g}, below the recomputed bound {bound.used:.6g} (claims are not used)"
            )
    return res, zb, kb


# --------------------------------------------------------------------------------------------- C1


def check_c1(loaded: Loaded, audit_samples: int = 4000) -> CheckResult:
    """Hashes, dimensions, box consistency, the clamp of K, and the audit of declared constants."""
    m = loaded.manifest
    pair = loaded.pair
    res = CheckResult("C1", "inputs: hashes, dimensions, boxes, clamp, declared constants", True)
    fail = res.reasons.append
    if loaded.model_sha256 != m.model_sha256:
        fail(
            f"model sha256 {loaded.model_sha256} does not match the manifest's {m.model_sha256}: the certificate is for other weights"
        )
    if loaded.case_sha256 != m.source_sha256 or pair is None:
        fail(
            f"case file {loaded.case_file} has sha256 {loaded.case_sha256}, the manifest pins {m.source_sha256}: "
            "the certificate is for other dynamics (the file was not executed)"
        )
    if pair is None:
        res.passed = False
        res.details = {"model_sha256": loaded.model_sha256, "case_sha256": loaded.case_sha256}
        return res
    n, nh, mh, mt = pair.target.n, pair.source.n, pair.source.m, pair.target.m
    want = {"x": n, "x_hat": nh, "u_hat": mh}
    for name, d in want.items():
        if loaded.model_dims[name] != d:
            fail(f"model input '{name}' has width {loaded.model_dims[name]}, the case needs {d}")
    for label, spec, sys in (("target", m.target, pair.target), ("source", m.source, pair.source)):
        for box_name, box, case_box in (
            ("states", spec.states, sys.states),
            ("initial", spec.initial, sys.initial),
            ("inputs", spec.inputs, sys.inputs),
        ):
            if box.dim != case_box.dim:
                fail(f"systems.{label}.{box_name} has dimension {box.dim}, the case's has {case_box.dim}")
            elif not case_box.contains(box):
                fail(
                    f"systems.{label}.{box_name} {box} is not inside the case's {case_box} (where its dynamics are declared)"
                )
        if spec.initial.dim == spec.states.dim and not spec.states.contains(spec.initial):
            fail(f"systems.{label}.initial is not inside systems.{label}.states")
        for key in ("x", "u", "h"):
            declared = getattr(sys.lipschitz, key)
            given = getattr(spec.lipschitz, key)
            if given < declared:
                fail(f"systems.{label}.lipschitz.{key} = {given!r} is below the case's declared {declared!r}")
    if res.reasons:  # dimensions or boxes wrong: nothing below is meaningful
        res.passed = False
        return res
    if loaded.z.in_dim != n + nh:
        fail(f"z takes {loaded.z.in_dim} inputs, needs n + nh = {n + nh}")
    if loaded.k.in_dim != n + nh + mh or loaded.k.out_dim != mt:
        fail(f"K maps {loaded.k.in_dim} -> {loaded.k.out_dim}, needs {n + nh + mh} -> {mt}")
    rng_ = clamp_range(loaded.k)
    if rng_ is None:
        fail("K does not end in a clamp to U (u in U is not guaranteed)")
    elif loaded.k.out_dim == mt:
        lo, hi = rng_
        U = m.target.inputs
        if not (np.all(lo >= U.low) and np.all(hi <= U.high)):
            fail(f"K's final clamp [{lo.tolist()}, {hi.tolist()}] is not inside U = {U}")
    if m.grid.witness_points is not None:
        pts = np.asarray(m.grid.witness_points)
        X0 = m.target.initial
        if pts.shape[1] != n:
            fail(f"grid.witnesses.points have {pts.shape[1]} coordinates, the target has {n}")
        elif not np.all((pts >= X0.low) & (pts <= X0.high)):
            bad = int(np.nonzero(~np.all((pts >= X0.low) & (pts <= X0.high), axis=1))[0][0])
            fail(f"grid.witnesses.points[{bad}] = {pts[bad].tolist()} is not in X0")
    for label, spec, sys in (("target", m.target, pair.target), ("source", m.source, pair.source)):
        fail_shape = _shape_problem(with_spec(sys, spec))
        if fail_shape:
            fail(f"systems.{label}: {fail_shape}")
    if res.reasons:
        res.passed = False
        return res
    audits = []
    for label, spec, sys in (("target", m.target, pair.target), ("source", m.source, pair.source)):
        for a in audit_system(with_spec(sys, spec), samples=audit_samples, seed=0 if label == "target" else 10):
            audits.append({"system": label, **a.to_json()})
            if a.refuted:
                fail(f"systems.{label}.lipschitz: {a.finding()}")
    res.details = {"audit": audits, "model_sha256": loaded.model_sha256, "case_sha256": loaded.case_sha256}
    res.passed = not res.reasons
    return res


def _shape_problem(sys: System, count: int = 16) -> str:
    """The case's declared dimensions, checked on sample points: f gives (N, n) and h gives (N, l).
    (A (N,) output would broadcast against the other system's (N, l) into an (N, N) comparison.)"""
    rng = np.random.default_rng(0)
    x, u = sys.states.sample(rng, count), sys.inputs.sample(rng, count)
    try:
        y, h = np.asarray(sys.step(x, u, np)), np.asarray(sys.output(x, np))
    except Exception as exc:  # noqa: BLE001 - the case's code failing is a finding about the case
        return f"the dynamics or output map raise {type(exc).__name__}: {exc}"
    for what, v in (("step", y), ("the output map", h)):
        if v.dtype != np.float64:
            return f"{what} computes in {v.dtype}, not float64 (nsr's rounding allowances assume float64)"
    if y.shape != (count, sys.n):
        return f"step gives shape {y.shape[1:]} per batch of {count}, the state has {sys.n} coordinates"
    if h.shape != (count, sys.l):
        return f"the output map gives shape {h.shape} for {count} states, output_dim is {sys.l}"
    return ""


# --------------------------------------------------------------------------------------------- C2


def best_witnesses(p: Problem, c: np.ndarray, wper: int, hw: np.ndarray | None = None):
    """For initial-cell centres ``c``: the best witness margin min(mz, mh) and its index, whether some
    witness relates the centre itself, whether some witness passes with mh == 0 exactly (allowed), and
    how many (cell, witness) evaluations met a non-finite value (each fails).

    mz = z(x0, c) - L_z r' - delta (- rounding) must be > 0;
    mh = eps - delta - ||h(x0) - hh(c)|| - L_hh r' (- rounding) >= 0."""
    W = p.witnesses
    hw = p.target.output(W, np) if hw is None else hw
    hc = p.source.output(c, np)
    w_round = M.case_rounding(hw, W)  # per witness
    c_round = M.case_rounding(hc, c)  # per cell
    best = np.full(len(c), -np.inf)
    best_w = np.zeros(len(c), dtype=np.int64)
    centre_ok = np.zeros(len(c), dtype=bool)
    exact = np.zeros(len(c), dtype=bool)
    nonfinite = 0
    zr, hr, dl = M.initial_z_radius(p), M.initial_output_radius(p), M.delta(p)
    for w0 in range(0, len(W), wper):
        Wc = W[w0 : w0 + wper]
        z = p.zval(np.tile(Wc, (len(c), 1)), np.repeat(c, len(Wc), axis=0)).reshape(len(c), len(Wc))
        err = np.max(np.abs(hw[None, w0 : w0 + wper, :] - hc[:, None, :]), axis=2)
        mz = M.total(M.initial_z_terms(z, zr, dl))
        if p.refine is not None:  # spec v1.2: the tighter of L_z r' and z's interval / linear bound
            mz = _initial_z_bounds(p, Wc, c, z, mz)
        mh = M.total(M.initial_output_terms(p.eps, dl, err, hr, w_round[None, w0 : w0 + wper] + c_round[:, None]))
        bad = ~np.isfinite(z) | ~np.isfinite(err)
        nonfinite += int(bad.sum())
        score = np.where(bad, -np.inf, np.minimum(mz, mh))
        j = np.argmax(score, axis=1)
        sc = score[np.arange(len(c)), j]
        better = sc > best
        best = np.where(better, sc, best)
        best_w = np.where(better, w0 + j, best_w)
        centre_ok |= np.any(~bad & (z >= 0) & (err <= p.eps), axis=1)
        exact |= np.any(~bad & (mz > 0) & (mh == 0), axis=1)
    return best, best_w, centre_ok, exact, nonfinite


def _initial_z_bounds(p: Problem, W: np.ndarray, c: np.ndarray, z: np.ndarray, mz: np.ndarray) -> np.ndarray:
    """C2's z margin per (initial cell, witness) where L_z r' does not decide: the lower bound of the
    exact z over {x0} x B(c_k, r'_k) by intervals, then by the linear relaxation (rounded outward, so
    no z rounding term), minus delta and the arithmetic allowance."""
    from certifier.bounds.relaxation import interval_bounds, linear_lower, supports

    dl = M.delta(p)
    ci, wi = np.nonzero(~(mz > 0) & np.isfinite(z))
    if not len(ci):
        return mz
    x0 = W[wi]
    lo = np.concatenate([x0, np.nextafter(c[ci] - p.r0, -np.inf)], axis=1)
    hi = np.concatenate([x0, np.nextafter(c[ci] + p.r0, np.inf)], axis=1)
    zlo, _ = interval_bounds(p.z, lo, hi)
    better = zlo[:, 0] - dl - M.arithmetic(zlo[:, 0], dl)
    if p.refine.linear and supports(p.z):
        rest = np.nonzero(~(better > 0))[0]
        if len(rest):
            lin = linear_lower(p.z, lo[rest], hi[rest], 1.0)
            better[rest] = np.fmax(better[rest], lin - dl - M.arithmetic(lin, dl))
    out = mz.copy()
    out[ci, wi] = np.fmax(mz[ci, wi], better)
    return out


def initial_breakdown(p: Problem, c: np.ndarray, w: np.ndarray) -> dict:
    """C2's margin at one (initial cell centre ``c``, witness ``w``) as its terms: the part that binds (z or
    the outputs) with the same term functions as ``best_witnesses`` (rows are evaluated independently
    of their batch, so the values are the check's)."""
    c, w = np.asarray(c, np.float64)[None, :], np.asarray(w, np.float64)[None, :]
    hw, hc = p.target.output(w, np), p.source.output(c, np)
    zr, hr, dl = M.initial_z_radius(p), M.initial_output_radius(p), M.delta(p)
    z = p.zval(w, c)
    err = np.max(np.abs(hw - hc), axis=1)
    tz = M.initial_z_terms(z, zr, dl)
    th = M.initial_output_terms(p.eps, dl, err, hr, M.case_rounding(hw, w) + M.case_rounding(hc, c))
    mz, mh = np.atleast_1d(M.total(tz)), np.atleast_1d(M.total(th))
    if p.refine is not None:
        mz = _initial_z_bounds(p, w, c, z[:, None], mz[:, None])[:, 0]
    part, terms, margin = ("z", tz, float(mz[0])) if mz[0] <= mh[0] else ("output", th, float(mh[0]))
    signed = {k: float(v[0]) if np.ndim(v) else float(v) for k, v in terms.items()}
    by_terms = float(M.total(signed))
    return {
        "part": part,
        "signed": signed,
        "margin": by_terms,
        "decided_by": "these terms" if by_terms == margin else "a tighter bound than these terms",
        "other_part_margin": float(mh[0] if part == "z" else mz[0]),
    }


def check_c2(p: Problem, chunk: int) -> CheckResult:
    """C2 in this process: every Xh0-cell has a witness x0 in X0 related to all of it (``initial_block``
    over every root initial cell, then ``initial_result``)."""
    return initial_result(p, initial_block(p, 0, p.s0grid.size, chunk))


def initial_blocks(p: Problem, count: int) -> list[tuple[int, int]]:
    """The root initial cells in ``count`` contiguous ranges of flat indices (fewer where there are fewer cells)."""
    n = p.s0grid.size
    k = max(1, min(count, n))
    edges = sorted({i * n // k for i in range(k + 1)})  # integers: a float edge past 2^53 cells loses cells
    return list(zip(edges[:-1], edges[1:]))


def initial_block(p: Problem, start: int, stop: int, chunk: int) -> InitialResult:
    """C2 on the root initial cells of flat indices [start, stop): their best witnesses, and with adaptive
    initial cells their children where they fail only for their width.

    Initial cells are streamed by index in chunks; only counts, the minimum and the worst rows are
    kept, so memory does not grow with the number of cells. With adaptive initial cells
    (``p.c2_levels`` > 0, the manifest's ``grid.min_initial_step``) a cell that fails only
    inconclusively (its centre has a related witness) is replaced by its 2^n_hat children on the grid of
    half the step, down to ``c2_levels`` halvings; each child is checked on its own, with its own best
    witness. The children of a cell tile it exactly (the finer grid's cells, with its own widened
    radius), so every point of Xh0 lies in a checked cell; each cell's outcome depends on the cell
    alone, so the results add up to the same for any chunk size and any split into blocks."""
    grid = p.s0grid
    W = p.witnesses
    hw = p.target.output(W, np)
    wper = max(1, min(len(W), chunk))
    cper = max(1, chunk // wper)
    res = InitialResult()
    levels = int(p.c2_levels)
    if levels:  # a cell's children: 2 i + j along the dimensions of positive width (AxisGrid.finer), i elsewhere
        along = grid.split_dims()
        mult = np.where(along, 2, 1)
        k = int(along.sum())
        offsets = np.zeros((2**k, len(grid.counts)), dtype=np.int64)
        offsets[:, along] = np.stack(np.unravel_index(np.arange(2**k), (2,) * k), axis=-1)
        parents = max(1, cper // 2**k)  # children of this many parents at a time: memory ~ cper rows per level

    def visit(level: int, idx: np.ndarray) -> None:
        """Check the cells ``idx`` (multi-indices on the grid of ``level`` halvings); split or count them."""
        g = grid if level == 0 else grid.finer(level)
        q = p if level == 0 else dataclasses.replace(p, s0grid=g, r0=g.radius)
        for s in range(0, len(idx), cper):
            sub = idx[s : s + cper]
            c = g.centres(sub)
            best, best_w, centre_ok, exact, nf = best_witnesses(q, c, wper, hw)
            res.evaluated += len(c) * len(W)
            failed = ~(best > 0) & ~exact
            viol = failed & ~centre_ok
            split = failed & ~viol & (level < levels)
            if split.any():
                res.split += int(split.sum())
                todo = sub[split]
                for a in range(0, len(todo), parents):
                    kids = (mult * todo[a : a + parents][:, None, :] + offsets[None]).reshape(-1, len(mult))
                    visit(level + 1, kids)
            final = ~split
            res.leaves += int(final.sum())
            res.nonfinite += nf
            failed, viol = failed & final, viol & final
            res.failed += int(failed.sum())
            res.violated += int(viol.sum())
            if final.any():
                res.lowest = min(res.lowest, float(np.min(best[final])))
            for group, mask in (("violated", viol), ("inconclusive", failed & ~viol), ("tightest", final)):
                sel = np.nonzero(mask)[0]
                # worst first, then by the cell's index (row-major, as the cells are numbered)
                order = sel[np.lexsort((*sub[sel].T[::-1], best[sel]))[:WORST]]
                res.add_rows(
                    group,
                    [
                        {
                            "key": (float(best[i]), level, tuple(int(a) for a in sub[i])),
                            "centre": c[i].tolist(),
                            "half_width": q.r0,
                            "level": level,
                            "best_witness": W[best_w[i]].tolist(),
                            "margin": float(best[i]),
                            "status": "violated" if viol[i] else ("inconclusive" if failed[i] else "pass"),
                        }
                        for i in order
                    ],
                )

    for s in range(start, stop, cper):
        ids = np.arange(s, min(s + cper, stop), dtype=np.int64)
        visit(0, np.stack(np.unravel_index(ids, tuple(grid.counts)), axis=-1))
    require_ieee(f"after C2 block [{start}, {stop})", blas=False)
    return res


def initial_result(p: Problem, merged: InitialResult) -> CheckResult:
    """C2's check result from every root initial cell's results added up: counts, the smallest margin,
    the worst rows (the failing ones with their margins as terms: a few evaluations here) and reasons."""
    res = CheckResult("C2", "initial: every source initial cell has a related witness", True)
    grid, levels, n_cells = p.s0grid, int(p.c2_levels), int(p.s0grid.size)
    worst = {g: [dict(r) for r in rows] for g, rows in merged.worst.items()}
    for rows in worst.values():  # the kept failing rows' margins as terms (a few evaluations)
        for row in rows:
            if row["status"] != "pass" and np.isfinite(row["margin"]):
                g = grid if row["level"] == 0 else grid.finer(row["level"])
                q = p if row["level"] == 0 else dataclasses.replace(p, s0grid=g, r0=g.radius)
                row["terms"] = initial_breakdown(q, np.array(row["centre"]), np.array(row["best_witness"]))
    res.counts = {
        "initial_cells": n_cells,
        "witnesses": int(len(p.witnesses)),
        "pairs": int(merged.evaluated),
        "failed": merged.failed,
        "violated": merged.violated,
        "inconclusive": merged.failed - merged.violated,
        "nonfinite": merged.nonfinite,
    }
    if levels:
        res.counts |= {"split": merged.split, "leaves": merged.leaves, "max_halvings": levels}
    res.margins = {"min_best_witness_margin": None if not np.isfinite(merged.lowest) else merged.lowest}
    res.worst = {
        "initial": {
            g: [{k: v for k, v in r.items() if k != "key" and (levels or k != "level")} for r in rows]
            for g, rows in worst.items()
            if rows
        }
    }
    if merged.nonfinite:
        res.passed = False
        res.reasons.append(
            f"{merged.nonfinite} (initial cell, witness) evaluations gave NaN or infinite values (z or the outputs)"
        )
    if merged.failed:
        res.passed = False
        cells = (
            f"{n_cells} source initial cells"
            if not merged.split
            else f"{merged.leaves} source initial cells (after splitting)"
        )
        res.reasons.append(
            f"{merged.failed} of {cells} have no witness related to the whole cell "
            f"({merged.violated} violated: no witness relates even the centre)"
        )
    return res


# --------------------------------------------------------------------------------------------- C3


def step_block(p: Problem, start: int, stop: int, chunk: int, collect: int = 0) -> dict:
    """C3 on the T-cover cells of base indices [start, stop): counts, minimum margins, worst rows.

    With ``collect > 0`` it also returns up to that many failing cells as (x, x_hat, u_hat, half-widths)
    rows (the trainer's counterexamples, as boxes); the certifier itself never collects."""
    idx, X, XH = p.tcover.cells(start, stop)
    st = StepResult(cells=len(X))
    failures = st.failures
    if len(X) == 0:
        return st
    r = p.tcover.r
    t, s = p.target, p.source
    dl = M.delta(p)
    zc = p.zval(X, XH)
    cerr = row_max_abs(t.output(X, np) - s.output(XH, np))
    # A non-finite z or output at a centre fails (such a cell is never out: it is checked in full too).
    st.nonfinite += int((~np.isfinite(zc) | ~np.isfinite(cerr)).sum())
    zr = M.out_radius(p, r)
    out = np.isfinite(zc) & (zc + zr + M.arithmetic(zc, zr, dl) < -dl)
    st.out_cells = int(out.sum())
    act = np.nonzero(~out)[0]
    st.active_cells = len(act)
    J = len(p.ucentres)
    _kappa, rho, rhoh = M.step_radii(p, r)
    zrad = M.successor_z_radius(p, rho, rhoh)
    orad = M.successor_output_radius(p, rho, rhoh)
    exrad = M.exemption_radius(p, rhoh)
    Lh, Lhh, Lz = t.lipschitz.h, s.lipschitz.h, p.Lz
    X_low, X_high = t.states.low, t.states.high
    S_low, S_high = s.states.low, s.states.high
    X_mag = float(np.max(np.abs(X_low) + np.abs(X_high)))
    S_mag = float(np.max(np.abs(S_low) + np.abs(S_high)))
    per = max(1, chunk // J)
    for a0 in range(0, len(act), per):
        rows = act[a0 : a0 + per]
        ci = np.repeat(rows, J)
        uj = np.tile(np.arange(J), len(rows))
        x, xh, uh = X[ci], XH[ci], p.ucentres[uj]
        k, y, yh = closed_loop_step(t, s, p.interface, x, xh, uh)
        y_round = M.case_rounding(y, x, k)
        yh_round = M.case_rounding(yh, xh, uh)
        # Exempt only when the whole box B(yh, rho_hat) misses Xh with margin, and yh is finite (an
        # infinite or NaN source successor is a failure, never "left the domain").
        beyond = row_max(np.maximum(S_low - yh, yh - S_high))
        yh_mag = row_max_abs(yh)
        exempt = np.isfinite(yh_mag) & (beyond > exrad + yh_round + M.arithmetic(beyond, exrad, yh_mag, S_mag))
        live = ~exempt
        st.pairs += len(ci)
        st.evaluations += len(ci)
        st.exempt += int(exempt.sum())
        if not live.any():
            continue
        ci, uj, x, xh, k, y, yh = ci[live], uj[live], x[live], xh[live], k[live], y[live], yh[live]
        y_round, yh_round = y_round[live], yh_round[live]
        y_mag, yh_mag = row_max_abs(y), yh_mag[live]
        finite_k = np.isfinite(row_max_abs(k))
        finite_y, finite_yh = np.isfinite(y_mag), np.isfinite(yh_mag)
        room = row_min(np.minimum(y - X_low, X_high - y))
        terms = {"b_domain": M.domain_terms(room, rho, dl, y_round, y_mag, X_mag)}
        mb = np.where(finite_k & finite_y, M.total(terms["b_domain"]), np.nan)
        hy, hyh = t.output(y, np), s.output(yh, np)
        err = row_max_abs(hy - hyh)
        out_round = M.case_rounding(hy, y) + Lh * y_round + M.case_rounding(hyh, yh) + Lhh * yh_round
        terms["c_output"] = M.output_terms(p.eps, dl, err, orad, out_round, row_max_abs(hy), row_max_abs(hyh))
        mc = np.where(finite_k & finite_y & finite_yh & np.isfinite(err), M.total(terms["c_output"]), np.nan)
        zy = p.zval(y, yh)
        terms["d_relation"] = M.relation_terms(zy, zrad, dl, y_round, yh_round, Lz)
        md = np.where(finite_k & np.isfinite(zy), M.total(terms["d_relation"]), np.nan)
        # A genuine counterexample: the centre pair is in R, its source successor stays in Xh and
        # the radius-free check fails there.
        genuine = (zc[ci] >= 0) & (cerr[ci] <= p.eps) & np.all((yh >= S_low) & (yh <= S_high), axis=1)
        # Written so that NaN and infinities (a case's dynamics or outputs failing somewhere) fail.
        st.nonfinite += int((~np.isfinite(mb) | ~np.isfinite(mc) | ~np.isfinite(md)).sum())
        checks = {
            "b_domain": (mb, ~(mb >= 0), genuine & (room < 0)),
            "c_output": (mc, ~(mc >= 0), genuine & (err > p.eps)),
            "d_relation": (md, ~(md > 0), genuine & (zy < 0)),
        }
        if collect:
            bad = ~(mb >= 0) | ~(mc >= 0) | ~(md > 0)
            if bad.any() and sum(len(f) for f in failures) < collect:
                half = np.r_[p.tcover.grid.steps, p.ugrid.steps] / 2
                rows = np.concatenate([x[bad], xh[bad], p.ucentres[uj[bad]]], axis=1)[:collect]
                failures.append(np.concatenate([rows, np.broadcast_to(half, rows.shape)], axis=1))
        for name, (margin, failed, viol) in checks.items():

            def row(i, k, status, margin=margin, ci=ci, uj=uj, x=x, xh=xh, name=name, terms=terms):  # used at once
                out = {
                    "key": (k, tuple(int(v) for v in idx[ci[i]]), int(uj[i])),
                    "x": x[i].tolist(),
                    "x_hat": xh[i].tolist(),
                    "u_hat": p.ucentres[uj[i]].tolist(),
                    "half_width": r,
                    "input_half_width": p.rho,
                    "margin": float(margin[i]),
                    "status": status,
                }
                if status != "pass":
                    out["terms"] = M.breakdown(p, name, terms[name], i, r, r, p.rho, _kappa, "lipschitz", out["margin"])
                return out

            st.tally(name).record(
                margin,
                failed,
                viol,
                lambda sel, key, ci=ci, uj=uj: sel[_worst_order(key[sel], idx[ci[sel]], uj[sel])],
                row,
            )
    return st


def _worst_order(margin: np.ndarray, cell_idx: np.ndarray, uj: np.ndarray) -> np.ndarray:
    """Indices sorted by (margin, cell index, input index), at least the first WORST of them exact.

    Only rows whose margin is at most the WORST-th smallest can be among the first WORST (ties
    included), so only those are sorted: the result's head is the full sort's."""
    cand = np.arange(len(margin))
    if len(margin) > 4 * WORST:
        kth = np.partition(margin, WORST - 1)[WORST - 1]
        cand = np.nonzero(margin <= kth)[0]
    keys = [uj[cand]] + [cell_idx[cand, d] for d in range(cell_idx.shape[1] - 1, -1, -1)] + [margin[cand]]
    return cand[np.lexsort(keys)]


def c3_block(p: Problem, start: int, stop: int, chunk: int, collect: int = 0) -> StepResult:
    """C3 on the T-cover cells of base indices [start, stop): refined when the problem says so; the
    arithmetic tested after it in the process that computed it (a worker's, say)."""
    if p.refine is not None:
        out = refine_block(p, start, stop, chunk, collect)
    else:
        out = step_block(p, start, stop, chunk, collect)
    require_ieee(f"after C3 block [{start}, {stop})", blas=False)
    return out


def run_task(p: Problem, args: tuple) -> StepResult | InitialResult:
    """One block of work as the backends ship it: C3's ``(start, stop, chunk[, collect])`` or C2's
    ``("initial", start, stop, chunk)``."""
    if args and args[0] == "initial":
        return initial_block(p, *args[1:])
    return c3_block(p, *args)


def merge_blocks(results) -> StepResult:
    """All blocks' results added up (order-free)."""
    return total(results)


def c3_result(merged: StepResult, refine: Refinement | None = None) -> CheckResult:
    res = CheckResult("C3", "step: every related pair and every source input keeps the relation", True)
    res.counts = merged.counts()
    if refine is not None:
        tree = merged.tree.to_json() if merged.tree is not None else {}
        tree.pop("peak_leaves", None)  # how it ran (depends on the chunk size): in the report's meta
        levels = np.asarray(merged.tree.max_levels if merged.tree and merged.tree.max_levels else [0] * refine.dims)
        res.details["refinement"] = {
            "root_steps": refine.steps.tolist(),
            "max_levels": refine.max_level.tolist(),
            "split_weights": refine.weights.tolist(),
            "finest_half_widths": refine.finest_half_widths().tolist(),
            "smallest_leaf_half_widths": refine.half_widths(levels[None, :])[0].tolist(),
            "bounds": refine.bounds,
            "closed_loop": (
                None
                if refine.bounds != "closed-loop"
                else (refine.closed_loop_note or "used where the Lipschitz bound fails")
            ),
            **tree,
        }
    res.margins = {
        name: (None if not np.isfinite(v) else v) for name, v in ((n, merged.tally(n).min_margin) for n in SUBCHECKS)
    }
    res.worst = {
        name: {
            g: [{k: v for k, v in row.items() if k != "key"} for row in merged.tally(name).worst[g]]
            for g in GROUPS
            if g in merged.tally(name).worst
        }
        for name in SUBCHECKS
    }
    labels = {
        "b_domain": "(b) target successor box leaves X",
        "c_output": "(c) successor outputs not epsilon-close with margin",
        "d_relation": "(d) successor not in the relation with margin (z too small)",
    }
    if merged.nonfinite:
        res.passed = False
        res.reasons.append(
            f"{merged.nonfinite} (cell, input) pairs gave NaN or infinite values (the case's dynamics or outputs)"
        )
    for name in SUBCHECKS:
        t = merged.tally(name)
        if t.failed:
            res.passed = False
            res.reasons.append(
                f"{labels[name]}: {t.failed} (cell, input) pairs fail ({t.violated} violated, "
                f"{t.inconclusive} inconclusive); worst margin {t.min_margin:.6g}"
            )
    return res


__all__ = [
    "CheckResult",
    "Problem",
    "best_witnesses",
    "c3_block",
    "c3_result",
    "check_c0",
    "check_c1",
    "check_c2",
    "initial_block",
    "initial_blocks",
    "initial_result",
    "merge_blocks",
    "run_task",
    "step_block",
]
