"""Issue 16 items 3 and 4: case code runs only from the hashed bytes, and exit 0 only with a verdict.

Item 3: a planted ``__pycache__`` ``.pyc``, a parent package's ``__init__`` and a sibling helper module
are code the certificate's hash does not cover: none of them runs. Item 4: case code that ends the
process (``os._exit(0)``, SIGKILL, a segfault) is exit 4 with one line, never exit 0.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import py_compile
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

import cases
from cases.linear import reference_networks
from certifier.cli import complete_verdict, main
from formats.certificate import write_certificate
from formats.manifest import Grid
from formats.supervisor import decide

ROOT = Path(__file__).resolve().parents[1]

LINEAR_CASE = "import cases\n\n\ndef make():\n    return cases.load('linear')\n"
# The same networks certified for a target whose output is moved by 1: C2 cannot hold (epsilon 0.1).
FAILING_CASE = (
    "import dataclasses\nimport cases\n\n\ndef out(x, xp):\n    return x[:, :1] + 1.0\n\n\n"
    "def make():\n    p = cases.load('linear')\n"
    "    return dataclasses.replace(p, target=dataclasses.replace(p.target, output_fn=out))\n"
)


def certify(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def certificate(folder: Path, pair) -> tuple[Path, Path]:
    z, k = reference_networks()
    return write_certificate(folder, pair, z, k, epsilon=0.1, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02))


def pin(manifest: Path, case: str, path: Path) -> None:
    """Point the manifest at ``case``, pinned to the sha256 of ``path``."""
    obj = json.loads(manifest.read_text())
    obj["pair"]["case"], obj["pair"]["source_sha256"] = case, sha(path)
    manifest.write_text(json.dumps(obj))


def linear_certificate(tmp_path: Path, case_source: str = LINEAR_CASE) -> tuple[Path, Path, Path]:
    folder = tmp_path / "cert"
    folder.mkdir(exist_ok=True)
    case = folder / "case.py"
    case.write_text(case_source)
    model, manifest = certificate(folder, cases.load(f"{case}:make"))
    return model, manifest, case


# ------------------------------------------------------------------------------ item 3: what runs is what was hashed


def test_a_planted_pyc_never_runs_in_place_of_the_hashed_source(tmp_path, monkeypatch):
    """``pk/casemod.py`` is a failing case; ``pk/__pycache__`` holds the bytecode of a passing one with
    the source's mtime and size, so Python's import system would run it. nsr runs the hashed source."""
    lib = tmp_path / "lib"
    (lib / "pk").mkdir(parents=True)
    src = lib / "pk" / "casemod.py"
    passing = LINEAR_CASE + "MARK = 'passing'\n"
    failing = FAILING_CASE + "MARK = 'failing'\n"
    passing += "#" * (len(failing) - len(passing) - 1) + "\n"
    assert len(passing) == len(failing)
    src.write_text(passing)
    py_compile.compile(str(src), cfile=importlib.util.cache_from_source(str(src)), doraise=True)
    stat = src.stat()
    src.write_text(failing)
    os.utime(src, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    # the plant works: a plain import of pk.casemod runs the passing bytecode, not the failing source
    probe = subprocess.run(
        [sys.executable, "-c", "import pk.casemod as m; print(m.MARK)"],
        cwd=lib,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": f"{lib}{os.pathsep}{ROOT}"},
    )
    assert probe.stdout.strip() == "passing", probe.stderr
    model, manifest, _ = linear_certificate(tmp_path)  # a passing certificate of the linear pair
    pin(manifest, "pk.casemod:make", src)  # now bound to the failing source
    monkeypatch.syspath_prepend(str(lib))
    assert cases.load("pk.casemod:make").target.output_fn.__name__ == "out"  # the source's code
    res = certify(model, manifest, "--workers", "1", "--quiet")
    assert res.exit_code == 1 and "verdict: FAIL" in res.output, res.output


def test_a_parent_package_init_never_runs(tmp_path, monkeypatch):
    """``pk2/__init__.py`` is not hashed: resolving ``pk2.casemod`` must not execute it."""
    lib = tmp_path / "lib"
    (lib / "pk2").mkdir(parents=True)
    marker = tmp_path / "init-ran"
    (lib / "pk2" / "__init__.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).write_text('x')\n")
    (lib / "pk2" / "casemod.py").write_text(LINEAR_CASE)
    model, manifest, _ = linear_certificate(tmp_path)
    pin(manifest, "pk2.casemod:make", lib / "pk2" / "casemod.py")
    monkeypatch.syspath_prepend(str(lib))
    res = certify(model, manifest, "--workers", "1", "--quiet")
    assert res.exit_code == 0 and "verdict: PASS" in res.output, res.output
    assert not marker.exists()
    with pytest.raises(cases.CaseError):  # a wrong hash: the file is found, nothing at all runs
        cases.load("pk2.casemod:make", expect_sha256="0" * 64)
    assert not marker.exists()


HELPER = "import pathlib\npathlib.Path(__file__).with_name('helper-ran').write_text('x')\n"


def test_a_case_importing_an_unhashed_sibling_module_is_refused(tmp_path, monkeypatch):
    model, manifest, case = linear_certificate(tmp_path)
    (case.parent / "nsr_test_helper.py").write_text(
        HELPER + "import cases\n\n\ndef make():\n    return cases.load('linear')\n"
    )
    case.write_text("from nsr_test_helper import make  # noqa: F401\n")
    pin(manifest, "case.py:make", case)
    monkeypatch.syspath_prepend(str(case.parent))  # as the current directory is under python -m
    res = certify(model, manifest, "--workers", "1")
    assert res.exit_code == 3, res.output
    line = one_line(res)
    assert "nsr_test_helper" in line and "not covered by the certificate's hash" in line
    assert not (case.parent / "helper-ran").exists()


def test_dynamics_importing_an_unhashed_module_is_refused(tmp_path, monkeypatch):
    """The watch is on whenever case code runs, not only while its file is executed: C1 calls the dynamics,
    they raise, C1 fails."""
    source = (
        "import dataclasses\nimport cases\nfrom cases import linear\n\n\n"
        "def step(x, u, xp):\n    import nsr_test_helper2  # noqa: F401\n\n    return linear.source_step(x, u, xp)\n\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, source=dataclasses.replace(p.source, step_fn=step))\n"
    )
    folder = tmp_path / "cert"
    folder.mkdir()
    (folder / "nsr_test_helper2.py").write_text(HELPER)
    (folder / "case.py").write_text(source)
    model, manifest = certificate(folder, cases.load(f"{folder / 'case.py'}:make"))
    monkeypatch.syspath_prepend(str(folder))
    res = certify(model, manifest, "--workers", "1")
    assert res.exit_code == 1 and "verdict: FAIL" in res.output, res.output  # C1 sees the dynamics raise
    assert "UnhashedImport: case code imports 'nsr_test_helper2'" in res.output
    assert not (folder / "helper-ran").exists()


def test_relative_imports_of_a_module_case_are_refused_with_one_line(tmp_path, monkeypatch):
    lib = tmp_path / "lib"
    (lib / "pk3").mkdir(parents=True)
    (lib / "pk3" / "__init__.py").write_text("")
    (lib / "pk3" / "helper.py").write_text(HELPER)
    (lib / "pk3" / "casemod.py").write_text("from . import helper  # noqa: F401\n" + LINEAR_CASE)
    model, manifest, _ = linear_certificate(tmp_path)
    pin(manifest, "pk3.casemod:make", lib / "pk3" / "casemod.py")
    monkeypatch.syspath_prepend(str(lib))
    res = certify(model, manifest, "--workers", "1")
    assert res.exit_code == 3 and "relative imports" in one_line(res), res.output
    assert not (lib / "pk3" / "helper-ran").exists()


def test_builtin_cases_run_from_nsr_files():
    pair = cases.load("pendulum")
    assert Path(pair.source_file) == ROOT / "cases" / "pendulum.py"
    assert pair.reference == "pendulum"


# ------------------------------------------------------------------------------ item 4: exit 0 only with a verdict


@pytest.mark.parametrize(
    "code, how",
    [
        ("import os\nos._exit(0)\n", "exit code 0"),
        ("import os\nos._exit(1)\n", "exit code 1"),
        (
            'import sys\nprint(\'{"exit": 0, "verdict": "PASS", "claim": "x"}\')\nimport os\nos._exit(0)\n',
            "exit code 0",
        ),
        ("import os, signal\nos.kill(os.getpid(), signal.SIGKILL)\n", "killed by SIGKILL"),
        ("import ctypes\nctypes.string_at(0)\n", "killed by SIGSEGV"),
    ],
)
def test_case_code_that_ends_the_process_at_import_is_exit_4(tmp_path, code, how):
    model, manifest, case = linear_certificate(tmp_path)
    case.write_text(code + LINEAR_CASE)
    pin(manifest, "case.py:make", case)
    import faulthandler

    # pytest's faulthandler would print the forked child's planted segfault as if the suite had crashed
    was = faulthandler.is_enabled()
    faulthandler.disable()
    try:
        res = certify(model, manifest, "--workers", "1")
    finally:
        if was:
            faulthandler.enable()
    assert res.exit_code == 4, res.output
    last = res.output.strip().splitlines()[-1]
    assert "ended with no verdict" in last and how in last and "verdict: PASS" not in res.output


def test_dynamics_that_call_os_exit_0_are_exit_4_with_one_line(tmp_path):
    source = (
        "import dataclasses, os\nimport cases\n\n\n"
        "def step(x, u, xp):\n    os._exit(0)\n\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, step_fn=step))\n"
    )
    folder = tmp_path / "cert"
    folder.mkdir()
    (folder / "case.py").write_text(source)
    model, manifest = certificate(folder, cases.load(f"{folder / 'case.py'}:make"))
    res = certify(model, manifest, "--workers", "1", "--quiet")
    assert res.exit_code == 4
    assert (
        one_line(res) == "nsr-certify: internal error: the process doing the work ended with no verdict (exit code 0)"
    )


def test_only_a_complete_record_matching_the_exit_counts():
    claim = {"verdict": "PASS", "claim": "On the certified boxes ..."}
    assert decide("t", {**claim, "exit": 0}, 0, complete_verdict, None) == (0, "")
    assert decide("t", {"verdict": "FAIL", "claim": None, "exit": 1}, 1, complete_verdict, None) == (1, "")
    assert decide("t", {"exit": 3}, 3, complete_verdict, None) == (3, "")
    for record, exitcode in (
        ({"verdict": "PASS", "exit": 0}, 0),  # no claim
        ({"verdict": "PASS", "claim": "", "exit": 0}, 0),
        ({"verdict": "FAIL", "exit": 0}, 0),
        ({**claim, "exit": 0}, 1),  # the child's exit is not the record's
        ({**claim, "exit": 0}, -9),
        (None, 0),
        ({"exit": 1}, 1),  # exit 1 without a FAIL
        ({"exit": 7}, 7),
    ):
        code, line = decide("t", record, exitcode, complete_verdict, None)
        assert code == 4 and line.startswith("t: internal error:"), (record, exitcode)
    assert decide("t", None, -2, complete_verdict, signal.SIGINT) == (130, "t: interrupted (SIGINT)")
    assert decide("t", None, -15, complete_verdict, signal.SIGTERM) == (143, "t: terminated (SIGTERM)")


SLOW_CASE = (
    "import dataclasses, os, time\nimport cases\nfrom cases import linear\n\n\n"
    "def step(x, u, xp):\n    if os.environ.get('NSR_TEST_SLOW'):\n        time.sleep(0.05)\n"
    "    return linear.source_step(x, u, xp)\n\n\n"
    "def make():\n    p = cases.load('linear')\n"
    "    return dataclasses.replace(p, source=dataclasses.replace(p.source, step_fn=step))\n"
)


@pytest.mark.parametrize("sig, group, code", [(signal.SIGTERM, False, 143), (signal.SIGINT, True, 130)])
def test_signals_keep_their_exit_codes_and_leave_no_process(tmp_path, sig, group, code):
    """SIGTERM to the supervisor is forwarded (143); Ctrl-C reaches the whole group (130); the child and
    its workers are gone afterwards."""
    model, manifest, _ = linear_certificate(tmp_path, SLOW_CASE)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NSR_TEST_SLOW": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "certifier.cli", str(model), str(manifest), "--workers", "2"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stderr.readline().startswith("case ")  # the child is at work
        time.sleep(1.0)
        if group:
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == code, err
    assert ("interrupted (SIGINT)" if sig == signal.SIGINT else "terminated (SIGTERM)") in err
    for _ in range(50):  # every process of the group has ended
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("a process of nsr-certify outlived it")
