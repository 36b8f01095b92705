"""The arithmetic the bounds assume (IEEE float64, round-to-nearest, gradual underflow) is tested in every
process that computes them: a case or a library that changes the rounding direction or sets FTZ/DAZ
gets no verdict (exit 4), never a PASS computed under other arithmetic."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import COARSE, build_linear

from certifier import machine

ROOT = Path(__file__).resolve().parents[1]

# fesetround's arguments (glibc's <fenv.h>): x86-64's and aarch64's
FE = {
    "x86_64": {"upward": 0x800, "downward": 0x400, "toward zero": 0xC00},
    "aarch64": {"upward": 0x400000, "downward": 0x800000, "toward zero": 0xC00000},
}.get(platform.machine())
needs_fenv = pytest.mark.skipif(FE is None, reason=f"fesetround's constants not known for {platform.machine()}")

SET_ROUNDING = """
import ctypes
import ctypes.util

ctypes.CDLL(ctypes.util.find_library("m")).fesetround({mode})
"""


def _in_a_fresh_process(code: str, **env_vars: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_vars)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_this_process_computes_as_the_bounds_assume():
    assert machine._probes() == []
    machine.require_ieee("in the test")  # no error


@needs_fenv
@pytest.mark.parametrize(
    "mode, named",
    [
        ("upward", "rounding is directed"),
        ("downward", "rounding is directed"),
        ("toward zero", "rounding is toward zero"),
    ],
)
def test_a_rounding_direction_other_than_nearest_is_named(mode, named):
    code = SET_ROUNDING.format(mode=FE[mode]) + textwrap.dedent("""
        from certifier import machine
        try:
            machine.require_ieee("planted")
        except machine.ArithmeticEnvironmentError as exc:
            print("refused:", exc)
    """)
    out = _in_a_fresh_process(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("refused: planted:") and named in out.stdout, out.stdout


def _openblas() -> bool:
    import numpy as np

    return "openblas" in str(np.show_config(mode="dicts")["Build Dependencies"]["blas"].get("name", "")).lower()


@needs_fenv
@pytest.mark.skipif(not _openblas() or (os.cpu_count() or 1) < 2, reason="needs numpy on OpenBLAS and 2 cores")
def test_blas_threads_started_under_another_rounding_are_seen():
    """OpenBLAS's threads keep the mode they were started with: upward rounding set before numpy starts
    them and then reset in this thread only is seen by the matrix-product probe (and only by it)."""
    code = SET_ROUNDING.format(mode=FE["upward"]) + textwrap.dedent("""
        import numpy as np
        np.ones((512, 512)) @ np.ones((512, 512))  # the BLAS threads run now
        ctypes.CDLL(ctypes.util.find_library("m")).fesetround(0)
        from certifier import machine
        print(machine._probes())
    """)
    threaded = _in_a_fresh_process(code, OPENBLAS_NUM_THREADS="2")
    assert threaded.returncode == 0, threaded.stderr
    assert "a matrix product (BLAS" in threaded.stdout and "directed" not in threaded.stdout, threaded.stdout
    single = _in_a_fresh_process(code, OPENBLAS_NUM_THREADS="1")  # every product in this thread: reset too
    assert single.stdout.strip() == "[]", single.stdout + single.stderr


def test_flush_to_zero_and_denormals_are_zero_are_named():
    pytest.importorskip("torch")
    out = _in_a_fresh_process(
        "import torch\nfrom certifier import machine\n"
        "print(torch.set_flush_denormal(True), machine._probes())\n"
        "torch.set_flush_denormal(False)\nprint(machine._probes())"
    )
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.splitlines()
    if first.startswith("False"):
        pytest.skip("this CPU has no flush-to-zero mode torch can set")
    assert "flushed to zero (FTZ)" in first and "read as zero (DAZ)" in first, first
    assert second == "[]"


def test_a_run_tests_the_arithmetic_after_every_stage_that_runs_case_code(tmp_path, monkeypatch):
    """Every place that tests it is reached (removing one turns this red)."""
    import certifier.checks as C
    import certifier.run.engine as E
    from certifier.load import load

    seen: list[str] = []

    def record(when: str, blas: bool = True) -> None:
        seen.append(when)
        assert blas == (" block [" not in when)  # the matrix product at the stages, not after each block
        machine.require_ieee(when, blas)

    monkeypatch.setattr(E, "require_ieee", record)
    monkeypatch.setattr(C, "require_ieee", record)
    out = E.run(load(*build_linear(tmp_path, grid=COARSE)), E.Options(workers=1))
    assert out.passed
    stages = [s for s in seen if not s.startswith(("after C3 block [", "after C2 block ["))]
    assert stages == [
        "at the start of the run",
        "after C1",
        "before the onnxruntime cross-check",
        "after C2",
        "after C3",
    ]
    assert len(seen) > len(stages), seen  # and every block


def _case_that_sets_rounding(tmp_path: Path, where: str) -> tuple[Path, Path]:
    """The linear certificate (COARSE) pinned to a case file that sets upward rounding: at load, or in
    the target's step in every process but this one (the pool's workers), from its 51st call on."""
    model, manifest = build_linear(tmp_path, grid=COARSE)
    if where == "at load in the workers":
        body = textwrap.dedent(f"""
            import os

            if os.getpid() != {os.getpid()}:
                import ctypes
                import ctypes.util

                ctypes.CDLL(ctypes.util.find_library("m")).fesetround({FE["upward"]})

            import cases


            def make():
                return cases.load("linear")
        """)
    elif where == "at load":
        body = (
            SET_ROUNDING.format(mode=FE["upward"])
            + "\nimport cases\n\n\ndef make():\n    return cases.load('linear')\n"
        )
    else:
        body = textwrap.dedent(f"""
            import ctypes
            import ctypes.util
            import dataclasses
            import os

            import cases

            PARENT = {os.getpid()}
            CALLS = [0]


            def make():
                pair = cases.load("linear")
                inner = pair.target.step_fn

                def step(x, u, xp):
                    CALLS[0] += 1
                    if os.getpid() != PARENT and CALLS[0] > 50:  # in C3's blocks, past building the problem
                        ctypes.CDLL(ctypes.util.find_library("m")).fesetround({FE["upward"]})
                    return inner(x, u, xp)

                return dataclasses.replace(pair, target=dataclasses.replace(pair.target, step_fn=step))
        """)
    case = tmp_path / "rounding_case.py"
    case.write_text(body)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_case_loading import pin

    pin(manifest, f"{case}:make", case)
    return model, manifest


@needs_fenv
def test_a_case_that_changes_the_rounding_gets_no_verdict(tmp_path):
    """In nsr-certify's own process: exit 4, the reason in one line, no PASS (without the tests the run
    gives a verdict computed under upward rounding: FAIL here, by luck rather than by design)."""
    model, manifest = _case_that_sets_rounding(tmp_path, "at load")
    out = subprocess.run(
        [sys.executable, "-m", "certifier.cli", str(model), str(manifest)],
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        timeout=300,
    )
    assert out.returncode == 4, out.stdout + out.stderr
    assert "rounding is directed" in out.stderr and "no verdict" in out.stderr, out.stderr
    assert "PASS" not in out.stdout + out.stderr and "Traceback" not in out.stderr


@needs_fenv
@pytest.mark.slow  # a pool of two
@pytest.mark.parametrize(
    "where, stage",
    [("in the workers", r"after C[23] block \["), ("at load in the workers", r"worker .* pid \d+: the case loaded")],
)
def test_a_worker_whose_rounding_changed_stops_the_run(tmp_path, where, stage):
    """In the pool's workers only: set by the case's dynamics (seen after the block, C2's blocks run on
    the pool too) or when the case is loaded there (seen when the worker has built its problem)."""
    import certifier.run.engine as E
    from certifier.load import load

    loaded = load(*_case_that_sets_rounding(tmp_path, where))
    with pytest.raises(Exception, match="rounding is directed") as caught:
        E.run(loaded, E.Options(workers=2, chunk_size=300, parallel_min_seconds=0.0))
    assert re.match(stage, str(caught.value)), caught.value
    assert machine._probes() == []  # this process was never touched
