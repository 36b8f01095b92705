"""Errors about input files: always name the file and the field, in one line."""

from __future__ import annotations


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


EXIT_USAGE, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 2, 3, 4, 130


def guarded(tool: str, console, debug: bool, fn, usage_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Run a CLI body and map failures to one line and a distinct exit code.

    FormatError: bad input (3); ``usage_errors``: usage (2); Ctrl-C: 130; anything else, ``SystemExit``
    raised by code the command called (a case's dynamics, say) included: internal (4, traceback only with
    --debug). Only the body's own return value can be 0, so exit 0 always comes with a verdict.
    ``console`` is the command's stderr console (anything with ``print``)."""
    try:
        return fn()
    except FormatError as exc:
        console.print(f"{tool}: bad input: {exc}", markup=False)
        return EXIT_INPUT
    except usage_errors as exc:
        console.print(f"{tool}: {exc}", markup=False)
        return EXIT_USAGE
    except KeyboardInterrupt:
        console.print(f"{tool}: interrupted", markup=False)
        return EXIT_INTERRUPTED
    except SystemExit as exc:
        console.print(f"{tool}: internal error: something called sys.exit({exc.code!r}) before a verdict", markup=False)
        return EXIT_INTERNAL
    except BaseException as exc:  # noqa: BLE001 - one line, then a distinct exit code
        if debug:
            console.print_exception()
        console.print(f"{tool}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)", markup=False)
        return EXIT_INTERNAL
