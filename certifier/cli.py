"""``nsr-certify MODEL MANIFEST``: check a certificate from its files alone and answer PASS or FAIL.

Exit codes: 0 certified, 1 not certified, 2 usage (or refused as too expensive), 3 bad input,
4 internal error. The work (loading, case code, workers) runs in a supervised child process
(``formats.supervisor``): exit 0 only when that child sent a complete PASS verdict and exited 0; a child
that ended any other way (``os._exit``, a signal, the OOM killer) is exit 4 with one line. Diagnostics and progress go to stderr; the JSON report to --json (``-`` for stdout).
"""

from __future__ import annotations

import os

# One BLAS thread unless the user says otherwise: nsr's matrices are small, parallelism is --workers, and
# on a busy machine BLAS threads oversubscribe the cores (set before numpy is first imported).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import click  # noqa: E402
from rich.console import Console  # noqa: E402

from certifier.run.engine import Options  # noqa: E402
from formats.errors import ExitCode, exit_codes_help, guarded, make_console  # noqa: E402
from formats.supervisor import supervise  # noqa: E402
from formats.versions import SPEC_VERSION  # noqa: E402


class Progress:
    """A rich progress bar on a terminal, a plain line every ~10% (or every ``EVERY`` seconds) otherwise,
    with the time left at the rate measured since the first block of this run (``engine.Rate``)."""

    EVERY = 30.0

    def __init__(self, console: Console, enabled: bool, clock=time.perf_counter) -> None:
        self.console, self.enabled, self.clock = console, enabled, clock
        self.bar = None
        self.cells = 0
        self.t0 = clock()
        self.last = -1
        self.last_print = -float("inf")
        self.rate = None

    @staticmethod
    def left(seconds: float | None) -> str:
        return "" if seconds is None else f"about {seconds:,.0f} s left"

    def __call__(self, done: int, total: int, cells: int) -> None:
        if not self.enabled:
            return
        from certifier.run.engine import Rate

        if self.rate is None:
            self.rate = Rate(done, self.clock)
        self.cells += cells
        now = self.clock()
        rate = self.cells / max(now - self.t0, 1e-9)
        left = self.left(self.rate.remaining(done, total))
        if self.console.is_terminal:
            from rich.progress import BarColumn, TextColumn
            from rich.progress import Progress as RP

            if self.bar is None:
                self.bar = RP(
                    TextColumn("C3 step"),
                    BarColumn(),
                    TextColumn("{task.completed}/{task.total} blocks"),
                    TextColumn("{task.fields[rate]}"),
                    TextColumn("{task.fields[left]}"),
                    console=self.console,
                    transient=True,
                )
                self.bar.start()
                self.task = self.bar.add_task("C3", total=total, rate="", left="")
            self.bar.update(self.task, completed=done, rate=f"{rate:,.0f} cells/s", left=left)
            if done >= total:
                self.bar.stop()
        else:
            tenth = int(10 * done / total) if total else 10
            if tenth != self.last or now - self.last_print >= self.EVERY:
                self.last, self.last_print = tenth, now
                tail = f", {left}" if left and done < total else ""
                self.console.print(
                    f"C3 step: {done}/{total} blocks, {self.cells:,} cells, {rate:,.0f} cells/s{tail}", markup=False
                )


def unwritable(path: str) -> str:
    """Why a report could not be written there (checked before any work), or ''."""
    import os
    from pathlib import Path

    p = Path(path).resolve()
    if not p.parent.is_dir():
        return f"the folder {p.parent} does not exist"
    if p.is_dir():
        return "is a folder"
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return "is not writable"
    return ""


def _starts_like_json(path: str) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(64).lstrip()[:1] == b"{"
    except OSError:
        return False


def swapped(model: str, manifest: str) -> bool:
    """MODEL is a JSON file and MANIFEST is not (an ONNX file never starts with '{'): the user swapped them."""
    return _starts_like_json(model) and not _starts_like_json(manifest)


DEFAULTS = Options()  # the CLI's defaults are the engine's


@click.command(
    context_settings={"help_option_names": ["-h", "--help"]},
    help=f"Certify MODEL (model.onnx) against MANIFEST (manifest.json), following the nsr spec v{SPEC_VERSION} "
    "(docs/certificate-spec.md).",
    epilog=exit_codes_help("certified (PASS)", "not certified (FAIL)"),
)
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("manifest", type=click.Path(dir_okay=False))
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, allow_dash=True),
    help="Write the full JSON report here ('-' for stdout). Default: none.",
)
@click.option(
    "--junit",
    "junit_path",
    type=click.Path(dir_okay=False),
    help="Write a JUnit XML file (one test case per check). Default: none.",
)
@click.option(
    "--workers",
    type=click.IntRange(min=0),
    default=DEFAULTS.workers,
    show_default=True,
    help="Worker processes (0: all cores, or one for small jobs).",
)
@click.option(
    "--chunk-size",
    type=click.IntRange(min=1),
    default=DEFAULTS.chunk_size,
    show_default=True,
    help="Cells per block (memory bound).",
)
@click.option(
    "--max-pairs",
    type=click.IntRange(min=1),
    default=DEFAULTS.max_pairs,
    show_default=True,
    help="Refuse grids with more (cell, input) pairs.",
)
@click.option("--force", is_flag=True, help="Run even above --max-pairs (default: refuse, exit 2).")
@click.option(
    "--all-checks",
    is_flag=True,
    help="Run C2 and C3 even when an earlier grid check fails (default: stop at the first).",
)
@click.option(
    "--checkpoint",
    type=click.Path(dir_okay=False),
    default=None,
    help="Record finished C3 blocks in this file; rerunning the same command resumes from it. Default: none.",
)
@click.option(
    "--cluster",
    default=None,
    metavar="ADDRESS",
    help="Run C3 (and a long C2) on a Dask cluster: tcp://HOST:8786, tls://..., or a scheduler file "
    "(docs/cluster.md). "
    "Default: this machine's cores.",
)
@click.option(
    "--cluster-timeout",
    type=click.FloatRange(min=0, min_open=True),
    default=DEFAULTS.cluster_timeout,
    show_default=True,
    help="Seconds without any finished block before the cluster run fails (exit 4).",
)
@click.option(
    "--refine",
    type=click.Choice(["on", "off"]),
    default="on" if DEFAULTS.refine else "off",
    show_default=True,
    help="on: adaptive cells from the manifest's grid (split down to grid.min_*); off: its uniform grid only.",
)
@click.option(
    "--bounds",
    type=click.Choice(["interval", "linear", "closed-loop"]),
    default=DEFAULTS.bounds,
    show_default=True,
    help="With --refine on: interval bounds of the networks; linear: then a linear relaxation where they fail; "
    "closed-loop: then the successors bounded through the closed loop (affine arithmetic) where those fail.",
)
@click.option(
    "--quiet", "-q", is_flag=True, help="Only the verdict line (and any warning) on stderr (default: progress too)."
)
@click.option("--debug", is_flag=True, help="Show a traceback on internal errors (default: one line).")
@click.version_option(package_name="nsr")
def main(
    model,
    manifest,
    json_path,
    junit_path,
    workers,
    chunk_size,
    max_pairs,
    force,
    all_checks,
    checkpoint,
    cluster,
    cluster_timeout,
    refine,
    bounds,
    quiet,
    debug,
):
    """nsr-certify (the help text is the decorator's: it names the current spec version)."""
    opts = Options(
        workers=workers,
        chunk_size=chunk_size,
        max_pairs=max_pairs,
        force=force,
        fail_fast=not all_checks,
        checkpoint=checkpoint,
        cluster=cluster,
        cluster_timeout=cluster_timeout,
        refine=refine == "on",
        bounds=bounds,
    )
    console = make_console()
    work = functools.partial(_work, model, manifest, json_path, junit_path, opts, quiet, debug)
    say = functools.partial(console.print, markup=False)
    sys.exit(supervise("nsr-certify", work, complete_verdict, say))


def complete_verdict(code: int, record: dict) -> bool:
    """Exit 0 only with a PASS and its claim; exit 1 only with a FAIL."""
    if code == ExitCode.OK:
        return record.get("verdict") == "PASS" and isinstance(record.get("claim"), str) and bool(record["claim"])
    return record.get("verdict") == "FAIL"


def _work(model, manifest, json_path, junit_path, opts: Options, quiet: bool, debug: bool, record: dict) -> int:
    """Everything nsr-certify does, in the supervised child (case code runs only here)."""
    from cases.registry import strict_imports
    from certifier.run.backends import tune_malloc

    strict_imports()
    tune_malloc()
    console = make_console()
    return guarded(
        "nsr-certify",
        console,
        debug,
        lambda: _run(console, model, manifest, json_path, junit_path, opts, quiet, record),
    )


def _run(console, model, manifest, json_path, junit_path, opts: Options, quiet: bool, record: dict) -> int:
    from certifier.load import load
    from certifier.report import build_report, summary_lines, write_junit
    from certifier.run.engine import TooExpensive, run
    from formats.manifest import write_json_atomic

    say = (lambda s: None) if quiet else (lambda s: console.print(s, markup=False))
    if opts.cluster:
        try:
            import distributed  # noqa: F401
        except ImportError:
            console.print(
                "nsr-certify: --cluster needs the dask extra: pip install -e '.[dask]' in a clone of nsr", markup=False
            )
            return ExitCode.USAGE

    if swapped(model, manifest):
        console.print(
            f"nsr-certify: the arguments are MODEL MANIFEST; {model} is a JSON file and {manifest} is not: "
            f"swap them (nsr-certify {manifest} {model})",
            markup=False,
        )
        return ExitCode.USAGE
    for opt, path in (("--json", json_path), ("--junit", junit_path), ("--checkpoint", opts.checkpoint)):
        problem = unwritable(path) if path and path != "-" else ""
        if problem:
            console.print(f"nsr-certify: {opt} {path}: {problem}", markup=False)
            return ExitCode.USAGE
    if opts.checkpoint:
        from certifier.run.checkpoint import secret

        secret()  # a key anyone else could have read or planted is refused before any work (exit 3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = load(model, manifest)
    for w in caught:
        console.print(f"nsr-certify: warning: {w.message}", markup=False)
    m = loaded.manifest
    say(f"case {m.case} ({m.constants}), epsilon {m.epsilon!r}, delta {m.delta!r}")
    try:
        outcome = run(loaded, opts, say=say, progress=Progress(console, not quiet))
    except TooExpensive as exc:
        console.print(f"nsr-certify: refused: {exc}", markup=False)
        return ExitCode.USAGE
    report = build_report(
        loaded,
        outcome,
        {"workers": opts.workers, "chunk_size": opts.chunk_size, "refine": opts.refine, "bounds": opts.bounds},
    )
    # The verdict first, then the files: a failing write can never hide it (and is then exit 4).
    lines = summary_lines(report)
    keep = ("verdict", "warning") if quiet else ("",)
    for line in [ln for ln in lines if ln.startswith(keep)]:
        style = None
        if line.startswith("verdict"):
            style = "bold green" if report["verdict"] == "PASS" else "bold red"
        console.print(line, style=style, markup=False)
    if json_path == "-":
        click.echo(json.dumps(report, indent=2, allow_nan=False))
    elif json_path:
        write_json_atomic(json_path, report)
    if junit_path:
        write_junit(junit_path, report)
    record.update(verdict=report["verdict"], claim=report["claim"])  # for the supervisor's pipe only
    return ExitCode.OK if outcome.passed else ExitCode.NEGATIVE


if __name__ == "__main__":
    main()
