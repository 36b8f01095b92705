"""Where C3's blocks are computed: in this process, or on a local pool of spawned worker processes.

``map_blocks`` yields ``(block index, StepResult)`` as blocks complete. Results add up order-free, so
the report does not depend on the order. The pool rebuilds the problem from the same bytes the parent
read (model, manifest, the case file checked against its sha256). A worker that dies (killed, out of
memory) costs only its blocks: they are rerun on a fresh pool. On Ctrl-C or SIGTERM every worker is
stopped before the exception goes on (no orphans); workers ignore SIGINT themselves, so only the parent
decides.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from certifier.checks import Problem, step_block
from certifier.results import StepResult

RETRIES = 2  # fresh pools after a worker died, before giving up
IN_FLIGHT = 4  # blocks queued per worker at a time (bounded memory for any number of blocks)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class Payload:
    """What a worker needs to rebuild the problem: the parent's bytes, never paths resolved elsewhere."""

    model_bytes: bytes
    manifest_obj: dict
    manifest_name: str
    manifest_folder: str
    Lz: float
    LK: float


_WORKER: dict = {}


def _worker_init(payload: Payload) -> None:
    import cases
    from certifier.engine import build_problem
    from formats.manifest import parse_manifest
    from formats.model import parse_model

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    m = parse_manifest(payload.manifest_obj, payload.manifest_name)
    z, k, _dims, _meta = parse_model(payload.model_bytes)
    pair = cases.load(m.case, m.constants or None, expect_sha256=m.source_sha256, base=Path(payload.manifest_folder))
    _WORKER["p"] = build_problem(m, pair, z, k, payload.Lz, payload.LK)


def _worker_block(args: tuple[int, int, int]) -> StepResult:
    start, stop, chunk = args
    return step_block(_WORKER["p"], start, stop, chunk)


def in_process(p: Problem, tasks: dict[int, tuple[int, int, int]]) -> Iterator[tuple[int, StepResult]]:
    for i, (start, stop, chunk) in tasks.items():
        yield i, step_block(p, start, stop, chunk)


def _stop(ex: ProcessPoolExecutor) -> None:
    """Terminate every worker now (shutdown alone would wait for the running blocks)."""
    for proc in list((getattr(ex, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()
    ex.shutdown(wait=True, cancel_futures=True)


def local_pool(
    payload: Payload, tasks: dict[int, tuple[int, int, int]], workers: int
) -> Iterator[tuple[int, StepResult]]:
    pending = dict(tasks)
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update({k: "1" for k in THREAD_VARS})  # one BLAS thread per worker: no oversubscription
    try:
        for attempt in range(RETRIES + 1):
            ex = ProcessPoolExecutor(
                workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(payload,)
            )
            try:
                queue = iter(list(pending.items()))
                running: dict = {}
                while True:
                    for i, args in queue:  # keep a bounded number of blocks queued
                        running[ex.submit(_worker_block, args)] = i
                        if len(running) >= workers * IN_FLIGHT:
                            break
                    if not running:
                        break
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        i = running.pop(fut)
                        res = fut.result()  # BrokenProcessPool when a worker died
                        del pending[i]
                        yield i, res
                ex.shutdown(wait=True)
                return
            except BrokenProcessPool:
                _stop(ex)
                if attempt == RETRIES:
                    raise
            except BaseException:
                _stop(ex)
                raise
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def map_blocks(
    p: Problem, payload: Payload, tasks: dict[int, tuple[int, int, int]], workers: int
) -> Iterator[tuple[int, StepResult]]:
    """Each task's result, as it completes: in process for one worker, else on a local spawn pool."""
    if workers <= 1 or len(tasks) <= 1:
        return in_process(p, tasks)
    return local_pool(payload, tasks, workers)
