"""A command's work run in a child process whose exit code the parent owns.

Case code runs in the process that checks a certificate, and code can end a process any way it likes:
``os._exit(0)``, a segfault in native code, SIGKILL, the OOM killer. A CI gate reads exit 0 as
"certified", so the parent here runs no case code and answers 0 only when the child sent a complete
verdict record over a pipe of its own (nothing the child prints can forge it) and then exited with the
code the record names. A child that ends any other way is exit 4 with one line saying how it ended.
SIGINT and SIGTERM sent to the parent are forwarded to the child (which stops its workers) and keep their
meaning (130, 143). numpy-free: the parent imports nothing of the work.

Where ``fork`` exists (POSIX) the child is a fork: cheap, so every invocation pays almost nothing. When
the parent's stdout/stderr are the process's own file descriptors 1 and 2 the child simply inherits them
(a terminal stays a terminal for rich's progress bar); otherwise (an in-process test runner such as
click's CliRunner captures them in memory) the child's fds 1 and 2 become pipes the parent relays to its
own ``sys.stdout``/``sys.stderr``. Elsewhere the child is spawned and inherits the standard handles.
"""

from __future__ import annotations

import codecs
import io
import json
import multiprocessing as mp
import os
import selectors
import signal
import sys
import threading
import warnings
from collections.abc import Callable

from formats.errors import ExitCode

Body = Callable[[dict], int]  # runs in the child: fills the record (verdict, claim, ...) and returns the exit code
Complete = Callable[[int, dict], bool]  # is the record a complete verdict for exit 0 / exit 1?

_SIGNALS = {signal.SIGINT: ExitCode.INTERRUPTED, signal.SIGTERM: ExitCode.TERMINATED}


def _own_fd(stream, fd: int) -> bool:
    try:
        return stream.fileno() == fd
    except (AttributeError, OSError, ValueError):
        return False


def _child(body: Body, verdict, relay: tuple[int, int] | None) -> None:
    """The child: run the body, send ``{"exit": code, **record}`` on the verdict pipe, exit with code."""
    code = int(ExitCode.INTERNAL)
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # not the parent's forwarding handlers
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if relay is not None:
            os.dup2(relay[0], 1)  # native writes (and spawned workers) go through the relay too
            os.dup2(relay[1], 2)
            os.close(relay[0])
            os.close(relay[1])
            sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding="utf-8", line_buffering=True)
            sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding="utf-8", line_buffering=True)
        record: dict = {}
        code = int(body(record))
        for stream in (sys.stdout, sys.stderr):  # everything printed arrives before the verdict is acted on
            stream.flush()
        verdict.send_bytes(json.dumps({**record, "exit": code}).encode())
        verdict.close()
    except BaseException:  # noqa: BLE001 - no record: the parent reports the exit as one without a verdict
        code = int(ExitCode.INTERNAL)
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)  # no atexit handler of the parent's (a test runner's) runs in the child


def how_it_ended(exitcode: int | None) -> str:
    """``exit code 0`` or ``killed by SIGKILL``: how a child process ended, in words."""
    if exitcode is None:
        return "an unknown way"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def decide(tool: str, record: dict | None, exitcode: int | None, complete: Complete, signalled: int | None):
    """The parent's exit code and the line it prints ('' for none) from what the child left.

    A record counts only when the child's exit code is the one it names, and for 0 and 1 only when it is
    complete (``complete``): exit 0 needs a whole PASS verdict. Otherwise a signal the parent received
    keeps its code (130, 143); anything else is exit 4."""
    code = record.get("exit") if isinstance(record, dict) else None
    if isinstance(code, int) and code == exitcode and code in {int(c) for c in ExitCode}:
        if code not in (ExitCode.OK, ExitCode.NEGATIVE) or complete(code, record):
            return ExitCode(code), ""
    if signalled is not None:
        words = "interrupted (SIGINT)" if signalled == signal.SIGINT else "terminated (SIGTERM)"
        return _SIGNALS[signalled], f"{tool}: {words}"
    got = "an incomplete verdict" if record is not None else "no verdict"
    return (
        ExitCode.INTERNAL,
        f"{tool}: internal error: the process doing the work ended with {got} ({how_it_ended(exitcode)})",
    )


class _Relay:
    """Copies a child's pipe to one of our text streams, decoding UTF-8 as it comes."""

    def __init__(self, fd: int, stream_name: str) -> None:
        self.fd, self.name = fd, stream_name
        self.decoder = codecs.getincrementaldecoder("utf-8")("replace")

    def pump(self) -> bool:
        """Copy what is there; False at end of file."""
        data = os.read(self.fd, 65536)
        text = self.decoder.decode(data, final=not data)
        if text:
            stream = getattr(sys, self.name)
            stream.write(text)
            stream.flush()
        return bool(data)


def supervise(tool: str, body: Body, complete: Complete, say: Callable[[str], None]) -> int:
    """Run ``body`` in a child process and return the exit code this process should end with.

    ``body(record)`` returns the command's exit code and, for a verdict, fills ``record``; ``complete``
    says whether a record is a whole verdict for exit 0 or 1; ``say`` prints the parent's one line."""
    forking = "fork" in mp.get_all_start_methods()
    ctx = mp.get_context("fork" if forking else "spawn")
    relay = forking and not (_own_fd(sys.stdout, 1) and _own_fd(sys.stderr, 2))
    pipes = [os.pipe(), os.pipe()] if relay else []
    verdict_r, verdict_w = ctx.Pipe(duplex=False)
    signalled: list[int] = []
    state: dict = {}

    def forward(signum, frame):
        if not signalled:
            signalled.append(signum)
        proc = state.get("proc")
        if proc is not None and proc.pid is not None:
            try:
                os.kill(proc.pid, signum)
            except ProcessLookupError:
                pass

    main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, forward) for s in _SIGNALS} if main else {}
    try:
        for stream in (sys.stdout, sys.stderr):  # nothing buffered here is printed twice by the child
            stream.flush()
        proc = ctx.Process(
            target=_child, args=(body, verdict_w, tuple(w for _r, w in pipes) if relay else None), daemon=False
        )
        with warnings.catch_warnings():  # fork with threads: the child touches none of their state
            warnings.simplefilter("ignore", DeprecationWarning)
            proc.start()
        state["proc"] = proc
        verdict_w.close()
        for _r, w in pipes:
            os.close(w)
        record = _wait(proc, verdict_r, [_Relay(r, n) for (r, _w), n in zip(pipes, ("stdout", "stderr"))])
        code, line = decide(tool, record, proc.exitcode, complete, signalled[0] if signalled else None)
        if line:
            say(line)
        return int(code)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for r, _w in pipes:
            os.close(r)
        verdict_r.close()


def _wait(proc, verdict, relays: list[_Relay]) -> dict | None:
    """Relay the child's output until it has ended; its verdict record, or None."""
    record = None
    sel = selectors.DefaultSelector()
    sel.register(proc.sentinel, selectors.EVENT_READ, "exit")
    sel.register(verdict.fileno(), selectors.EVENT_READ, "verdict")
    for r in relays:
        sel.register(r.fd, selectors.EVENT_READ, r)
    ended = False
    try:
        while True:
            events = sel.select(timeout=0 if ended else None)
            if not events and ended:
                break  # the child is gone and nothing is left to read (a stray grandchild may hold a pipe)
            for key, _mask in events:
                if key.data == "exit":
                    sel.unregister(proc.sentinel)
                    proc.join()
                    ended = True
                elif key.data == "verdict":
                    sel.unregister(key.fd)
                    try:
                        record = json.loads(verdict.recv_bytes(1 << 20))
                    except (EOFError, OSError, ValueError):
                        record = None
                elif not key.data.pump():
                    sel.unregister(key.fd)
    finally:
        sel.close()
        for r in relays:
            r.decoder.decode(b"", final=True)
    return record if isinstance(record, dict) else None
