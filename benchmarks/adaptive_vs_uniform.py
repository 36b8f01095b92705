"""Adaptive cells against the uniform grid at the same finest cell (issue 9), in one run.

For each shipped certificate and an epsilon sweep over the demo networks, the manifest is rewritten
with root steps and minimum steps (the finest leaf the refinement may reach), split weights are
measured as nsr-train measures them (for the interval and linear runs with the linear level, for the
closed-loop run with its own), and four runs are timed on all cores:

* uniform: ``--refine off`` on a grid whose step is the minimum step (skipped above --uniform-max
  pairs: the cover's upper bound is printed instead);
* adaptive with interval bounds (``--bounds interval``), with the linear escalation (``--bounds
  linear``) and with the closed-loop successor bounds after that (``--bounds closed-loop``, the default).

The pendulum (examples/pendulum, built by examples/build_pendulum.py) runs only the default: its
uniform grid at the finest step is far beyond any budget (the cover's bound is printed), and the
interval and linear levels split its leaves down to the minimum size without certifying it. Its rows
add a fifth run, the same relation and interface with cells in the relation's coordinates (spec v1.6,
``build_pendulum.py --coordinates``), on examples/pendulum's X_hat = [-0.25, 0.25]^2 and on the case's
own [-0.5, 0.5]^2; there the run in (x, x_hat) takes about half an hour on 2 cores and runs only with
``--slow`` (docs/reproduction.md section 7 records it).

It prints one row per configuration (pairs or evaluations, wall seconds, verdict) and, last,
``demo: uniform N pairs, adaptive M evaluations, ratio R`` for the shipped demo at its epsilon.

    python benchmarks/adaptive_vs_uniform.py [--uniform-max 500000000] [--quick] [--slow]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from certifier.load import load  # noqa: E402
from certifier.problem import write_split_weights  # noqa: E402
from certifier.run.engine import Options, cost_of, run  # noqa: E402
from formats.files import write_json_atomic  # noqa: E402
from formats.versions import MANIFEST_VERSION  # noqa: E402

# (label, example folder, epsilon, root step, minimum step, closed loop only, pendulum half box: the
# coordinates run, and for a folder of None the certificate in (x, x_hat) built at it)
CONFIGS = [
    ("linear", "linear", None, 0.06, 0.02, False, None),
    ("demo", "demo", None, 0.04, 0.01, False, None),
    ("demo eps=0.03", "demo", 0.03, 0.02, 0.005, False, None),
    ("demo eps=0.02", "demo", 0.02, 0.02, 0.0025, False, None),
    ("pendulum", "pendulum", None, None, None, True, 0.25),
    ("pendulum X_hat = [-0.5, 0.5]^2", None, None, None, None, True, 0.5),
]


def pendulum(out: Path, half_box: float, coordinates: bool) -> Path:
    """A pendulum certificate built by examples/build_pendulum.py (its folder)."""
    sys.path.insert(0, str(ROOT / "examples"))
    from build_pendulum import build

    build(out, half_box=half_box, coordinates=coordinates)
    return out


def manifest_for(
    folder: Path, out: Path, eps, step: float | None, fine: float | None, uniform: bool, bounds: str = "closed-loop"
) -> Path:
    """The example's manifest with epsilon, root steps (and minimum steps, weights measured at the
    ``bounds`` level) replaced; with ``step`` None the example's own grid (its minimum steps as the
    uniform step when ``uniform``)."""
    doc = json.loads((folder / "manifest.json").read_text())
    if step is None:
        g = doc["grid"]
        if uniform:
            g.update(state_step=g["min_state_step"], input_step=g["min_input_step"])
            for key in ("min_state_step", "min_input_step", "split_weights"):
                g.pop(key, None)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out, doc)
        return out
    doc["format_version"] = MANIFEST_VERSION
    if eps is not None:
        doc["epsilon"] = eps
    doc["grid"].update(state_step=step, input_step=step)
    for key in ("min_state_step", "min_input_step", "split_weights"):
        doc["grid"].pop(key, None)
    if fine is not None:
        doc["grid"].update(min_state_step=fine, min_input_step=fine)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, doc)
    if fine is not None:
        write_split_weights(folder / "model.onnx", out, bounds)
    return out


def timed(model: Path, manifest: Path, **opts) -> tuple[dict, float, str]:
    loaded = load(model, manifest)
    t = time.perf_counter()
    out = run(loaded, Options(workers=os.cpu_count() or 1, max_pairs=10**12, **opts))
    wall = time.perf_counter() - t
    c3 = next(c for c in out.checks if c.name == "C3")
    return c3.counts, wall, "PASS" if out.passed else "FAIL"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--uniform-max", type=int, default=500_000_000, help="run uniform only up to this many pairs")
    ap.add_argument("--quick", action="store_true", help="only the shipped demo (the last line)")
    ap.add_argument("--slow", action="store_true", help="also the 30-minute run in (x, x_hat) of the large pendulum")
    args = ap.parse_args()
    configs = [c for c in CONFIGS if c[0] == "demo"] if args.quick else CONFIGS
    tmp = Path(tempfile.mkdtemp(prefix="nsr-bench-"))
    print(f"cores: {os.cpu_count()}; uniform runs up to {args.uniform_max:,} pairs")
    print(
        "| case | finest step | uniform pairs | s | verdict | adaptive, interval: evaluations | s | verdict "
        "| adaptive, + linear: evaluations | s | verdict | adaptive, + closed loop: evaluations | s | verdict "
        "| relation coordinates: evaluations | s | verdict | ratio |"
    )
    print("| --- " * 18 + "|")
    last = None
    for label, name, eps, step, fine, only, half_box in configs:
        folder = ROOT / "examples" / name if name else pendulum(tmp / label / "xy", half_box, False)
        coords = None
        if half_box is not None:  # the same relation and interface, cells in the relation's coordinates
            cf = pendulum(tmp / label / "xi", half_box, True)
            counts, wall, verdict = timed(cf / "model.onnx", cf / "manifest.json")
            coords = f"{counts['evaluations']:,} | {wall:.1f} | {verdict}"
        model = folder / "model.onnx"
        uni = manifest_for(folder, tmp / label / "uniform.json", eps, fine, None, True)
        ada = manifest_for(folder, tmp / label / "adaptive.json", eps, step, fine, False)
        # Weights measured where splitting matters for that level: the closed loop decides most root
        # leaves at once, so the interval and linear runs get weights measured with the linear level.
        ada_lin = manifest_for(folder, tmp / label / "adaptive-linear.json", eps, step, fine, False, "linear")
        if fine is None:
            fine = json.loads(ada.read_text())["grid"]["min_state_step"]
            step = json.loads(ada.read_text())["grid"]["state_step"]
        bound = cost_of(load(model, uni))["pairs_upper_bound"]
        if bound <= args.uniform_max:
            counts, wall_u, verdict_u = timed(model, uni, refine=False)
            n_u, uni_cells = counts["evaluations"], f"{counts['evaluations']:,}"
        else:
            n_u, wall_u, verdict_u = None, None, "not run"
            uni_cells = f"<= {bound:,}"
        cells = []
        best = None
        for bounds in ("interval", "linear", "closed-loop"):
            if (only and bounds != "closed-loop") or (name is None and not args.slow):
                cells.append("not run | - | -")
                continue
            counts, wall, verdict = timed(model, ada if bounds == "closed-loop" else ada_lin, bounds=bounds)
            cells.append(f"{counts['evaluations']:,} | {wall:.1f} | {verdict}")
            best = counts["evaluations"]
        cells.append(coords or "- | - | -")
        ratio = f"{n_u / best:.1f}" if n_u and best else "-"
        wu = "-" if wall_u is None else f"{wall_u:.1f}"
        print(
            f"| {label} | {fine} (roots {step}) | {uni_cells} | {wu} | {verdict_u} | {' | '.join(cells)} | {ratio} |",
            flush=True,
        )
        if label == "demo":
            last = (n_u, best)
    if last and last[0]:
        print(f"demo: uniform {last[0]:,} pairs, adaptive {last[1]:,} evaluations, ratio {last[0] / last[1]:.1f}")


if __name__ == "__main__":
    main()
