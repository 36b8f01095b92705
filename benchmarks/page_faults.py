"""nsr-certify's page faults and CPU time with and without glibc's thresholds raised (tune_malloc).

    python benchmarks/page_faults.py [MODEL MANIFEST] [--repeats 3]

Defaults to examples/demo-adaptive. Each run is a child process (--workers 1, so every block runs in
the child measured); prints minor page faults, CPU seconds, peak RSS and the verdict, best of
``--repeats``, for NSR_MALLOC_TUNING=off (glibc as it starts) and on (the default).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(model: str, manifest: str, tuning: str) -> tuple[int, float, float, int]:
    """(minor faults, CPU s, peak RSS MiB, exit code) of one nsr-certify run in a fresh child."""
    env = {**os.environ, "NSR_MALLOC_TUNING": tuning}
    code = (
        "import resource, subprocess, sys; "
        "rc = subprocess.run([sys.executable, '-m', 'certifier.cli', sys.argv[1], sys.argv[2], '-q', '--workers', '1'])"
        ".returncode; u = resource.getrusage(resource.RUSAGE_CHILDREN); "
        "print(u.ru_minflt, u.ru_utime + u.ru_stime, u.ru_maxrss, rc)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, model, manifest], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    flt, cpu, rss, rc = out.stdout.split()
    return int(flt), float(cpu), int(rss) / 1024, int(rc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", default=str(ROOT / "examples" / "demo-adaptive" / "model.onnx"))
    ap.add_argument("manifest", nargs="?", default=str(ROOT / "examples" / "demo-adaptive" / "manifest.json"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; {Path(args.manifest).parent.name}")
    print("| glibc thresholds | minor page faults | CPU s | peak RSS MiB | exit |")
    print("|---|---|---|---|---|")
    for tuning in ("off", "on"):
        runs = [run(args.model, args.manifest, tuning) for _ in range(args.repeats)]
        flt, cpu, rss, rc = min(runs, key=lambda r: r[1])
        label = "as glibc starts" if tuning == "off" else "raised (tune_malloc)"
        print(f"| {label} | {flt:,} | {cpu:.2f} | {rss:.0f} | {rc} |")


if __name__ == "__main__":
    main()
