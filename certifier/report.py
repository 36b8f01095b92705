"""The certification report: one JSON document, a JUnit XML file, and a human summary."""

from __future__ import annotations

import datetime as _dt
import math
import platform
import xml.etree.ElementTree as ET
from pathlib import Path

from certifier.load import Loaded
from certifier.run.engine import Outcome
from formats.errors import printable
from formats.files import write_bytes_atomic
from formats.versions import REPORT_FORMAT, REPORT_VERSION

CLAIM = (
    "On the certified boxes X = {X}, X0 = {X0}, U = {U} (target) and Xh = {Xh}, Xh0 = {Xh0}, Uh = {Uh} (source): "
    "for every source initial state in Xh0 there is a target initial state x0 in X0 related to it; "
    "related states have outputs at most epsilon = {eps} apart; and for every related pair and every "
    "source input uh in Uh whose source successor stays in Xh, the interface gives u = K(x, xh, uh) in U "
    "and the successors are related again, with K evaluated exactly or by any IEEE float32 evaluation of "
    "model.onnx (onnxruntime's included) on inputs rounded to float32. Hence, for any controller of the "
    "source and any source run that stays in Xh, the target started at the witness x0 and driven by "
    "u(t) = K(x(t), xh(t), uh(t)) keeps ||h(x(t)) - hh(xh(t))|| <= {eps} at every step (infinity norm), "
    "while the source stays in Xh."
)
EXEMPT_WARNING_SHARE = 0.5


def box_text(box) -> str:
    """A box (a Box or its JSON) as exact numbers: [low, high] per coordinate, joined by x (Python's repr)."""
    low, high = (box["low"], box["high"]) if isinstance(box, dict) else (box.low, box.high)
    return " x ".join(f"[{float(lo)!r}, {float(hi)!r}]" for lo, hi in zip(low, high))


def claim_text(manifest) -> str:
    """The claim of a PASS, every number exact (repr), naming the boxes that were certified."""
    t, s = manifest.target, manifest.source
    return CLAIM.format(
        X=box_text(t.states),
        X0=box_text(t.initial),
        U=box_text(t.inputs),
        Xh=box_text(s.states),
        Xh0=box_text(s.initial),
        Uh=box_text(s.inputs),
        eps=repr(float(manifest.epsilon)),
    )


def vacuity_warnings(outcome: Outcome) -> list[str]:
    """What makes a PASS say little: most pairs exempt, an empty T-cover, every cell out."""
    c3 = next((c for c in outcome.checks if c.name == "C3"), None)
    if c3 is None or c3.passed is None or not c3.counts:
        return []
    warn = []
    cells, active = c3.counts.get("cells", 0), c3.counts.get("active_cells", 0)
    pairs, exempt = c3.counts.get("pairs", 0), c3.counts.get("exempt", 0)
    if cells == 0:
        warn.append("vacuous for claim 3: the T-cover is empty (no cell may meet T), so no step was checked")
    elif active == 0:
        warn.append(f"vacuous for claim 3: every one of the {cells:,} T-cover cells is out of the relation")
    if pairs and exempt > EXEMPT_WARNING_SHARE * pairs:
        warn.append(
            f"vacuous for most inputs: {exempt:,} of {pairs:,} (cell, input) pairs ({100 * exempt / pairs:.1f} %) are "
            "exempt because the source leaves Xh; the claim says nothing about them"
        )
    return warn


def _clean(v):
    """JSON-safe: no NaN or infinities (written as null), tuples as lists."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def paper_conditions(loaded: Loaded, outcome: Outcome) -> dict:
    """The paper's validity inequalities n_lip1, n_lip1.5, n_lip2 (they never decide the verdict)."""
    m = loaded.manifest
    eta, gamma = m.training.get("eta"), m.training.get("gamma")
    t, s = m.target.lipschitz, m.source.lipschitz
    e, eh = 2 * loaded.grids.r, 2 * loaded.grids.rho
    LV, LK = outcome.zb.used / 4.0, outcome.kb.used
    lip1 = t.h * (t.x * e / 2 + t.u * LK * max(e / 2, eh / 2)) + s.h * (s.x * e / 2 + s.u * eh / 2)
    lip15 = LV * (max(t.x, s.x) * e / 2 + max(t.u * LK * e / 2, s.u * eh / 2))
    lip2 = LV * e / 2
    out = {
        "note": "the paper's conditions, with the manifest's eta and gamma and the recomputed bounds; "
        "labelled as the paper's, they do not decide the verdict (see the spec)",
        "e": e,
        "e_hat": eh,
        "L_V": LV,
        "L_K": LK,
        "eta": eta,
        "gamma": gamma,
        "n_lip1": {"lhs": lip1, "rhs": gamma, "holds": None if gamma is None else lip1 <= gamma},
        "n_lip1.5": {
            "lhs": lip15,
            "rhs": None if eta is None else 2 * eta,
            "holds": None if eta is None else lip15 <= 2 * eta,
        },
        "n_lip2": {"lhs": lip2, "rhs": eta, "holds": None if eta is None else lip2 <= eta},
    }
    return out


def build_report(loaded: Loaded, outcome: Outcome, meta_extra: dict) -> dict:
    import numpy
    import onnx
    import onnxruntime

    from certifier.advice import advice
    from formats import __version__

    m = loaded.manifest
    verdict = "PASS" if outcome.passed else "FAIL"
    checks = _clean([c.to_json() for c in outcome.checks])
    return _clean(
        {
            "format": REPORT_FORMAT,
            "format_version": REPORT_VERSION,
            "meta": {
                "tool": "nsr-certify",
                "version": __version__,
                "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "elapsed_seconds": round(outcome.elapsed, 3),
                "libraries": {
                    "python": platform.python_version(),
                    "numpy": numpy.__version__,
                    "onnx": onnx.__version__,
                    "onnxruntime": onnxruntime.__version__,
                },
                **meta_extra,
                "backend": outcome.backend,
            },
            "inputs": {
                "model": {"file": str(loaded.model_path), "sha256": loaded.model_sha256},
                "manifest": {"file": str(loaded.manifest_path), "sha256": loaded.manifest_sha256},
                "case": {
                    "ref": m.case,
                    "constants": m.constants,
                    "file": loaded.case_file,
                    "sha256": loaded.case_sha256,
                },
            },
            "settings": {
                "epsilon": m.epsilon,
                "delta": m.delta,
                "grid": m.grid.to_json(),
                "boxes": {"target": m.target.to_json(), "source": m.source.to_json()},
            },
            "deployment": {
                "rounding": outcome.rounding,
                "onnxruntime_crosscheck": outcome.crosscheck,
                "claimed": {k: m.claims.get(k) for k in ("K_deployment_error", "z_evaluation_error") if k in m.claims},
            },
            "bounds": {
                "L_z": outcome.zb.to_json(),
                "L_K": outcome.kb.to_json(),
                "L_V": outcome.zb.used / 4.0,
                "claimed": m.claims,
            },
            "cost": {k: v for k, v in outcome.cost.items() if k != "estimated_seconds"},
            "covers": outcome.covers,
            "checks": checks,
            "paper_conditions": paper_conditions(loaded, outcome),
            "verdict": verdict,
            "warnings": vacuity_warnings(outcome) if outcome.passed else [],
            "advice": [] if outcome.passed else advice(loaded, outcome, checks),
            "claim": claim_text(m) if outcome.passed else None,
            "claim_not_proven": None if outcome.passed else claim_text(m),
        }
    )


def write_junit(path: str | Path, report: dict) -> None:
    """One JUnit test case per check; a failing check is a <failure> with its reasons."""
    checks = report["checks"]
    suite = ET.Element(
        "testsuite",
        name="nsr-certify",
        tests=str(len(checks)),
        failures=str(sum(c["status"] == "fail" for c in checks)),
        skipped=str(sum(c["status"] == "not run" for c in checks)),
        time=str(report["meta"].get("elapsed_seconds", 0)),
    )
    for c in checks:
        case = ET.SubElement(suite, "testcase", classname="nsr.certificate", name=f"{c['name']} {c['title']}")
        if c["status"] == "fail":
            fail = ET.SubElement(case, "failure", message=printable("; ".join(c["reasons"])[:2000]))
            hints = [f"advice: {a['text']}" for a in report.get("advice", []) if a["check"] == c["name"]]
            fail.text = "\n".join(printable(r) for r in c["reasons"] + hints)  # one line per reason
        elif c["status"] == "not run":
            ET.SubElement(case, "skipped", message="not run: an earlier check failed")
    if report.get("warnings"):
        props = ET.SubElement(suite, "properties")
        for w in report["warnings"]:
            ET.SubElement(props, "property", name="warning", value=printable(w))
        ET.SubElement(suite, "system-out").text = "\n".join(f"warning: PASS, but {w}" for w in report["warnings"])
    root = ET.Element("testsuites")
    root.append(suite)
    write_bytes_atomic(path, ET.tostring(root, encoding="utf-8", xml_declaration=True))


def num(v, spec: str = ".6g") -> str:
    """A number for the summary; None (a non-finite value in the JSON) is said as such."""
    return "non-finite" if v is None else format(v, spec)


def verdict_line(report: dict) -> str:
    if report["verdict"] != "PASS":
        return "verdict: FAIL"
    if report.get("warnings"):
        return "verdict: PASS, but " + "; ".join(report["warnings"])
    return "verdict: PASS"


def summary_lines(report: dict) -> list[str]:
    """A short human summary (printed by the CLI on stderr)."""
    lines = []
    b = report["bounds"]
    lines.append(
        f"bounds: L_z = {num(b['L_z']['used'])} ({b['L_z']['which']}), L_K = {num(b['L_K']['used'])} ({b['L_K']['which']}), "
        f"L_V = L_z/4 = {num(b['L_V'])}; claimed {b['claimed'] or '-'}"
    )
    dep = report.get("deployment") or {}
    if dep.get("rounding"):
        r, x = dep["rounding"], dep.get("onnxruntime_crosscheck") or {}
        lines.append(
            f"float32 deployment: any float32 evaluation of K is within {num(r['K_error_used'], '.3g')} of nsr's float64 K "
            f"(added to kappa); z's float64 evaluation within {num(r['z_error_used'], '.3g')} (kept on every z comparison); "
            f"onnxruntime agreed on {x.get('z_points', 0):,} z and {x.get('K_points', 0):,} K points "
            f"(worst at {num(x.get('worst_fraction_of_bound'), '.2g')} of the bound)"
        )
    boxes = report["settings"]["boxes"]
    lines.append(
        "boxes: "
        + "; ".join(
            f"{side} {name} {box_text(boxes[side][name])}"
            for side in ("target", "source")
            for name in ("states", "initial", "inputs")
        )
        + f"; epsilon {report['settings']['epsilon']!r}, delta {report['settings']['delta']!r}"
    )
    for c in report["checks"]:
        mark = {"pass": "PASS", "fail": "FAIL", "not run": "----"}[c["status"]]
        counts = (
            ", ".join(f"{k}={v:,}" for k, v in c["counts"].items() if isinstance(v, int) and v) if c["counts"] else ""
        )
        lines.append(f"{mark} {c['name']} {c['title']}" + (f"  [{counts}]" if counts else ""))
        tree = c.get("details", {}).get("refinement")
        if tree and tree.get("roots") is not None:
            depth = ", ".join(f"{d}: {n:,}" for d, n in tree["depth"].items())
            wins = "; ".join(
                f"{m} " + ", ".join(f"{b} {n:,}" for b, n in w.items() if n)
                for m, w in tree["wins"].items()
                if any(w.values())
            )
            lines.append(
                f"     refinement: {tree['roots']:,} root pairs, {tree['leaves']:,} leaves (by depth {{{depth}}}), "
                f"{tree['split']:,} splits, smallest leaf half-widths {[float(f'{h:.4g}') for h in tree['smallest_leaf_half_widths']]}"
            )
            if wins:
                lines.append(f"     decided by: {wins}")
        for r in c["reasons"]:
            lines.append(f"     - {r}")
        if c["status"] == "fail":
            for sub, groups in c["worst"].items():
                for group in ("violated", "inconclusive"):
                    for row in groups.get(group, [])[:2]:
                        where = {k: row[k] for k in ("x", "x_hat", "u_hat", "centre", "best_witness") if k in row}
                        lines.append(f"       worst {sub} ({group}): margin {num(row['margin'], '.4g')} at {where}")
            for a in report.get("advice", []):
                if a["check"] == c["name"]:
                    lines.append(f"     advice: {a['text']}")
    pc = report["paper_conditions"]

    def fmt(key):
        c = pc[key]
        holds = "?" if c["holds"] is None else ("holds" if c["holds"] else "fails")
        rhs = "-" if c["rhs"] is None else num(c["rhs"], ".4g")
        return f"{key}: {num(c['lhs'], '.4g')} <= {rhs} {holds}"

    lines.append(
        "paper's conditions (informative only): " + "; ".join(fmt(k) for k in ("n_lip1", "n_lip1.5", "n_lip2"))
    )
    for w in report.get("warnings", []):
        lines.append(f"warning: PASS, but {w}")
    lines.append(verdict_line(report))
    if report["claim"]:
        lines.append("proven: " + report["claim"])
    return lines
