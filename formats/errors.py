"""Errors about input files: always name the file and the field, in one line."""

from __future__ import annotations

import re
from enum import IntEnum

# Every C0 and C1 control character (tab and newline included) and the Unicode line and paragraph
# separators (str.splitlines and some log viewers break lines there).
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def printable(text: str) -> str:
    """Control characters (ANSI escapes, tabs and newlines among them) shown as \\xNN (\\uNNNN above 0xff):
    a hostile manifest, model or case file must not move the cursor, rewrite what a person reads at a
    terminal, or start a line of its own ("verdict: PASS") in what a CI log shows. The result is one line."""
    return _CONTROL.sub(
        lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256 else f"\\u{ord(m.group()):04x}", text
    )


def make_console():
    """The one stderr console of a command (rich), printing untrusted text with control characters shown.

    Every message a command prints is one ``print`` of one line (rich objects, a progress bar or a
    traceback with --debug, pass through untouched), so each string is shown with ``printable``: a
    newline inside a message is always untrusted text (a node name, a case reference, an exception's
    message) and is shown as \\x0a, never obeyed."""
    from rich.console import Console

    class SafeConsole(Console):
        def print(self, *objects, **kwargs) -> None:
            super().print(*(printable(o) if isinstance(o, str) else o for o in objects), **kwargs)

    return SafeConsole(stderr=True, highlight=False, soft_wrap=True)


class FormatError(ValueError):
    """A file that nsr cannot read or does not understand.

    ``str(err)`` is the one-line message the CLIs print, e.g.
    ``manifest.json: grid.state_step must be > 0, got -0.1``.
    """

    def __init__(self, file: str, field: str | None, message: str) -> None:
        self.file = file
        self.field = field
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.field} " if self.field else ""
        return f"{self.file}: {where}{self.message}"


class ExitCode(IntEnum):
    """The exit codes of every nsr command (one place; docs and README list them)."""

    OK = 0  # certified / exported / no constant refuted / no violation
    NEGATIVE = 1  # not certified / a constant refuted / a violation found
    USAGE = 2  # bad options, or refused as too expensive
    BAD_INPUT = 3  # a file or case nsr cannot read or does not understand
    INTERNAL = 4  # a bug, or code nsr called failing in a way no input check caught
    INTERRUPTED = 130  # SIGINT (Ctrl-C)
    TERMINATED = 143  # SIGTERM


def exit_codes_help(ok: str, negative: str) -> str:
    """The epilog every command's --help ends with: its exit codes (0 and 1 in the command's words)."""
    return (
        f"Exit codes: 0 {ok}; 1 {negative}; 2 usage; 3 bad input (a file, case or setting nsr cannot read); "
        "4 internal error; 130 interrupted (SIGINT); 143 terminated (SIGTERM)."
    )


class Terminated(BaseException):
    """Raised in the main process on SIGTERM, so that workers are stopped and the exit code is 143."""


_STOP: list[type[BaseException]] = []  # the signal that asked the work to stop, as its exception


def raise_if_stopped() -> None:
    """Raise the stop a signal asked for, if one did. The handlers raise it at once too, but Python drops
    an exception raised while a ``__del__`` or weakref callback runs ("Exception ignored in ..."): long
    loops call this between their steps, so a Ctrl-C is never lost that way."""
    if _STOP:
        raise _STOP[0]()


def guarded(tool: str, console, debug: bool, fn, usage_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Run a CLI body and map failures to one line and a distinct exit code.

    FormatError: bad input (3); ``usage_errors``: usage (2); Ctrl-C: 130; anything else, ``SystemExit``
    raised by code the command called (a case's dynamics, say) included: internal (4, traceback only with
    --debug). Only the body's own return value can be 0, so exit 0 always comes with a verdict.
    ``console`` is the command's stderr console (anything with ``print``)."""
    import signal

    def _terminate(signum, frame):
        _stopping()
        _STOP.append(Terminated)
        raise Terminated()

    def _interrupt(signum, frame):
        _stopping()
        _STOP.append(KeyboardInterrupt)
        raise KeyboardInterrupt()

    def _stopping():  # the first signal stops the work; a second (Ctrl-C also forwarded by the
        for s in (signal.SIGINT, signal.SIGTERM):  # supervisor, say) must not cut the workers' stopping short
            signal.signal(s, signal.SIG_IGN)

    try:
        previous = {signal.SIGTERM: signal.signal(signal.SIGTERM, _terminate)}
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, _interrupt)
    except ValueError:  # not the main thread (a test runner): leave the signals alone
        previous = {}
    _STOP.clear()
    try:
        return ExitCode(fn())
    except FormatError as exc:
        console.print(f"{tool}: bad input: {exc}", markup=False)
        return ExitCode.BAD_INPUT
    except usage_errors as exc:
        console.print(f"{tool}: {exc}", markup=False)
        return ExitCode.USAGE
    except KeyboardInterrupt as exc:
        console.print(f"{tool}: interrupted (SIGINT)" + (f"; {exc}" if str(exc) else ""), markup=False)
        return ExitCode.INTERRUPTED
    except Terminated as exc:
        console.print(f"{tool}: terminated (SIGTERM)" + (f"; {exc}" if str(exc) else ""), markup=False)
        return ExitCode.TERMINATED
    except SystemExit as exc:
        console.print(f"{tool}: internal error: something called sys.exit({exc.code!r}) before a verdict", markup=False)
        return ExitCode.INTERNAL
    except BaseException as exc:  # noqa: BLE001 - one line, then a distinct exit code
        if debug:
            console.print_exception()
        console.print(f"{tool}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)", markup=False)
        return ExitCode.INTERNAL
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
