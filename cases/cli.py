"""``nsr-audit CASE``: sample a pair's systems and test every declared Lipschitz constant.

Prints, per constant, the declared value, the largest ratio observed and where. An observed ratio above
a declared constant proves the constant wrong: exit 1, naming it and the two points. Exit 0 when no
constant is refuted (sampling cannot prove a constant right), 2 usage, 3 bad case reference, 4 internal
error (the case's code ended the audit's child process without a result among them: ``formats.supervisor``).
"""

from __future__ import annotations

import functools
import json
import sys

import click
from rich.table import Table

from cases.system import CONSTANT_SETS
from formats.errors import exit_codes_help


@click.command(
    context_settings={"help_option_names": ["-h", "--help"]},
    epilog=exit_codes_help("no declared constant refuted (sampling cannot prove one right)", "a constant refuted"),
)
@click.argument("case")
@click.option(
    "--constants",
    default=None,
    metavar="SET",
    help=f"The case's constant set: {CONSTANT_SETS}.",
)
@click.option(
    "--samples", type=click.IntRange(min=10), default=20000, show_default=True, help="Random pairs per constant."
)
@click.option("--rounds", type=click.IntRange(min=0), default=120, show_default=True, help="Local-search rounds.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the random samples.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout (default: a table only).")
@click.option("--debug", is_flag=True, help="Show a traceback on internal errors (default: one line).")
@click.version_option(package_name="nsr")
def main(case, constants, samples, rounds, seed, as_json, debug):
    """Audit the declared Lipschitz constants of CASE (a built-in name, package.module:attr, or
    path/file.py[:attr], attr make by default)."""
    from formats.errors import make_console
    from formats.supervisor import supervise

    work = functools.partial(_work, case, constants, samples, rounds, seed, as_json, debug)
    sys.exit(supervise("nsr-audit", work, complete_audit, functools.partial(make_console().print, markup=False)))


def complete_audit(code: int, record: dict) -> bool:
    """Exit 0 only with every constant tested and none refuted; exit 1 only with a refutation."""
    return record.get("refuted") is not None and (record["refuted"] == 0) == (code == 0)


def _work(case, constants, samples, rounds, seed, as_json, debug, record: dict) -> int:
    """Everything nsr-audit does, in the supervised child (case code runs only here)."""
    from cases.registry import strict_imports
    from formats.errors import guarded, make_console

    strict_imports()

    console = make_console()
    return guarded(
        "nsr-audit", console, debug, lambda: _run(console, case, constants, samples, rounds, seed, as_json, record)
    )


def _run(console, case, constants, samples, rounds, seed, as_json, record: dict) -> int:
    import cases
    from cases.audit import audit_pair
    from formats.errors import ExitCode, FormatError

    try:
        pair = cases.load(case, constants)
    except cases.CaseError as exc:
        raise FormatError("case", None, str(exc)) from None
    results = audit_pair(pair, samples=samples, rounds=rounds, seed=seed)
    if as_json:
        click.echo(json.dumps([r.to_json() for r in results], indent=2))
    table = Table(title=f"{pair.name} ({pair.constants} constants)")
    for col in ("system", "constant", "declared", "largest ratio seen", "where (x | u)", "verdict"):
        table.add_column(col)
    for r in results:
        where = ", ".join(f"{v:.4g}" for v in r.point_a["x"]) + " | " + ", ".join(f"{v:.4g}" for v in r.point_a["u"])
        table.add_row(
            r.system,
            r.name,
            f"{r.declared:g}",
            f"{r.observed:.6g}" if not r.nonfinite else "non-finite",
            where,
            "[red]REFUTED[/red]" if r.refuted else "not refuted",
        )
    console.print(table)
    refuted = [r for r in results if r.refuted]
    for r in refuted:
        console.print(f"{r.system}: {r.finding()}", markup=False)
    console.print(f"nsr-audit: {len(refuted)} of {len(results)} declared constants refuted", markup=False)
    record.update(refuted=len(refuted), tested=len(results))  # for the supervisor's pipe only
    return ExitCode.NEGATIVE if refuted else ExitCode.OK


if __name__ == "__main__":
    main()
