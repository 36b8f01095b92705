"""Where C3's blocks (and a long C2's) are computed: in this process, on a local pool of spawned worker
processes, or on a Dask cluster (``--cluster ADDRESS``).

``map_blocks`` yields ``(block index, result)`` as blocks complete (C3's ``StepResult``, C2's
``InitialResult``). Results add up order-free, so the report does not depend on where or in which
order blocks ran. Every task carries the whole payload (model bytes, manifest, the bounds in use, the
case file's bytes and sha256, the code fingerprint), so any worker can run any block: a worker rebuilds
the problem from those bytes, never from paths resolved where it runs, and refuses to compute with other nsr code (the fingerprint is checked on every worker
before any work, and again in each task). A local worker that dies costs only its blocks: they are
rerun on a fresh pool; Dask reschedules a lost worker's tasks itself, and a cluster that completes
nothing for ``--cluster-timeout`` seconds is an error, never a hang. On Ctrl-C or SIGTERM every local
worker is stopped before the exception goes on (no orphans); workers ignore SIGINT themselves.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from certifier.checks import run_task
from certifier.machine import require_ieee
from certifier.problem import Problem, build_problem
from certifier.results import InitialResult, StepResult
from certifier.run.checkpoint import code_fingerprint

RETRIES = 2  # fresh pools after a worker died, before giving up
IN_FLIGHT = 4  # blocks queued per worker at a time (bounded memory for any number of blocks)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class ClusterError(RuntimeError):
    """The cluster cannot give a trustworthy result (other code on a worker, no progress, unreachable)."""


class WorkerSetupError(ClusterError):
    """A worker could not build the problem (other nsr code, its arithmetic, a case it could not load):
    raised by its blocks with the reason, whichever pool or cluster it runs in."""


@dataclass(frozen=True)
class Payload:
    """What a worker needs to rebuild the problem: the parent's bytes, never paths resolved elsewhere."""

    model_bytes: bytes
    manifest_obj: dict
    manifest_name: str
    case_bytes: bytes
    case_sha256: str
    case_name: str  # the case file's name, for a path reference
    Lz: float
    LK: float
    fingerprint: str
    refine: bool = True
    bounds: str = "closed-loop"

    @property
    def key(self) -> str:
        h = hashlib.sha256(self.model_bytes)
        h.update(json.dumps(self.manifest_obj, sort_keys=True).encode())
        h.update(f"{self.case_sha256} {self.Lz!r} {self.LK!r} {self.fingerprint} {self.refine} {self.bounds}".encode())
        return h.hexdigest()


_CACHE: dict[str, Problem] = {}
_OWN: list[str] = []  # this process's code fingerprint, computed once


def own_fingerprint() -> str:
    if not _OWN:
        _OWN.append(code_fingerprint())
    return _OWN[0]


def _shipped_case(payload: Payload) -> Path:
    """The case file's bytes written where this worker can import them (once per hash, atomically)."""
    folder = Path(tempfile.gettempdir()) / "nsr-cases" / payload.case_sha256
    path = folder / payload.case_name
    if not (path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == payload.case_sha256):
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{payload.case_name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
        tmp.write_bytes(payload.case_bytes)
        os.replace(tmp, path)  # atomic: two workers writing at once both leave a whole file
    return path


def problem_for(payload: Payload) -> Problem:
    """The problem a payload describes, built once per worker (checked against this worker's code and
    arithmetic); anything that stops it is a ``WorkerSetupError`` with the reason."""
    try:
        return _problem_for(payload)
    except WorkerSetupError:
        raise
    except Exception as exc:  # noqa: BLE001 - one type for every worker that cannot start computing
        raise WorkerSetupError(f"worker {socket.gethostname()} pid {os.getpid()}: {exc}") from exc


def _problem_for(payload: Payload) -> Problem:
    if own_fingerprint() != payload.fingerprint:
        raise WorkerSetupError(f"this worker ({socket.gethostname()}) runs other nsr code than the client")
    if payload.key in _CACHE:
        return _CACHE[payload.key]
    import cases
    from formats.manifest import parse_manifest
    from formats.model import parse_model

    m = parse_manifest(payload.manifest_obj, payload.manifest_name)
    z, k, _dims, _meta = parse_model(payload.model_bytes)
    ref = m.case
    target, _, attr = ref.rpartition(":")
    if target.endswith(".py"):  # a user's file: load the shipped bytes, not a path resolved here
        ref = f"{_shipped_case(payload)}:{attr}"
    pair = cases.load(ref, m.constants or None, expect_sha256=payload.case_sha256)
    _CACHE.clear()  # one problem at a time per worker
    problem = build_problem(m, pair, z, k, payload.Lz, payload.LK, payload.refine, payload.bounds)
    require_ieee("the case loaded")  # its BLAS threads too (problem_for names the worker)
    _CACHE[payload.key] = problem  # only once tested: a worker that failed the test fails every block
    return problem


def _run_block(payload: Payload, args: tuple) -> StepResult | InitialResult:
    """A C3 block ``(start, stop, chunk)``, with a fourth item the failing rows to collect (the trainer's
    rounds), or a C2 block ``("initial", start, stop, chunk)`` (``certifier.checks.run_task``)."""
    return run_task(problem_for(payload), args)


_POOL: dict = {}


def _worker_init(payload: Payload) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    tune_malloc()
    from cases.registry import strict_imports

    strict_imports()  # this process only checks: no unhashed module is imported, whatever imports it
    _POOL["payload"] = payload
    try:
        problem_for(payload)
    except WorkerSetupError:  # an initializer's error only breaks the pool ("terminated abruptly"): the
        pass  # first block builds the problem again, and its error reaches the parent with its message


def _worker_block(args: tuple) -> StepResult | InitialResult:
    return _run_block(_POOL["payload"], args)


def in_process(p: Problem, tasks: dict[int, tuple]) -> Iterator[tuple[int, StepResult | InitialResult]]:
    for i, args in tasks.items():
        yield i, run_task(p, args)


def _stop(ex: ProcessPoolExecutor) -> None:
    """Terminate every worker now (shutdown alone would wait for the running blocks)."""
    for proc in list((getattr(ex, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()
    ex.shutdown(wait=True, cancel_futures=True)


def local_pool(
    payload: Payload, tasks: dict[int, tuple[int, ...]], workers: int, deadline: float | None = None
) -> Iterator[tuple[int, StepResult]]:
    """Each task's result as it completes, on ``workers`` spawned processes. With a ``deadline``
    (``time.perf_counter()`` seconds) the workers are stopped there and the iteration ends early: the
    caller sees fewer results than tasks (nsr-train's budget; nsr-certify never passes one)."""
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
                    timeout = (
                        None if deadline is None or deadline == math.inf else max(0.0, deadline - time.perf_counter())
                    )
                    done, _ = wait(running, timeout=timeout, return_when=FIRST_COMPLETED)
                    if not done:  # the deadline passed with blocks still running
                        _stop(ex)
                        return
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


# ------------------------------------------------------------------------------------------- Dask


def _fingerprint() -> str:
    return own_fingerprint()


def tune_malloc() -> bool:
    """Keep glibc from returning and re-faulting the blocks' large temporaries: the mmap threshold at
    its 64-bit maximum (32 MiB; arrays below it come from the heap, reused) and the trim threshold at
    128 MiB. Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which page-faults about 200 times
    more. Called at the start of every command and worker; results do not depend on it, only page
    faults and time (``benchmarks/page_faults.py``; NSR_MALLOC_TUNING=off leaves glibc as it is). A no-op
    where there is no glibc."""
    import ctypes

    if os.environ.get("NSR_MALLOC_TUNING") == "off":  # the benchmark's baseline
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024)) & bool(
            libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024 * 1024)
        )
    except (OSError, AttributeError):  # no glibc, or a libc without mallopt
        return False


def connect(address: str, timeout: float):
    """A Dask client for ``tcp://``/``tls://`` addresses or a scheduler file."""
    try:
        from distributed import Client
    except ImportError:
        raise ImportError("--cluster needs the dask extra: pip install -e '.[dask]' in a clone of nsr") from None
    try:
        if "://" in address:
            return Client(address, timeout=timeout, set_as_default=False)
        return Client(scheduler_file=address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}") from None


def cluster_info(client, fingerprint: str) -> dict:
    """Every worker's code checked before any work: a mismatch is an error, never a result."""
    prints = client.run(_fingerprint)
    other = sorted(addr for addr, fp in prints.items() if fp != fingerprint)
    if other:
        raise ClusterError(
            f"{len(other)} worker(s) run other nsr code than this client (first: {other[0]}); install the same "
            "nsr commit, numpy and Python on every node"
        )
    client.run(tune_malloc)
    return {"workers": len(prints)}


@dataclass(frozen=True)
class Cluster:
    """A Dask client whose workers all run this client's code (checked once, before any work), shared by
    C2 and C3 (``--cluster``)."""

    client: object
    address: str
    workers: int

    def close(self) -> None:
        self.client.close()


def open_cluster(address: str, timeout: float, fingerprint: str) -> Cluster:
    """Connected to ``address`` and every worker's code checked against ``fingerprint`` (``cluster_info``)."""
    client = connect(address, timeout)
    try:
        info = cluster_info(client, fingerprint)
    except BaseException:
        client.close()
        raise
    return Cluster(client, address, info["workers"])


def dask_cluster(
    client, payload: Payload, tasks: dict[int, tuple[int, int, int]], timeout: float
) -> Iterator[tuple[int, StepResult]]:
    """Blocks as tasks carrying the payload, a bounded number in flight; polled, so that a cluster that
    finishes nothing for ``timeout`` seconds is an error instead of a hang."""
    queue = iter(list(tasks.items()))
    running: dict = {}
    in_flight = max(4, 4 * len(client.scheduler_info().get("workers", {})))
    last = time.monotonic()
    try:
        while True:
            for i, args in queue:
                running[client.submit(_run_block, payload, args, pure=False)] = i
                if len(running) >= in_flight:
                    break
            if not running:
                return
            done = [fut for fut in running if fut.done()]
            if not done:
                if time.monotonic() - last > timeout:
                    raise ClusterError(
                        f"no block finished for {timeout:g} s (--cluster-timeout): the cluster has no live workers or is stuck"
                    )
                time.sleep(0.01)
                continue
            last = time.monotonic()
            for fut in done:
                i = running.pop(fut)
                try:
                    res = fut.result()
                except (CancelledError, OSError) as exc:  # the scheduler or the connection lost: not a result
                    raise ClusterError(f"the cluster lost block {i}: {type(exc).__name__}: {exc}") from None
                yield i, res
    finally:
        for fut in running:
            fut.cancel()


# ------------------------------------------------------------------------------------------- choice


def map_blocks(
    p: Problem,
    payload: Payload,
    tasks: dict[int, tuple[int, int, int]],
    workers: int,
    client=None,
    cluster_timeout: float = 600.0,
) -> Iterator[tuple[int, StepResult]]:
    """Each task's result, as it completes: on the cluster when a client is given, else in process for
    one worker, else on a local spawn pool."""
    if client is not None:
        return dask_cluster(client, payload, tasks, cluster_timeout)
    if workers <= 1 or len(tasks) <= 1:
        return in_process(p, tasks)
    return local_pool(payload, tasks, workers)
