"""Running the checks: fail-fast order C0, C1, C2, C3, the grid checks streamed in blocks over workers.

The verdict, every count and every margin are identical for any chunk size and worker count: blocks
are fixed slices of the cover's enumeration, each row's arithmetic does not depend on its batch
(formats.network evaluates in fixed-size blocks), and results merge with order-free operations
(sums, minima, and worst rows sorted by (margin, cell index, input index)).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from cases.system import Box
from certifier.bounds import Bounds
from certifier.checks import CheckResult, Problem, c3_result, check_c0, check_c1, check_c2, merge_blocks, step_block
from certifier.cover import AxisGrid, TCover
from certifier.crosscheck import crosscheck
from certifier.load import Loaded, with_spec

DEFAULT_MAX_PAIRS = 300_000_000


@dataclass
class Options:
    workers: int = 0  # 0: all cores
    chunk_size: int = 16384
    max_pairs: int = DEFAULT_MAX_PAIRS
    force: bool = False
    fail_fast: bool = True
    audit_samples: int = 4000
    parallel_min_seconds: float = 3.0  # below this estimated serial time, run in-process


class TooExpensive(Exception):
    """The (cell, input) pair count is above --max-pairs."""


@dataclass
class Outcome:
    checks: list[CheckResult]
    zb: Bounds
    kb: Bounds
    cost: dict
    covers: dict
    elapsed: float
    rounding: dict | None = None  # the networks' float32 / float64 bounds (None: not reached)
    crosscheck: dict | None = None

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


def _steps(loaded: Loaded) -> dict:
    m = loaded.manifest
    tgrid = AxisGrid.over(_joint(m.target.states, m.source.states), m.grid.state_step)
    ugrid = AxisGrid.over(m.source.inputs, m.grid.input_step)
    return {"r": tgrid.radius, "rho": ugrid.radius}


def _joint(a: Box, b: Box) -> Box:
    return Box(np.r_[a.low, b.low], np.r_[a.high, b.high])


# Worker processes rebuild the problem from the same bytes the parent read.
_WORKER: dict = {}


def _worker_init(
    model_bytes: bytes, manifest_obj: dict, manifest_name: str, base: str, zb_used: float, kb_used: float
) -> None:
    from pathlib import Path

    import cases
    from formats.manifest import parse_manifest
    from formats.model import parse_model

    m = parse_manifest(manifest_obj, manifest_name)
    z, k, _dims, _meta = parse_model(model_bytes)
    pair = cases.load(m.case, m.constants or None, expect_sha256=m.source_sha256, base=Path(base))
    _WORKER["p"] = build_problem(m, pair, z, k, zb_used, kb_used)


def build_problem(m, pair, z, k, Lz, LK) -> Problem:
    g = m.grid
    return Problem.over(
        with_spec(pair.target, m.target),
        with_spec(pair.source, m.source),
        z,
        k,
        Lz,
        LK,
        m.epsilon,
        m.delta,
        g.state_step,
        g.input_step,
        g.initial_step,
        g.witness_step,
        g.witness_points,
    )


def _worker_block(args: tuple[int, int, int]) -> dict:
    start, stop, chunk = args
    return step_block(_WORKER["p"], start, stop, chunk)


MAX_MATERIALISED = 20_000_000  # input-cell centres or witnesses held in memory at most


def cost_of(loaded: Loaded) -> dict:
    """Cover sizes from the grids alone (nothing is enumerated), in Python ints."""
    m = loaded.manifest
    target = with_spec(loaded.pair.target, m.target)
    source = with_spec(loaded.pair.source, m.source)
    tcover = TCover(target, source, m.grid.state_step, m.epsilon)
    inputs = AxisGrid.over(source.inputs, m.grid.input_step).size
    initial = AxisGrid.over(source.initial, m.grid.initial_step).size
    wit = (len(m.grid.witness_points) if m.grid.witness_points is not None else 0) + (
        AxisGrid.over(target.initial, m.grid.witness_step).size if m.grid.witness_step is not None else 0
    )
    return {
        "t_cover_candidates": tcover.candidates,
        "input_cells": inputs,
        "pairs_upper_bound": tcover.candidates * inputs,
        "initial_cells": initial,
        "witnesses": wit,
        "initial_pairs": initial * wit,
    }


def plan(loaded: Loaded, zb: Bounds, kb: Bounds) -> tuple[Problem, dict]:
    m = loaded.manifest
    p = build_problem(m, loaded.pair, loaded.z, loaded.k, zb.used, kb.used)
    return p, cost_of(loaded)


def run(
    loaded: Loaded,
    opts: Options,
    say: Callable[[str], None] = lambda s: None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Outcome:
    """Run the checks; ``say`` receives diagnostics, ``progress(done_blocks, total, cells)``."""
    t0 = time.perf_counter()
    checks: list[CheckResult] = []
    c0, zb, kb = check_c0(loaded, _steps(loaded))
    checks.append(c0)
    names = [
        ("C1", "inputs: hashes, dimensions, boxes, clamp, declared constants"),
        ("C2", "initial: every source initial cell has a related witness"),
        ("C3", "step: every related pair and every source input keeps the relation"),
    ]

    def stop_here() -> Outcome:
        for name, title in names[len(checks) - 1 :]:
            checks.append(CheckResult(name, title, None, ["not run: an earlier check failed"]))
        return Outcome(
            checks,
            zb,
            kb,
            cost,
            covers,
            time.perf_counter() - t0,
            deployment.get("rounding"),
            deployment.get("crosscheck"),
        )

    deployment: dict = {}

    cost: dict = {}
    covers: dict = {}
    if not c0.passed and opts.fail_fast:
        return stop_here()
    c1 = check_c1(loaded, opts.audit_samples)
    checks.append(c1)
    if not c1.passed:  # nothing below is meaningful with wrong inputs
        return stop_here()
    cost = cost_of(loaded)
    say(
        f"cost: {cost['t_cover_candidates']:,} candidate cells x {cost['input_cells']:,} input cells = "
        f"at most {cost['pairs_upper_bound']:,} (cell, input) pairs; {cost['initial_cells']:,} initial cells x "
        f"{cost['witnesses']:,} witnesses"
    )
    too_big = [
        f"{cost['pairs_upper_bound']:,} (cell, input) pairs" if cost["pairs_upper_bound"] > opts.max_pairs else "",
        f"{cost['initial_pairs']:,} (initial cell, witness) pairs" if cost["initial_pairs"] > opts.max_pairs else "",
    ]
    too_big = [t for t in too_big if t]
    if too_big and not opts.force:
        raise TooExpensive(
            f"{' and '.join(too_big)} is above --max-pairs {opts.max_pairs:,}; "
            "use a coarser grid, raise --max-pairs, or pass --force"
        )
    for key in ("input_cells", "witnesses"):
        if cost[key] > MAX_MATERIALISED:
            raise TooExpensive(
                f"{cost[key]:,} {key.replace('_', ' ')} is more than nsr holds in memory ({MAX_MATERIALISED:,})"
            )
    p, cost = plan(loaded, zb, kb)  # FormatError when a network can leave the float32 range
    deployment["rounding"] = p.rounding.to_json()
    say(
        f"rounding: deployed float32 K within {p.k_error:.3g} of nsr's float64 K (added to kappa); "
        f"z's float64 evaluation within {p.z_error:.3g}"
    )
    deployment["crosscheck"] = crosscheck(p, loaded.model_bytes, loaded.model_path.name).to_json()
    covers = {
        "t_cover": p.tcover.to_json(),
        "input_cover": {**p.ugrid.to_json(), "cells": len(p.ucentres)},
        "initial_cover": {**p.s0grid.to_json(), "cells": p.s0grid.size},
        "witnesses": len(p.witnesses),
    }
    blocks = p.tcover.blocks(opts.chunk_size)
    # Calibrate before the heavy work: one C3 block, and z on one chunk of (initial cell, witness) rows.
    tc = time.perf_counter()
    first = step_block(p, *blocks[0], opts.chunk_size)
    dt = max(time.perf_counter() - tc, 1e-6)
    rows = min(cost["initial_pairs"], opts.chunk_size)
    tz = time.perf_counter()
    if rows:
        w = p.witnesses[np.arange(rows) % len(p.witnesses)]
        p.zval(w, np.repeat(p.s0grid.centres(np.zeros((1, p.s0grid.counts.size), dtype=np.int64)), rows, 0))
    c2_est = (time.perf_counter() - tz) * cost["initial_pairs"] / max(rows, 1)
    workers = opts.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(blocks) - 1)) if len(blocks) > 1 else 1
    if dt * (len(blocks) - 1) < opts.parallel_min_seconds:  # starting worker processes would cost more than it saves
        workers = 1
    est = dt * (len(blocks) - 1) / workers + c2_est
    cost["estimated_seconds"] = round(est, 1)
    say(f"estimated time: {est:.0f} s (C2 about {c2_est:.0f} s; C3 on {workers} worker(s), {len(blocks):,} blocks)")
    c2 = check_c2(p, opts.chunk_size)
    checks.append(c2)
    if not c2.passed and opts.fail_fast:
        return stop_here()
    results = [first]
    if progress:
        progress(1, len(blocks), first["stats"]["cells"])
    rest = [(a, b, opts.chunk_size) for a, b in blocks[1:]]
    if workers == 1 or not rest:
        for i, args in enumerate(rest):
            results.append(step_block(p, *args))
            if progress:
                progress(i + 2, len(blocks), results[-1]["stats"]["cells"])
    else:
        saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in saved})
        try:
            ctx = mp.get_context("spawn")
            init = (
                loaded.model_bytes,
                json.loads(loaded.manifest_text),
                loaded.manifest_path.name,
                str(loaded.manifest_path.resolve().parent),
                zb.used,
                kb.used,
            )
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=init) as ex:
                for i, res in enumerate(ex.map(_worker_block, rest, chunksize=max(1, len(rest) // (workers * 32)))):
                    results.append(res)
                    if progress:
                        progress(i + 2, len(blocks), res["stats"]["cells"])
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    checks.append(c3_result(merge_blocks(results)))
    return Outcome(
        checks, zb, kb, cost, covers, time.perf_counter() - t0, deployment["rounding"], deployment["crosscheck"]
    )
