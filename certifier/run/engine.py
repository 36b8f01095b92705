"""Running the checks in fail-fast order: the input checks (C0, C1), the deployment analysis, the
estimate, then the grid checks (C2, C3 streamed in blocks over ``certifier.run.backends``).

The verdict, every count and every margin are identical for any chunk size, worker count, and for a run
resumed from a checkpoint: blocks are fixed slices of the cover's enumeration, each row's arithmetic
does not depend on its batch (formats.network evaluates in fixed-size blocks), and block results add up
with order-free operations (``certifier.results``).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import operator
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from certifier.bounds.lipschitz import Bounds
from certifier.checks import (
    CheckResult,
    c3_block,
    c3_result,
    check_c0,
    check_c1,
    check_c2,
    initial_block,
    initial_blocks,
    initial_result,
)
from certifier.cover.grids import t_cover
from certifier.load import Loaded, with_spec
from certifier.machine import require_ieee
from certifier.problem import Problem, block_cells, plan
from certifier.results import InitialResult, StepResult, total
from certifier.run.backends import Cluster, Payload, in_process, map_blocks, open_cluster, own_fingerprint
from certifier.run.checkpoint import Checkpoint
from certifier.run.crosscheck import crosscheck
from formats.errors import Terminated

DEFAULT_MAX_PAIRS = 300_000_000
DEFAULT_CHUNK_SIZE = 16384
MAX_MATERIALISED = 20_000_000  # input-cell centres or witnesses held in memory at most
TITLES = {
    "C1": "inputs: hashes, dimensions, boxes, clamp, declared constants",
    "C2": "initial: every source initial cell has a related witness",
    "C3": "step: every related pair and every source input keeps the relation",
}


@dataclass
class Options:
    """How to run (never what is checked). The CLI's defaults are these."""

    workers: int = 0  # 0: all cores, or one when the estimate says a pool would not pay (N: exactly N)
    chunk_size: int = DEFAULT_CHUNK_SIZE
    max_pairs: int = DEFAULT_MAX_PAIRS
    force: bool = False
    fail_fast: bool = True
    audit_samples: int = 4000
    parallel_min_seconds: float = 3.0  # below this estimated serial time, run in-process
    checkpoint: str | None = None  # a file of finished C3 blocks, to resume an interrupted run
    cluster: str | None = None  # a Dask scheduler (tcp://HOST:8786, tls://..., or a scheduler file)
    cluster_timeout: float = 600.0  # seconds without any finished block before giving up
    bounds: str = "closed-loop"  # with refinement: "interval" (IBP), "linear" (then the linear relaxation),
    # "closed-loop" (then the closed loop in affine arithmetic, where the case supports it)
    refine: bool = True  # adaptive cells from the manifest's root grid (False: its uniform grid, as in v1.1)


class TooExpensive(Exception):
    """The (cell, input) pair count is above --max-pairs."""


@dataclass
class Outcome:
    checks: list[CheckResult]
    zb: Bounds
    kb: Bounds
    cost: dict = field(default_factory=dict)
    covers: dict = field(default_factory=dict)
    elapsed: float = 0.0
    rounding: dict | None = None  # the networks' float32 / float64 bounds (None: not reached)
    crosscheck: dict | None = None
    backend: dict = field(default_factory=dict)  # where C3 ran (report meta only)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def stopped(self, t0: float) -> Outcome:
        """The checks not reached are 'not run'."""
        for name in list(TITLES)[len(self.checks) - 1 :]:
            self.checks.append(CheckResult(name, TITLES[name], None, ["not run: an earlier check failed"]))
        self.elapsed = time.perf_counter() - t0
        return self


def cost_of(loaded: Loaded, refine: bool = True) -> dict:
    """Cover sizes from the grids alone (nothing is enumerated), in Python ints."""
    m, g = loaded.manifest, loaded.grids
    tcover = t_cover(
        with_spec(loaded.pair.target, m.target), with_spec(loaded.pair.source, m.source), m.grid, m.epsilon, refine
    )
    return {
        "t_cover_candidates": tcover.candidates,
        "input_cells": g.inputs.size,
        "pairs_upper_bound": tcover.candidates * g.inputs.size,
        "initial_cells": g.initial.size,
        "witnesses": g.witness_count,
        "initial_pairs": g.initial.size * g.witness_count,
    }


def refuse_if_too_expensive(cost: dict, opts: Options) -> None:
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


CALIBRATION_BLOCKS = 8  # C3 blocks timed in this process before choosing the workers, at most


def calibration_blocks(count: int, sample: int = CALIBRATION_BLOCKS) -> list[int]:
    """The blocks timed first, in order: block 0, then blocks spread evenly over the rest (the last
    included). A cover whose work sits in a few blocks (relation coordinates: the blocks through R's slab)
    is seen by the spread where the first block alone, at the cover's corner, takes no time."""
    if count <= 0:
        return []
    k = min(sample, count)
    return sorted({0, *(round(i * (count - 1) / max(k - 1, 1)) for i in range(1, k))})


def estimate(
    p: Problem,
    cost: dict,
    blocks: list,
    opts: Options,
    first_seconds: float,
    remaining: int | None = None,
    c2: C2Start | None = None,
) -> tuple[int, float, float]:
    """(workers, estimated seconds, of which C2) from the mean time of the timed C3 blocks
    (``first_seconds``) for the ``remaining`` blocks (all but one when not given), and C2 at its first
    block's rate (``c2``), or where it has no blocks, from z on one chunk of C2 rows."""
    if c2 is not None and c2.first is not None:
        c2_est = c2.estimate(opts)
    else:
        rows = min(cost["initial_pairs"], opts.chunk_size)
        tz = time.perf_counter()
        if rows:
            w = p.witnesses[np.arange(rows) % len(p.witnesses)]
            p.zval(w, np.repeat(p.s0grid.centres(np.zeros((1, p.s0grid.counts.size), dtype=np.int64)), rows, 0))
        c2_est = (time.perf_counter() - tz) * cost["initial_pairs"] / max(rows, 1)
    rest = len(blocks) - 1 if remaining is None else remaining
    workers = opts.workers or os.cpu_count() or 1
    workers = max(1, min(workers, rest)) if rest > 0 else 1
    if not opts.workers and first_seconds * rest < opts.parallel_min_seconds:
        workers = 1  # by default, no pool where starting it would cost more than it saves
    return workers, first_seconds * rest / workers + c2_est, c2_est


class Rate:
    """The remaining time from the rate measured on the blocks finished in this run: the estimate before
    the run times one block (often 2-5x low on a busy machine), this one follows the run. It is measured
    from the first block finished here, not from the start: that block's time holds the pool's start-up
    (spawning and loading every worker, seconds), which made a short run's correction 5x high."""

    CORRECT_SHARE = 0.05  # correct the estimate once this share of the blocks (and CORRECT_SECONDS) is done
    CORRECT_SECONDS = 2.0

    def __init__(self, done: int, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock, self.done0 = clock, done
        self.origin: tuple[float, int] | None = None  # (time, blocks done) at the first block finished here
        self.corrected = False

    def _since_origin(self, done: int) -> tuple[int, float] | None:
        """(blocks, seconds) since the first block finished here, which becomes the origin on first sight."""
        if done <= self.done0:
            return None
        if self.origin is None:
            self.origin = (self.clock(), done)
            return None
        return done - self.origin[1], self.clock() - self.origin[0]

    def remaining(self, done: int, total: int) -> float | None:
        """Seconds left for ``total - done`` blocks at the measured rate (None: nothing measured yet)."""
        got = self._since_origin(done)
        if got is None or got[0] <= 0:
            return None
        return self._left(*got, done, total)

    @staticmethod
    def _left(n: int, elapsed: float, done: int, total: int) -> float:
        return elapsed / n * max(total - done, 0)

    def correction(self, done: int, total: int, estimated: float | None) -> str | None:
        """Once, after the first blocks: the estimate corrected from the measured rate, as a line."""
        if self.corrected or done >= total:
            return None
        got = self._since_origin(done)
        if got is None:
            return None
        n, elapsed = got
        if n < max(1, math.ceil(self.CORRECT_SHARE * (total - self.done0))) or elapsed < self.CORRECT_SECONDS:
            return None
        self.corrected = True
        before = "" if estimated is None else f" (the estimate before the run: {estimated:.0f} s in all)"
        return (
            f"estimated time corrected from the measured rate ({n:,} blocks in {elapsed:.1f} s): "
            f"about {self._left(n, elapsed, done, total):.0f} s left for C3{before}"
        )


def checkpoint_for(loaded: Loaded, opts: Options, blocks: int) -> Checkpoint | None:
    if not opts.checkpoint:
        return None
    key = {
        "model_sha256": loaded.model_sha256,
        "manifest_sha256": loaded.manifest_sha256,
        "case_sha256": loaded.case_sha256,
        "code": own_fingerprint(),
        "chunk_size": opts.chunk_size,
        "blocks": blocks,
        "refine": opts.refine,
        "bounds": opts.bounds,
    }
    return Checkpoint(opts.checkpoint, key)


def grid_step(
    loaded: Loaded,
    p: Problem,
    blocks: list,
    workers: int,
    opts: Options,
    done: dict[int, StepResult],
    ckpt: Checkpoint | None,
    progress: Callable[[int, int, int], None] | None,
    backend: dict,
    say: Callable[[str], None] = lambda s: None,
    estimated: float | None = None,
    cluster: Cluster | None = None,
) -> StepResult:
    """C3 over every block not in ``done`` (which receives them); each finished block is recorded in the checkpoint;
    ``backend`` receives where the blocks ran (for the report's meta). Where the estimate chose this
    process by default on a machine with more cores, and C3 runs past ``parallel_min_seconds`` with
    blocks left, the rest go to a pool of every core (the timed blocks missed where the work sits:
    relation coordinates put it in the few blocks through R). Results add up order-free: the report
    is the same wherever each block ran."""
    tasks = {i: (a, b, opts.chunk_size) for i, (a, b) in enumerate(blocks) if i not in done}
    payload = payload_of(loaded, p)
    client = cluster.client if cluster is not None and tasks else None
    if client is not None:
        backend.update(backend="dask", address=cluster.address, workers=cluster.workers)
    else:
        backend.update(backend="local" if workers > 1 else "in-process", workers=workers)
    backend["code_fingerprint"] = payload.fingerprint
    results = done  # finished blocks go in here: the caller says how many are saved if the run is stopped
    rate = Rate(len(results))
    if progress:
        progress(len(results), len(blocks), sum(r.cells for r in results.values()))
    cores = os.cpu_count() or 1
    spill = client is None and workers == 1 and not opts.workers and cores > 1 and len(tasks) > 2
    until = time.perf_counter() + opts.parallel_min_seconds
    while tasks:
        with contextlib.closing(map_blocks(p, payload, tasks, workers, client, opts.cluster_timeout)) as stream:
            for i, res in stream:
                if ckpt:
                    ckpt.record(i, res)
                results[i] = res  # after the record (the count said on a stop is of saved blocks)
                line = rate.correction(len(results), len(blocks), estimated)
                if line:
                    say(line)
                if progress:
                    progress(len(results), len(blocks), res.cells)
                if spill and time.perf_counter() > until and len(results) < len(blocks) - 1:
                    break
        tasks = {i: t for i, t in tasks.items() if i not in results}
        if tasks:  # spilled: the in-process run took longer than the estimate
            spill, workers = False, min(cores, len(tasks))
            backend.update(backend="local", workers=workers)
            say(f"C3 takes longer than estimated: the {len(tasks):,} blocks left run on {workers} workers")
    return total(results[i] for i in range(len(blocks)))


C2_BLOCKS_PER_WORKER = 8  # C2 on a pool: this many blocks per worker (a balance of their uneven halvings)


@dataclass
class C2Start:
    """C2's blocks of root initial cells and the first one, run and timed before the time estimate (its
    rate is C2's estimate); ``first`` is None where C2 has at most one root cell (it then runs whole)."""

    blocks: list[tuple[int, int]]
    first: InitialResult | None
    seconds: float
    cores: int  # where the blocks after the first may run: the cluster's workers, or the pool's

    def rest_on_workers(self, opts: Options) -> int:
        """How many workers the blocks after the first get (1: this process): a pool only where they would
        take ``parallel_min_seconds`` or more at the first block's rate."""
        rest = len(self.blocks) - 1
        if self.first is None or self.cores < 2 or rest < 2 or self.seconds * rest < opts.parallel_min_seconds:
            return 1
        return min(self.cores, rest)

    def estimate(self, opts: Options) -> float:
        """C2's seconds in all at the first block's rate."""
        rest = max(len(self.blocks) - 1, 0)
        return self.seconds + self.seconds * rest / self.rest_on_workers(opts)


def start_c2(p: Problem, opts: Options, cluster: Cluster | None = None) -> C2Start:
    """C2's first block, timed (``C2Start``): C2_BLOCKS_PER_WORKER blocks per worker that may get them."""
    cores = max(1, cluster.workers if cluster is not None else opts.workers or os.cpu_count() or 1)
    blocks = initial_blocks(p, cores * C2_BLOCKS_PER_WORKER)
    if len(blocks) <= 1:
        return C2Start(blocks, None, 0.0, cores)
    t0 = time.perf_counter()
    first = initial_block(p, *blocks[0], opts.chunk_size)
    return C2Start(blocks, first, time.perf_counter() - t0, cores)


def initial_step(
    loaded: Loaded,
    p: Problem,
    opts: Options,
    start: C2Start,
    backend: dict,
    say: Callable[[str], None] = lambda s: None,
    cluster: Cluster | None = None,
) -> CheckResult:
    """C2 in blocks of root initial cells (``start``: the first one, run here and timed, ``start_c2``); the
    rest here too unless they would take ``parallel_min_seconds`` or more at that rate, then on the
    cluster's workers (``--cluster``) or a local pool of ``--workers`` (every core by default). The
    results add up order-free (``InitialResult``), so the report is the same wherever each block ran."""
    if start.first is None:
        return check_c2(p, opts.chunk_size)
    parts = {0: start.first}
    rest = {i: ("initial", a, b, opts.chunk_size) for i, (a, b) in enumerate(start.blocks) if i}
    workers = start.rest_on_workers(opts)
    if workers < 2:
        parts.update(in_process(p, rest))
    else:
        backend["c2_workers"] = workers
        if cluster is not None:
            backend["c2_backend"] = "dask"
        where = "the cluster's " if cluster is not None else ""
        say(
            f"C2: the {len(rest):,} blocks after the first run on {where}{workers} workers (about "
            f"{start.seconds * len(rest) / workers:.0f} s at the first block's rate)"
        )
        client = None if cluster is None else cluster.client
        parts.update(map_blocks(p, payload_of(loaded, p), rest, workers, client, opts.cluster_timeout))
    return initial_result(p, functools.reduce(operator.add, (parts[i] for i in range(len(start.blocks)))))


def resumable(exc: BaseException, ckpt: Checkpoint | None, saved: int, count: int) -> BaseException:
    """An interruption, saying how to resume where a checkpoint holds the finished blocks."""
    if ckpt is None:
        return exc
    return type(exc)(f"{saved} of {count} blocks are saved in {ckpt.path}; rerun the same command to resume")


def payload_of(loaded: Loaded, p: Problem) -> Payload:
    """Everything a worker anywhere needs, as bytes: the case file checked against its pinned sha256."""
    from pathlib import Path

    from formats.errors import FormatError

    case = Path(loaded.case_file)
    data = case.read_bytes()
    if hashlib.sha256(data).hexdigest() != loaded.manifest.source_sha256:
        raise FormatError(case.name, None, "changed since it was loaded (its sha256 is no longer the manifest's)")
    return Payload(
        loaded.model_bytes,
        json.loads(loaded.manifest_text),
        loaded.manifest_path.name,
        data,
        loaded.manifest.source_sha256,
        case.name,
        p.Lz,
        p.LK,
        own_fingerprint(),
        p.refine is not None,
        "closed-loop" if p.refine is None else p.refine.bounds,
    )


def fail_c1_on_form_miss(c1: CheckResult, merged: StepResult) -> None:
    """The closed loop's audit found the case's own f, f_hat or h - h_hat outside its affine forms at a
    point of a leaf: the case computes another function under forms than under numpy, so it is not one
    system and C1 fails, naming the function and the point (those rows got no closed-loop bound)."""
    tree = merged.tree
    if tree is None or tree.form_miss is None:
        return
    miss = tree.form_miss
    how = "is not finite" if not math.isfinite(miss.excess) else f"lies {miss.excess!r} outside"
    c1.passed = False
    c1.reasons.append(
        f"the case's {miss.function} evaluated with numpy at (x, x_hat, u_hat) = {list(miss.point)!r} {how} "
        f"the enclosure that the same code computes on affine forms there ({tree.mismatch:,} leaf row(s) in "
        "all): the case's code is not one function under numpy and under forms"
    )
    c1.details["closed_loop_audit"] = {"rows": tree.mismatch, "worst": miss.to_json()}


def run(
    loaded: Loaded,
    opts: Options,
    say: Callable[[str], None] = lambda s: None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Outcome:
    """Run the checks; ``say`` receives diagnostics, ``progress(done_blocks, total, cells)``."""
    t0 = time.perf_counter()
    require_ieee("at the start of the run")  # the case's code has run already (it was loaded)
    c0, zb, kb = check_c0(loaded, opts.refine)
    out = Outcome([c0], zb, kb)
    if not c0.passed and opts.fail_fast:
        return out.stopped(t0)
    c1 = check_c1(loaded, opts.audit_samples)
    require_ieee("after C1")
    out.checks.append(c1)
    if not c1.passed:  # nothing below is meaningful with wrong inputs
        return out.stopped(t0)

    cost = cost_of(loaded, opts.refine)
    say(
        f"cost: {cost['t_cover_candidates']:,} candidate cells x {cost['input_cells']:,} input cells = "
        f"at most {cost['pairs_upper_bound']:,} (cell, input) pairs; {cost['initial_cells']:,} initial cells x "
        f"{cost['witnesses']:,} witnesses"
    )
    refuse_if_too_expensive(cost, opts)
    p = plan(loaded, zb, kb, opts.refine, opts.bounds)  # FormatError when a network can leave the float32 range
    out.rounding = p.rounding.to_json()
    say(
        f"rounding: deployed float32 K within {p.k_error:.3g} of nsr's float64 K (added to kappa); "
        f"z's float64 evaluation within {p.z_error:.3g}"
    )
    if p.refine is not None:
        depth = p.refine.max_depth
        cost["refine_max_depth"] = depth
        cost["worst_case_leaves"] = cost["pairs_upper_bound"] * 2**depth
        say(
            f"adaptive cells: at most {cost['pairs_upper_bound']:,} root (cell, input) pairs, each split at most "
            f"{depth} times: {cost['worst_case_leaves']:,} leaves in the worst case at the minimum size"
        )
    if p.c2_levels:
        k = int(p.s0grid.split_dims().sum())
        cost["initial_max_halvings"] = p.c2_levels
        cost["initial_worst_case_pairs"] = cost["initial_pairs"] * sum(2 ** (k * lv) for lv in range(p.c2_levels + 1))
        say(
            f"adaptive initial cells: {cost['initial_pairs']:,} root (initial cell, witness) pairs, each cell halved "
            f"at most {p.c2_levels} times: {cost['initial_worst_case_pairs']:,} pairs in the worst case"
        )
    # before onnxruntime's first session in this process, which clears FTZ/DAZ in the thread creating it
    require_ieee("before the onnxruntime cross-check")
    out.crosscheck = crosscheck(p, loaded.model_bytes, loaded.model_path.name).to_json()
    out.cost = cost
    out.covers = {
        "t_cover": p.tcover.to_json(),
        "input_cover": {**p.ugrid.to_json(), "cells": len(p.ucentres)},
        "initial_cover": {**p.s0grid.to_json(), "cells": p.s0grid.size},
        "witnesses": len(p.witnesses),
    }

    blocks = p.tcover.blocks(block_cells(p, opts.chunk_size))
    ckpt = checkpoint_for(loaded, opts, len(blocks))
    done = ckpt.open() if ckpt else {}
    cluster: Cluster | None = None
    if ckpt:
        out.backend.update(checkpoint=str(ckpt.path), resumed_blocks=len(done), rejected_lines=ckpt.rejected)
        if ckpt.rejected:
            say(f"checkpoint: {ckpt.rejected} line(s) of {ckpt.path} did not verify; their blocks are computed again")
    try:
        if 0 not in done:  # calibrate on a spread of blocks (they count: nothing is computed twice)
            spent: list[float] = []
            for i in calibration_blocks(len(blocks)):
                tc = time.perf_counter()
                res = c3_block(p, *blocks[i], opts.chunk_size)
                if ckpt:
                    ckpt.record(i, res)
                done[i] = res  # after the record: a stop in between must not count a block not saved
                spent.append(time.perf_counter() - tc)
                if sum(spent) >= opts.parallel_min_seconds:  # a pool pays already: time no more here
                    break
            first_seconds = max(sum(spent) / len(spent), 1e-6)
        else:
            first_seconds = 0.0
            say(f"resuming from {ckpt.path}: {len(done):,} of {len(blocks):,} blocks already done")
        if opts.cluster:  # one client for C2 and C3, every worker's code checked before any work
            cluster = open_cluster(opts.cluster, opts.cluster_timeout, payload_of(loaded, p).fingerprint)
        c2_start = start_c2(p, opts, cluster)  # C2's first block: its rate is C2's estimate
        workers, est, c2_est = estimate(p, cost, blocks, opts, first_seconds, len(blocks) - len(done), c2_start)
        cost["estimated_seconds"] = round(est, 1)
        say(f"estimated time: {est:.0f} s (C2 about {c2_est:.0f} s; C3 on {workers} worker(s), {len(blocks):,} blocks)")
        c2 = initial_step(loaded, p, opts, c2_start, out.backend, say, cluster)
        require_ieee("after C2")
        out.checks.append(c2)
        if not c2.passed and opts.fail_fast:
            return out.stopped(t0)
        merged = grid_step(loaded, p, blocks, workers, opts, done, ckpt, progress, out.backend, say, est, cluster)
    except (KeyboardInterrupt, Terminated) as exc:  # in C3's calibration, in C2 or in C3: blocks may be saved
        raise resumable(exc, ckpt, len(done), len(blocks)) from None
    finally:
        if ckpt:
            ckpt.close()
        if cluster is not None:
            cluster.close()
    require_ieee("after C3")
    out.checks.append(c3_result(merged, p.refine))
    fail_c1_on_form_miss(c1, merged)
    if merged.tree is not None:  # memory held at once: depends on the chunk size, so meta only
        out.backend["peak_leaves"] = merged.tree.peak_leaves
    out.elapsed = time.perf_counter() - t0
    return out
