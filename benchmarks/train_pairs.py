"""Train and certify pairs as a user would (nsr-train CASE --out DIR, then nsr-certify): both wall times.

    python benchmarks/train_pairs.py [CASE ...] [--out /tmp/nsr-pairs] [--seed 0]

CASE defaults to the issue 18 pairs: ``pendulum`` and ``examples/pair_a.py``. Each runs with no flag
other than --out (and --seed), so the case's settings are what is measured. Prints the machine's load
with the times: on a shared machine they are not the machine's speed. Also prints the rounds nsr-train
ran (its manifest's ``training.rounds``) and C3's evaluations (nsr-certify's JSON report).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=["pendulum", str(ROOT / "examples" / "pair_a.py")])
    ap.add_argument("--out", default="/tmp/nsr-pairs")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    bindir = Path(sys.executable).parent
    tool = {name: [str(bindir / name)] if (bindir / name).exists() else None for name in ("nsr-train", "nsr-certify")}
    train = tool["nsr-train"] or [sys.executable, "-m", "trainer.cli"]
    certify = tool["nsr-certify"] or [sys.executable, "-m", "certifier.cli"]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    print(
        "| case | nsr-train wall min | nsr-train exit | rounds | nsr-certify wall min | nsr-certify exit | verdict "
        "| C3 evaluations | load |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        out = Path(args.out) / Path(case).stem
        t = time.perf_counter()
        rc_t = subprocess.run([*train, case, "--out", str(out), "--seed", str(args.seed), "-q"]).returncode
        wall_t = (time.perf_counter() - t) / 60
        if not (out / "manifest.json").is_file():
            print(f"| {case} | {wall_t:.1f} | {rc_t} | - | - | - | nothing written | - | {os.getloadavg()[0]:.1f} |")
            continue
        rounds = json.loads((out / "manifest.json").read_text()).get("training", {}).get("rounds", "-")
        report = out / "report.json"
        t = time.perf_counter()
        cmd = [*certify, str(out / "model.onnx"), str(out / "manifest.json"), "-q", "--json", str(report)]
        rc_c = subprocess.run(cmd).returncode
        wall_c = (time.perf_counter() - t) / 60
        verdict = {0: "PASS", 1: "FAIL"}.get(rc_c, f"error {rc_c}")
        print(
            f"| {Path(case).name} | {wall_t:.1f} | {rc_t} | {rounds} | {wall_c:.1f} | {rc_c} | {verdict} "
            f"| {evaluations(report)} | {os.getloadavg()[0]:.1f} |"
        )


def evaluations(report: Path) -> str:
    """C3's evaluations from nsr-certify's JSON report ('-' when there is none)."""
    try:
        checks = json.loads(report.read_text())["checks"]
    except (OSError, ValueError, KeyError):
        return "-"
    c3 = [c for c in checks if c.get("name") == "C3"]
    n = c3[0].get("counts", {}).get("evaluations") if c3 else None
    return "-" if n is None else f"{n:,}"


if __name__ == "__main__":
    main()
