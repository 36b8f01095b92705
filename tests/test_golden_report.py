"""The report of examples/linear, apart from meta, file paths and onnxruntime's own float32 differences,
is byte-for-byte the stored one.

Refactors must not change what nsr-certify says. When a change is meant to (a new field, another
number), regenerate and review the diff:

    python tests/test_golden_report.py --regenerate
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "linear_report.json"


def stable_report() -> str:
    from certifier.engine import Options, run
    from certifier.load import load
    from certifier.report import build_report

    loaded = load(ROOT / "examples" / "linear" / "model.onnx", ROOT / "examples" / "linear" / "manifest.json")
    report = build_report(loaded, run(loaded, Options(workers=1)), {})
    report.pop("meta")
    for key in ("model", "manifest", "case"):
        report["inputs"][key].pop("file")
    # onnxruntime's float32 results depend on its kernels (the CPU); the counts of points do not
    for key in ("z_max_difference", "K_max_difference", "worst_fraction_of_bound"):
        report["deployment"]["onnxruntime_crosscheck"].pop(key)
    return json.dumps(report, indent=1, sort_keys=True) + "\n"


def test_the_linear_report_is_unchanged():
    assert stable_report() == GOLDEN.read_text(), "the report changed: see this file's docstring"


if __name__ == "__main__" and "--regenerate" in sys.argv:
    sys.path.insert(0, str(ROOT))
    GOLDEN.write_text(stable_report())
    print(f"wrote {GOLDEN}")
