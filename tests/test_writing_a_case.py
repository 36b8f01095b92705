"""docs/writing-a-case.md works as written: every code block on it runs here.

``python file=NAME`` blocks are written to NAME in a fresh folder, ``python run`` blocks are executed
there, and ``console`` blocks' ``$ nsr-...`` commands are run there as the user would type them (through
this interpreter's modules). The audit runs in the default tier; training and certifying take a minute
or two and run in the slow tier.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "writing-a-case.md"
MODULES = {"nsr-audit": "cases.cli", "nsr-train": "trainer.cli", "nsr-certify": "certifier.cli"}


def blocks() -> list[tuple[str, str]]:
    """(info string, body) of every fenced code block on the page, in order."""
    return re.findall(r"^```([^\n]*)\n(.*?)^```$", PAGE.read_text(), flags=re.S | re.M)


def _write_files(folder: Path) -> None:
    for info, body in blocks():
        m = re.match(r"python file=(\S+)", info)
        if m:
            (folder / m.group(1)).write_text(body)


def _commands() -> list[list[str]]:
    out = []
    for info, body in blocks():
        if info.strip() == "console":
            out += [shlex.split(line[2:]) for line in body.splitlines() if line.startswith("$ ")]
    return out


def _run_command(argv: list[str], folder: Path) -> subprocess.CompletedProcess:
    assert argv[0] in MODULES, f"the page runs {argv[0]}, which this test does not know"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", MODULES[argv[0]], *argv[1:]],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_every_block_is_known():
    kinds = [info.split()[0] if info.strip() else "" for info, _ in blocks()]
    assert kinds and set(kinds) <= {"python", "console"}, kinds
    assert any(info.startswith("python file=") for info, _ in blocks())


def test_the_template_loads_and_its_python_blocks_run(tmp_path, monkeypatch):
    _write_files(tmp_path)
    monkeypatch.chdir(tmp_path)
    for info, body in blocks():
        if info.strip() == "python run":
            exec(compile(body, str(PAGE), "exec"), {})  # noqa: S102 - the page's own example
    import cases

    pair = cases.load("mytanks.py")
    assert pair.reference == "mytanks.py" and pair.target.n == 2 and pair.source.n == 1


def test_the_template_passes_its_audit(tmp_path):
    _write_files(tmp_path)
    audits = [c for c in _commands() if c[0] == "nsr-audit"]
    assert audits
    for argv in audits:
        res = _run_command(argv, tmp_path)
        assert res.returncode == 0, res.stderr
        assert "0 of 6 declared constants refuted" in res.stderr


@pytest.mark.slow
def test_the_page_trains_and_certifies_the_template(tmp_path):
    """The whole page, as a new user follows it: audit, train, certify (PASS, exit 0)."""
    _write_files(tmp_path)
    for argv in _commands():
        res = _run_command(argv, tmp_path)
        assert res.returncode == 0, (argv, res.stdout[-2000:], res.stderr[-4000:])
    assert "verdict: PASS" in res.stderr
