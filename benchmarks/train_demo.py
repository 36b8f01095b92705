"""Train the demo for several seeds and certify each: wall time and verdict per seed.

    python benchmarks/train_demo.py [--seeds 0 1 2] [--out /tmp/nsr-train-bench]

Runs the real commands (nsr-train, then nsr-certify) as a user would; the README's training figures
come from this command.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", default="/tmp/nsr-train-bench")
    args = ap.parse_args()
    bindir = Path(sys.executable).parent
    print(f"machine: {os.cpu_count()} cores")
    print("| seed | nsr-train wall s | nsr-certify exit | verdict |")
    print("|---|---|---|---|")
    passed = 0
    for seed in args.seeds:
        out = Path(args.out) / f"seed{seed}"
        t = time.perf_counter()
        # nsr-train exits 1 when its in-process check did not pass (the best attempt is still written)
        subprocess.run([bindir / "nsr-train", "--out", str(out), "--seed", str(seed), "-q"], check=False)
        wall = time.perf_counter() - t
        rc = subprocess.run(
            [bindir / "nsr-certify", out / "model.onnx", out / "manifest.json", "-q"], capture_output=True
        ).returncode
        passed += rc == 0
        print(f"| {seed} | {wall:.1f} | {rc} | {'PASS' if rc == 0 else 'FAIL'} |")
    print(f"{passed} of {len(args.seeds)} seeds certified")


if __name__ == "__main__":
    main()
