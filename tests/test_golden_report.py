"""The report of examples/linear is the stored one, field by field, on any x86-64 or arm64 CPU.

Refactors must not change what nsr-certify says. When a change is meant to (a new field, another
number), regenerate and review the diff:

    python tests/test_golden_report.py --regenerate

What is compared, and how (``compare`` below):

* exactly: every key, list length, string, boolean, integer and None (the verdict, each check's status
  and reasons, every count, hashes, the claim), and every float made by scalar arithmetic on the inputs
  (boxes, grid steps and half-widths, cell and witness coordinates, the output slack and its margin);
* to ``KERNEL_RTOL``: the floats in ``KERNEL_FLOATS``, which go through BLAS or LAPACK kernels (the
  network evaluations ``v @ W.T`` behind C2's and C3's margins, ``|W| @ P`` and the SVD behind the
  bounds, the rounding analysis's matrix products). Their last bits depend on the kernel the CPU gets;
  a change of the report's meaning moves them by far more;
* ``tightest`` rows by their meaning: the margins in the same order to ``KERNEL_RTOL``, and the cells
  the same set of cells (in any order among margins tied to ``KERNEL_RTOL``, whose order rounding
  decides); a row tied with the list's last margin may be any of the tied cells;
* the constant audit (C1's details) by meaning: which constants, of which system, declared as what,
  refuted or not, exactly; the observed ratio within ``SEARCH_RTOL`` of the declared constant of the
  stored one; the two points a valid witness: inside the boxes the
  audit samples, differing only where the constant says (the state for L_x and L_h, the input for
  L_u), with the ratio recomputed at them equal to the reported one. The audit's search follows the
  ratios the case's functions give, whose last bits may differ between CPUs.
* not at all: meta (time, versions), file paths, and onnxruntime's own float32 differences (its
  kernels); the number of points onnxruntime was compared on is compared.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "linear_report.json"

# Floats computed through BLAS/LAPACK kernels (path patterns, "/"-joined keys, lists as [i]).
KERNEL_FLOATS = [
    r"(bounds|checks\[0\]/details)/L_[zK]/(a_row_sum_product|b_abs_product|c_spectral_sqrt_n|used)",
    r"(bounds|checks\[0\]/details)/L_V",
    r"paper_conditions/(L_K|L_V|n_lip[0-9.]+/lhs)",
    r"deployment/rounding/[zK]/(float32_error|float32_vs_float64|float64_error|peak_intermediate)(\[\d+\])?",
    r"deployment/rounding/(K|z)_error_used",
    r"checks\[[23]\]/margins/[a-z_]+",
    r"checks\[[23]\]/worst/[a-z_]+/[a-z]+\[\d+\]/margin",
]
# Relative (and, near 0, absolute) difference allowed for them: thousands of ulps, far below any
# margin or bound a change of meaning would move.
KERNEL_RTOL, KERNEL_ATOL = 1e-12, 1e-15
# The audit's observed ratio may differ from the stored one by this fraction of the declared constant:
# the search samples a plateau near the constant and lands elsewhere on it when rounding differs (it
# was 3e-4 between two CPUs before the search decided by intervals, not last bits).
SEARCH_RTOL = 1e-3


def stable_report() -> dict:
    from certifier.load import load
    from certifier.report import build_report
    from certifier.run.engine import Options, run

    loaded = load(ROOT / "examples" / "linear" / "model.onnx", ROOT / "examples" / "linear" / "manifest.json")
    report = build_report(loaded, run(loaded, Options(workers=1)), {})
    report.pop("meta")
    for key in ("model", "manifest", "case"):
        report["inputs"][key].pop("file")
    # onnxruntime's float32 results depend on its kernels (the CPU); the counts of points do not
    for key in ("z_max_difference", "K_max_difference", "worst_fraction_of_bound"):
        report["deployment"]["onnxruntime_crosscheck"].pop(key)
    return report


def text(report: dict) -> str:
    return json.dumps(report, indent=1, sort_keys=True) + "\n"


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=KERNEL_RTOL, abs_tol=KERNEL_ATOL)


def _kernel(path: str) -> bool:
    return any(re.fullmatch(p, path) for p in KERNEL_FLOATS)


def compare(stored, got, path: str, systems: dict) -> list[str]:
    """The differences that matter between a stored and a computed report (see the module docstring)."""
    if path == "checks[1]/details/audit":
        return compare_audit(stored, got, path, systems)
    if path.endswith("/tightest"):
        return compare_tightest(stored, got, path)
    if isinstance(stored, dict) and isinstance(got, dict):
        if stored.keys() != got.keys():
            return [f"{path}: keys {sorted(stored)} != {sorted(got)}"]
        return [d for k in stored for d in compare(stored[k], got[k], f"{path}/{k}".lstrip("/"), systems)]
    if isinstance(stored, list) and isinstance(got, list):
        if len(stored) != len(got):
            return [f"{path}: {len(got)} items, stored {len(stored)}"]
        return [d for i, (s, g) in enumerate(zip(stored, got)) for d in compare(s, g, f"{path}[{i}]", systems)]
    if type(stored) is float and type(got) is float and _kernel(path):
        return [] if _close(stored, got) else [f"{path}: {got!r}, stored {stored!r} (beyond {KERNEL_RTOL})"]
    if type(stored) is not type(got) or stored != got:
        return [f"{path}: {got!r}, stored {stored!r}"]
    return []


def compare_tightest(stored: list, got: list, path: str) -> list[str]:
    """Rows sorted by margin: margins pairwise close; cells the same, up to the order of tied margins."""
    if len(stored) != len(got):
        return [f"{path}: {len(got)} rows, stored {len(stored)}"]
    out = []
    for i, (s, g) in enumerate(zip(stored, got)):
        if not _close(s["margin"], g["margin"]):
            out.append(f"{path}[{i}]/margin: {g['margin']!r}, stored {s['margin']!r}")
    if out or not stored:
        return out
    last = stored[-1]["margin"]
    cell = lambda row: json.dumps({k: v for k, v in row.items() if k != "margin"}, sort_keys=True)  # noqa: E731
    left = [(cell(s), s["margin"]) for s in stored]
    for i, g in enumerate(got):
        match = next((j for j, (c, m) in enumerate(left) if c == cell(g) and _close(m, g["margin"])), None)
        if match is not None:
            left.pop(match)
        elif not _close(g["margin"], last):  # a row tied with the cut-off may be another tied cell
            out.append(f"{path}[{i}]: {g} is not a stored row")
    return out


def compare_audit(stored: list, got: list, path: str, systems: dict) -> list[str]:
    """The audit's findings exactly, its search results as valid witnesses near the stored ratios."""
    from cases.audit import audit_boxes, witness_ratio

    exact = ("system", "constant", "declared", "refuted", "nonfinite")
    if [[s[k] for k in exact] for s in stored] != [[g[k] for k in exact] for g in got]:
        return [
            f"{path}: findings {[[g[k] for k in exact] for g in got]}, stored {[[s[k] for k in exact] for s in stored]}"
        ]
    out = []
    for i, (s, g) in enumerate(zip(stored, got)):
        where, kind, declared = f"{path}[{i}]", g["constant"], g["declared"]
        if g["observed"] is None or s["observed"] is None:
            if g["observed"] != s["observed"]:
                out.append(f"{where}/observed: {g['observed']!r}, stored {s['observed']!r}")
            continue
        if abs(g["observed"] - s["observed"]) > SEARCH_RTOL * declared:
            out.append(f"{where}/observed: {g['observed']!r}, stored {s['observed']!r} (beyond {SEARCH_RTOL})")
        system = systems[g["system"]]
        xbox, ubox = audit_boxes(system, kind)
        a, b = g["point_a"], g["point_b"]
        for name, p in (("point_a", a), ("point_b", b)):
            for key, box in (("x", xbox), ("u", ubox)):
                if not all(lo <= v <= hi for v, lo, hi in zip(p[key], box.low, box.high, strict=True)):
                    out.append(f"{where}/{name}/{key}: {p[key]} is not in the audited box")
        same = "x" if kind == "L_u" else "u"
        if a[same] != b[same]:
            out.append(f"{where}: the points differ in {same} ({a[same]} vs {b[same]}), not a {kind} pair")
        ratio = witness_ratio(system, kind, a, b)
        if not _close(ratio, g["observed"]):
            out.append(f"{where}: the ratio at the reported points is {ratio!r}, reported {g['observed']!r}")
    return out


def audited_systems() -> dict:
    """The linear pair as C1 audits it (the manifest's boxes and constants), by system name."""
    from certifier.load import load, with_spec

    loaded = load(ROOT / "examples" / "linear" / "model.onnx", ROOT / "examples" / "linear" / "manifest.json")
    m, pair = loaded.manifest, loaded.pair
    return {s.name: with_spec(s, spec) for s, spec in ((pair.target, m.target), (pair.source, m.source))}


def test_the_linear_report_is_unchanged():
    diffs = compare(json.loads(GOLDEN.read_text()), json.loads(text(stable_report())), "", audited_systems())
    assert not diffs, "the report changed (see this file's docstring):\n" + "\n".join(diffs)


if __name__ == "__main__" and "--regenerate" in sys.argv:
    sys.path.insert(0, str(ROOT))
    GOLDEN.write_text(text(stable_report()))
    print(f"wrote {GOLDEN}")
