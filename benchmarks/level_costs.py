"""CPU time of C3 per evaluation, split by bound level, on the shipped adaptive certificates (one process).

    python benchmarks/level_costs.py [NAME ...] [--source-half H]

NAME: folders of examples/ (default: demo-adaptive pendulum). The pendulum runs on a smaller source box
(--source-half, default 0.125: X̂ = X̂0 = [-H, H]^2; 3.2 M evaluations) so that one process finishes in
about a minute; demo-adaptive runs as shipped. The certifier's code is not changed: the functions of
each level are wrapped with timers (one BLAS thread and glibc's thresholds raised, as in nsr-certify) (time spent inside a nested timed call counts for the inner level
only), and the run is nsr-certify's own (``certifier.run.engine.run``, one in-process worker). Prints, per
level, CPU seconds and microseconds per C3 evaluation (the report's ``evaluations``: (leaf, input) pairs
whose K and successors were evaluated), which is what issue 19's "cost per evaluation" is measured in.

To compare with an older commit, run the same command in a worktree of it, right before or after, on
the same machine (its speed drifts by 10-20 % over a day, so only paired runs compare):

    git worktree add /tmp/old COMMIT && (cd /tmp/old && PYTHONPATH=/tmp/old python benchmarks/level_costs.py)

Levels: centre (z, K, f, f_hat at leaf centres), out test (its Lipschitz part; its interval and linear
calls count below), interval (IBP of z and K), linear (CROWN-style relaxations of z and K), closed loop
(affine successor forms and their audit, source exemption included), and the rest of the adaptive
engine (Lipschitz margins, splitting, bookkeeping).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # as nsr-certify: one BLAS thread
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import certifier.bounds.relaxation as relaxation  # noqa: E402
import certifier.bounds.successors as successors  # noqa: E402
import certifier.checks as checks  # noqa: E402
import certifier.cover.refine as refine  # noqa: E402
import certifier.problem as problem  # noqa: E402
from certifier.load import load  # noqa: E402
from certifier.run.backends import tune_malloc  # noqa: E402
from certifier.run.engine import Options, run  # noqa: E402
from formats.files import write_json_atomic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LEVELS = ("centre", "out test", "interval", "linear", "closed loop")


class Timers:
    """Exclusive CPU time per level inside C3: a timed call's time minus that of the timed calls inside it
    (calls outside C3, such as C2's z evaluations, are not counted)."""

    def __init__(self) -> None:
        self.total = dict.fromkeys((*LEVELS, "C3"), 0.0)
        self.stack: list[float] = []
        self.in_c3 = 0

    def wrap(self, level: str, fn):
        def timed(*args, **kwargs):
            if level != "C3" and not self.in_c3:
                return fn(*args, **kwargs)
            self.in_c3 += level == "C3"
            self.stack.append(0.0)
            t = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.process_time() - t
                inner = self.stack.pop()
                self.total[level] += spent if level == "C3" else spent - inner
                if self.stack:
                    self.stack[-1] += spent
                self.in_c3 -= level == "C3"

        return timed


TARGETS = [
    (problem.Problem, "zval", "centre"),
    (refine, "closed_loop_step", "centre"),
    (refine, "out_test", "out test"),
    (refine, "interval_bounds", "interval"),
    (refine, "linear_lower", "linear"),
    (relaxation.BoxBounds, "inputs", "interval"),  # IBP's layer inputs, shared by the interval and linear levels
    (relaxation.BoxBounds, "interval", "interval"),
    (relaxation.BoxBounds, "linear_lower", "linear"),
    (relaxation.BoxBounds, "linear_range", "linear"),
    (successors, "margins", "closed loop"),
    (successors, "source_exempt", "closed loop"),
    (checks, "refine_block", "C3"),
]


def instrument(timers: Timers) -> list:
    """Wrap every target; returns what to put back."""
    saved = []
    for owner, attr, level in TARGETS:
        fn = getattr(owner, attr)
        saved.append((owner, attr, fn))
        setattr(owner, attr, timers.wrap(level, fn))
    return saved


def manifest_for(name: str, half: float, tmp: Path) -> Path:
    folder = ROOT / "examples" / name
    if name != "pendulum":
        return folder / "manifest.json"
    doc = json.loads((folder / "manifest.json").read_text())
    box = {"low": [-half, -half], "high": [half, half]}
    doc["systems"]["source"]["states"] = box
    doc["systems"]["source"]["initial"] = box
    out = tmp / name / "manifest.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, doc)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=["demo-adaptive", "pendulum"])
    ap.add_argument("--source-half", type=float, default=0.125)
    args = ap.parse_args()
    tune_malloc()  # as nsr-certify and its workers do
    tmp = Path(tempfile.mkdtemp(prefix="nsr-levels-"))
    print(
        "| example | verdict | C3 evaluations | C3 CPU s | "
        + " | ".join(f"{lv} µs" for lv in LEVELS)
        + " | rest µs | total µs |"
    )
    print("|---" * (6 + len(LEVELS)) + "|")
    for name in args.names:
        timers = Timers()
        saved = instrument(timers)
        try:
            loaded = load(ROOT / "examples" / name / "model.onnx", manifest_for(name, args.source_half, tmp))
            out = run(loaded, Options(workers=1, max_pairs=10**12))
        finally:
            for owner, attr, fn in saved:
                setattr(owner, attr, fn)
        c3 = next(c for c in out.checks if c.name == "C3")
        ev = max(1, int(c3.counts.get("evaluations", 0)))
        t = timers.total
        rest = t["C3"] - sum(t[lv] for lv in LEVELS)
        cells = " | ".join(f"{1e6 * t[lv] / ev:.2f}" for lv in LEVELS)
        verdict = "PASS" if out.passed else "FAIL"
        print(
            f"| {name} | {verdict} | {ev:,} | {t['C3']:.1f} | {cells} | {1e6 * rest / ev:.2f} | {1e6 * t['C3'] / ev:.2f} |"
        )


if __name__ == "__main__":
    main()
