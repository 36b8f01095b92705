"""Certifier throughput on this machine: (cell, input) pairs per second on the shipped certificates,
onnxruntime on the same K forward pass and chunk, and the float32/float64 matmul peak.

    python benchmarks/certify_throughput.py [--chunk-size 16384] [--repeat 3] [--backends-only]

Prints a table; every figure in the README's performance section comes from this command. The last
table compares, in the same run, the local worker pool with a Dask LocalCluster of as many single-thread
workers on this machine (needs the dask extra; --backends-only prints that table alone).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from certifier.bounds.lipschitz import lipschitz_bounds
from certifier.load import load
from certifier.problem import build_problem
from certifier.run.engine import Options, run
from formats.network import Affine

ROOT = Path(__file__).resolve().parents[1]


def matmul_peak(dtype, n: int = 1024, repeat: int = 5) -> float:
    a = np.random.default_rng(0).normal(size=(n, n)).astype(dtype)
    b = a.copy()
    a @ b
    best = 1e9
    for _ in range(repeat):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def k_flops_per_row(net) -> int:
    return sum(2 * layer.W.shape[0] * layer.W.shape[1] for layer in net.layers if isinstance(layer, Affine))


def refined(folder: Path, factor: float, tmp: Path) -> Path:
    """A copy of a certificate whose manifest asks for grid steps divided by ``factor``."""
    import json
    import shutil

    out = tmp / f"{folder.name}-fine"
    shutil.copytree(folder, out, dirs_exist_ok=True)
    m = json.loads((out / "manifest.json").read_text())
    for key in ("state_step", "input_step"):
        m["grid"][key] /= factor
    (out / "manifest.json").write_text(json.dumps(m))
    return out


def bench(name: str, folder: Path, chunk: int, repeat: int) -> dict:
    loaded = load(folder / "model.onnx", folder / "manifest.json")
    res = {"name": name}
    for workers in (1, os.cpu_count() or 1):
        best = 1e9
        for _ in range(repeat):
            out = run(loaded, Options(workers=workers, chunk_size=chunk, parallel_min_seconds=0.0, refine=False))
            c3 = next(c for c in out.checks if c.name == "C3")
            best = min(best, out.elapsed)
        res[f"pairs_per_s_w{workers}"] = c3.counts["pairs"] / best
        res["pairs"] = c3.counts["pairs"]
        res["verdict"] = "PASS" if out.passed else "FAIL"
    # The K forward pass alone, nsr's NumPy (float64) vs onnxruntime (float32), same rows per call.
    zb, kb = lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k)
    p = build_problem(loaded.manifest, loaded.pair, loaded.z, loaded.k, zb.used, kb.used, False)
    _, x, xh = p.tcover.cells(*p.tcover.blocks(chunk)[0])
    reps = int(np.ceil(chunk / max(len(x), 1)))
    x, xh = np.tile(x, (reps, 1))[:chunk], np.tile(xh, (reps, 1))[:chunk]
    uh = p.ucentres[np.arange(len(x)) % len(p.ucentres)]
    v = np.concatenate([x, xh, uh], 1)
    loaded.k.forward(v)
    t = time.perf_counter()
    for _ in range(repeat):
        loaded.k.forward(v)
    res["k_numpy_rows_per_s"] = repeat * len(v) / (time.perf_counter() - t)
    import onnxruntime as ort

    opts = ort.SessionOptions()
    sess = ort.InferenceSession(loaded.model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])
    feeds = {"x": x.astype(np.float32), "x_hat": xh.astype(np.float32), "u_hat": uh.astype(np.float32)}
    sess.run(["K"], feeds)
    t = time.perf_counter()
    for _ in range(repeat):
        sess.run(["K"], feeds)
    res["k_ort_rows_per_s"] = repeat * len(v) / (time.perf_counter() - t)
    res["k_flops_per_row"] = k_flops_per_row(loaded.k)
    return res


def backends(folder: Path, name: str, chunk: int) -> None:
    """Local pool vs a Dask LocalCluster, same certificate, same machine, same run."""
    try:
        import distributed
    except ImportError:
        print("(no Dask backend row: the dask extra is not installed)")
        return
    workers = os.cpu_count() or 1
    loaded = load(folder / "model.onnx", folder / "manifest.json")
    rows = []
    t = time.perf_counter()
    out = run(loaded, Options(workers=workers, chunk_size=chunk, refine=False))
    rows.append(("local pool", out, time.perf_counter() - t))
    with distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
    ) as cluster:
        t = time.perf_counter()
        out = run(loaded, Options(chunk_size=chunk, cluster=cluster.scheduler_address, refine=False))
        rows.append(("Dask LocalCluster", out, time.perf_counter() - t))
    print(f"backends on one machine ({name}, {workers} workers each, chunk {chunk}):")
    print("| backend | pairs | verdict | wall s (whole run) | end-to-end pairs/s |")
    print("|---|---|---|---|---|")
    for label, out, secs in rows:
        c3 = next(c for c in out.checks if c.name == "C3")
        verdict = "PASS" if out.passed else "FAIL"
        print(f"| {label} | {c3.counts['pairs']:,} | {verdict} | {secs:.1f} | {c3.counts['pairs'] / secs:,.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunk-size", type=int, default=16384)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--backends-only", action="store_true")
    args = ap.parse_args()
    import tempfile

    tmp = Path(tempfile.mkdtemp())
    if args.backends_only:
        backends(refined(ROOT / "examples" / "demo", 2.0, tmp), "demo, steps / 2", args.chunk_size)
        return
    p32, p64 = matmul_peak(np.float32), matmul_peak(np.float64)
    print(f"machine: {os.cpu_count()} cores; matmul peak float32 {p32:.1f} GFLOP/s, float64 {p64:.1f} GFLOP/s")
    print(f"chunk size {args.chunk_size}; best of {args.repeat}; end-to-end = the whole nsr-certify run (C0-C3,")
    print("worker start-up included) divided by the C3 (cell, input) pairs; K rows/s = the K forward pass alone,")
    print("the same rows per call, each library with its default threads")
    hdr = (
        "certificate",
        "pairs",
        "verdict",
        "end-to-end pairs/s (1 worker)",
        f"end-to-end pairs/s ({os.cpu_count()} workers)",
        "K rows/s numpy f64",
        "K rows/s onnxruntime f32",
        "ort/numpy",
        "numpy K GFLOP/s / f64 peak",
    )
    rows = []
    jobs = [(name, ROOT / "examples" / name) for name in ("linear", "demo")]
    jobs += [(f"{name}, steps / 2", refined(ROOT / "examples" / name, 2.0, tmp)) for name in ("linear", "demo")]
    for name, folder in jobs:
        if not (folder / "manifest.json").is_file():
            continue
        r = bench(name, folder, args.chunk_size, 1 if "/" in name else args.repeat)
        gf = r["k_numpy_rows_per_s"] * r["k_flops_per_row"] / 1e9
        rows.append(
            (
                name,
                f"{r['pairs']:,}",
                r["verdict"],
                f"{r['pairs_per_s_w1']:,.0f}",
                f"{r[f'pairs_per_s_w{os.cpu_count()}']:,.0f}",
                f"{r['k_numpy_rows_per_s']:,.0f}",
                f"{r['k_ort_rows_per_s']:,.0f}",
                f"{r['k_ort_rows_per_s'] / r['k_numpy_rows_per_s']:.2f}",
                f"{gf / p64:.3f}",
            )
        )
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print()
    backends(refined(ROOT / "examples" / "demo", 2.0, tmp), "demo, steps / 2", args.chunk_size)


if __name__ == "__main__":
    main()
