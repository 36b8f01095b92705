"""What to change after a FAIL: for each failing check's worst row, its largest term and the setting that
shrinks it; for an inconclusive FAIL of a uniform manifest, the minimum steps to add and what they cost.

Only words and estimates: nothing here decides a verdict. The terms are the ones the checks computed
(``certifier.margins``, carried in the worst rows' ``terms``); the refinement's cost is the engine's
(root pairs x 2**depth, ``Refinement.max_depth``).
"""

from __future__ import annotations

import dataclasses
import math

from certifier.margins import RADIUS_TERM

SUBCHECK_LABEL = {"b_domain": "(b)", "c_output": "(c)", "d_relation": "(d)", "initial": ""}
MAX_SUGGESTED_HALVINGS = 12  # beyond this the suggestion's cost is not worth printing as a plan
# The signed terms that are each margin's starting value (what the centre gives), per check.
CENTRE_TERMS = ("room", "epsilon", "z_successor", "z_centre")


def _step(grid: dict, kind: str) -> str:
    """The manifest setting that sets a half-width: the minimum step when refining, else the root step."""
    key = f"min_{kind}_step"
    return f"grid.{key} ({grid[key]!r})" if key in grid else f"grid.{kind}_step ({grid[f'{kind}_step']!r})"


def _centre_setting(check: str, sub: str, term: str) -> str:
    if sub == "b_domain" or term == "room":
        return "a K that keeps the target successor further inside X (or a larger X)"
    if check == "C2" and term == "output_error":
        return "a witness closer in output (grid.witnesses: a finer step or other points), or a larger epsilon"
    if term == "output_error":
        return "a larger epsilon, or a tighter interface K (successor outputs closer at the centre)"
    if term in ("z_successor", "z_centre"):
        return "a z larger there (train z and K further): the relation's value at the centre is too small"
    if term == "delta":
        return "a smaller delta"
    return "nothing in the grid: it is rounding (a smaller network or smaller weights)"


def _radius_setting(check: str, terms: dict, grid: dict, lk: float | None) -> tuple[str, str, float]:
    """(part, setting, value) of the largest part of the radius term."""
    if check == "C2":
        return "initial half-width", f"grid.initial_step ({grid['initial_step']!r})", 0.0
    parts = terms.get("radius") or {}
    if not parts:
        return "radius", "smaller cells", 0.0
    part = max(parts, key=lambda k: parts[k] if parts[k] is not None else -math.inf)
    value = parts[part]
    if part == "state_half_widths":
        return part, f"a smaller {_step(grid, 'state')}", value
    if part == "input_half_width":
        return part, f"a smaller {_step(grid, 'input')}", value
    if part == "kappa":
        kap = terms.get("kappa") or {}
        widest = kap.get("widest", "state")
        lk_text = f" (L_K = {lk:.4g})" if lk is not None else ""
        return (
            part,
            f"a tighter K{lk_text}, or a smaller {_step(grid, widest)} (kappa = L_K max(r_x, r_xh, rho_u), "
            f"the {widest} half-width is the largest)",
            value,
        )
    return part, "the networks' rounding: a smaller network or smaller weights", value


def row_advice(check: str, sub: str, row: dict, grid: dict, lk: float | None = None) -> dict | None:
    """The largest term of a failing worst row and the setting that shrinks it (None: no terms)."""
    terms = row.get("terms")
    if not terms or row.get("margin") is None:
        return None
    signed = {k: v for k, v in terms["signed"].items() if v is not None}
    label = f"{check} {SUBCHECK_LABEL.get(sub, sub)}".strip()
    where = f"worst {row['status']} row, margin {row['margin']:.4g}"
    if row["status"] == "violated":
        return {
            "check": check,
            "subcheck": sub,
            "status": "violated",
            "term": None,
            "setting": "the networks or the claim",
            "text": f"{label}: {where}: the centre itself fails (a genuine counterexample), so no smaller cell "
            "helps; change the networks (retrain z and K) or the claim (epsilon, the boxes)",
        }
    radius = RADIUS_TERM.get(sub, "z_radius" if terms.get("part") == "z" else "output_radius")
    negative = {k: -v for k, v in signed.items() if v < 0 and k not in CENTRE_TERMS}
    centre = next((k for k in CENTRE_TERMS if k in signed), None)
    if centre is not None and signed[centre] < 0:
        negative[centre] = -signed[centre]
    if not negative:
        return None
    term = max(negative, key=negative.get)
    if term == radius:
        part, setting, value = _radius_setting(check, terms, grid, lk)
        what = (
            f"{term} {signed[term]:.4g} (largest part: {part} {value:.4g})" if value else f"{term} {signed[term]:.4g}"
        )
    else:
        setting, what = _centre_setting(check, sub, term), f"{term} {signed[term]:.4g}"
    note = (
        "" if terms.get("decided_by") == "these terms" else " (Lipschitz-form terms; a tighter bound gave the margin)"
    )
    return {
        "check": check,
        "subcheck": sub,
        "status": row["status"],
        "term": term,
        "setting": setting,
        "text": f"{label}: {where}: largest term {what}{note}; to shrink it: {setting}",
    }


def _halvings_needed(margin: float, terms: dict) -> int | None:
    """Halvings of every half-width after which the parts that scale with the cell (state, input, kappa)
    leave the margin positive: m + S (1 - 2**-k) > 0, S those parts; None when no k does."""
    parts = terms.get("radius") or {}
    scaling = sum(v for k, v in parts.items() if k != "network_rounding" and v is not None)
    if margin is None or not scaling or scaling + margin <= 0:
        return None
    return max(1, math.floor(math.log2(scaling / (scaling + margin))) + 1)


def refinement_suggestion(loaded, outcome, report_checks: list[dict]) -> dict | None:
    """For a FAIL whose C3 failures are all inconclusive on a manifest without grid.min_* steps: the
    minimum steps that would let the failing cells be split far enough, and the engine's worst-case
    cost of them (root pairs x 2**depth evaluations)."""
    from certifier.cover.refine import Refinement

    m = loaded.manifest
    if m.grid.min_state_step is not None or m.grid.min_input_step is not None:
        return None
    c3 = next((c for c in report_checks if c["name"] == "C3"), None)
    if c3 is None or c3["status"] != "fail":
        return None
    cnt = c3["counts"]
    if cnt.get("nonfinite") or any(cnt.get(f"{s}_violated") for s in RADIUS_TERM):
        return None
    need = 0
    for sub in RADIUS_TERM:
        for row in c3["worst"].get(sub, {}).get("inconclusive", [])[:1]:
            k = _halvings_needed(row.get("margin"), row.get("terms") or {})
            if k is None:
                return None  # the centre's value alone fails: smaller cells cannot help
            need = max(need, k)
    c0 = next((c for c in report_checks if c["name"] == "C0"), None)
    if c0 is not None and c0["status"] == "fail":
        slack = c0["details"].get("output_slack") or {}
        if slack.get("needed") and slack.get("epsilon"):
            need = max(need, math.floor(math.log2(slack["needed"] / slack["epsilon"])) + 1)
    if not need or need > MAX_SUGGESTED_HALVINGS:
        return None
    scale = 2.0**-need
    grid = dataclasses.replace(
        m.grid, min_state_step=m.grid.state_step * scale, min_input_step=m.grid.input_step * scale
    )
    g = loaded.grids
    depth = Refinement.of(g.state, g.inputs, m.target.states.dim, m.source.states.dim, grid).max_depth
    roots = int(outcome.cost.get("pairs_upper_bound", 0))
    evaluations = roots * 2**depth
    return {
        "check": "C3",
        "subcheck": None,
        "status": "inconclusive",
        "term": None,
        "setting": "grid.min_state_step, grid.min_input_step",
        "min_state_step": grid.min_state_step,
        "min_input_step": grid.min_input_step,
        "max_depth": depth,
        "evaluations_upper_bound": evaluations,
        "text": f"every C3 failure is inconclusive and the manifest has no minimum steps: add grid.min_state_step "
        f"= {grid.min_state_step:.4g} and grid.min_input_step = {grid.min_input_step:.4g} ({need} halving(s) of "
        f"each step, which the worst rows' terms need) to split the failing cells; cost: at most {roots:,} root "
        f"pairs x 2^{depth} = {evaluations:,} evaluations (only failing cells are split, usually far fewer)",
    }


def advice(loaded, outcome, report_checks: list[dict]) -> list[dict]:
    """Every piece of advice for a FAIL, worst rows first (per failing check and sub-check), then the
    refinement suggestion."""
    grid = loaded.manifest.grid.to_json()
    lk = outcome.kb.used if outcome.kb is not None else None
    out = []
    for c in report_checks:
        if c["status"] != "fail":
            continue
        for sub, groups in c["worst"].items():
            rows = groups.get("violated") or groups.get("inconclusive") or []
            a = row_advice(c["name"], sub, rows[0], grid, lk) if rows else None
            if a is not None:
                out.append(a)
    s = refinement_suggestion(loaded, outcome, report_checks)
    if s is not None:
        out.append(s)
    return out
