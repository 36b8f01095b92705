"""Runs as a CI system sees them: resuming from a checkpoint, Ctrl-C and SIGTERM (no orphans), reports
that cannot be written, and bad input of every kind exiting 3 with one line (issue 11)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import COARSE, build_linear

from certifier.cli import main
from formats.errors import ExitCode

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def nsr_certify(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "certifier.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=kw.get("cwd", ROOT),
    )


def without_meta(path: Path) -> dict:
    doc = json.loads(path.read_text())
    doc.pop("meta")
    return doc


def wait_for(cond, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.05)


def children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(v) for v in out.split()]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_same_report(tmp_path):
    model, manifest = build_linear(tmp_path, grid=COARSE)
    whole = tmp_path / "whole.json"
    assert (
        CliRunner()
        .invoke(main, [str(model), str(manifest), "--workers", "1", "--chunk-size", "250", "--json", str(whole)])
        .exit_code
        == 0
    )
    ckpt, report = tmp_path / "run.ckpt", tmp_path / "r.json"
    args = (model, manifest, "--workers", "1", "--chunk-size", "250", "--checkpoint", ckpt, "--json", report)
    proc = nsr_certify(*args)
    wait_for(lambda: ckpt.exists() and len(ckpt.read_text().splitlines()) >= 4)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert "rerun the same command to resume" in err and not report.exists()
    saved = len(ckpt.read_text().splitlines()) - 1
    res = CliRunner().invoke(main, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    assert f"resuming from {ckpt}: {saved:,}" in res.output
    assert without_meta(report) == without_meta(whole)


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_checkpoint_of_another_run_is_refused(tmp_path):
    model, manifest = build_linear(tmp_path)
    ckpt = tmp_path / "run.ckpt"
    ok = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1", "--checkpoint", str(ckpt), "-q"])
    assert ok.exit_code == 0
    res = CliRunner().invoke(
        main, [str(model), str(manifest), "--workers", "1", "--chunk-size", "999", "--checkpoint", str(ckpt)]
    )
    assert res.exit_code == 3 and "belongs to another run" in res.output


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, ExitCode.TERMINATED), (signal.SIGINT, ExitCode.INTERRUPTED)])
def test_a_signal_stops_every_worker(tmp_path, sig, code):
    model, manifest = build_linear(tmp_path, grid=dict(state_step=0.01))
    proc = nsr_certify(model, manifest, "--workers", "2", "--chunk-size", "2000", "--quiet")
    # nsr-certify's work runs in a supervised child (formats.supervisor): the pool's workers are its children
    grandchildren = lambda: [g for c in children(proc.pid) for g in children(c)]  # noqa: E731
    wait_for(lambda: len(grandchildren()) >= 2)
    time.sleep(1.0)
    workers = children(proc.pid) + grandchildren()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    wait_for(lambda: not any(alive(w) for w in workers), timeout=10)


def test_an_unwritable_report_is_refused_before_any_work(tmp_path):
    model, manifest = build_linear(tmp_path)
    (tmp_path / "afile").write_text("")
    for opt in ("--json", "--junit", "--checkpoint"):
        res = CliRunner().invoke(main, [str(model), str(manifest), opt, str(tmp_path / "afile" / "r")])
        assert res.exit_code == 2 and "does not exist" in res.output and "verdict" not in res.output


def _manifest_with(tmp_path, change):
    model, manifest = build_linear(tmp_path)
    obj = json.loads(manifest.read_text())
    change(obj)
    manifest.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return model, manifest


BAD = {
    "null object": (lambda o: o.__setitem__("grid", None), "grid must be an object"),
    "huge integer": (lambda o: o.__setitem__("epsilon", 10**400), "epsilon must be a finite number"),
    "tiny step": (lambda o: o["grid"].__setitem__("state_step", 1e-200), "into more than 2**40 cells"),
    "subnormal step": (lambda o: o["grid"].__setitem__("state_step", 1e-308), "is below 2**-900"),
    "huge box": (lambda o: o["systems"]["target"]["states"].__setitem__("low", [-1e308, -1.0]), "reaches beyond"),
    "text eta": (lambda o: o["training"].__setitem__("eta", "small"), "training.eta must be a finite number"),
    "null pair": (lambda o: o.__setitem__("pair", None), "pair must be an object"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_manifest_values_are_exit_3_with_one_line(tmp_path, name):
    change, words = BAD[name]
    model, manifest = _manifest_with(tmp_path, change)
    res = CliRunner().invoke(main, [str(model), str(manifest)])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 3 and len(lines) == 1 and words in lines[0], res.output


def test_nsr_audit_on_raising_dynamics_is_exit_4_with_one_line(tmp_path):
    from cases.cli import main as audit

    case = tmp_path / "raising.py"
    case.write_text(
        "import dataclasses\nimport cases\n\n"
        "def step(x, u, xp):\n    raise RuntimeError('boom')\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, step_fn=step))\n"
    )
    res = CliRunner().invoke(audit, [f"{case}:make", "--samples", "100"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 4 and len(lines) == 1 and "RuntimeError: boom" in lines[0]


def test_a_key_given_twice_is_refused(tmp_path):
    """JSON readers disagree on which of two equal keys counts: nsr refuses the file."""
    model, manifest = build_linear(tmp_path)
    text = manifest.read_text()
    manifest.write_text(text.replace('"epsilon": 0.1,', '"epsilon": 0.1,\n  "epsilon": 0.3,', 1))
    res = CliRunner().invoke(main, [str(model), str(manifest)])
    assert res.exit_code == 3 and "names the key 'epsilon' twice" in res.output


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_forged_checkpoint_line_is_not_believed(tmp_path):
    """A resumed PASS relies on the checkpoint's lines: one edited to clear its failures does not
    verify (HMAC under this user's key), so its block is computed again and the verdict stays FAIL.
    A coarser grid than the example's keeps it quick (40 checkpointed blocks instead of 478)."""
    model, manifest = build_linear(tmp_path, k_gain=0.6, grid=COARSE)
    ckpt, report = tmp_path / "run.ckpt", tmp_path / "r.json"
    args = [
        str(model),
        str(manifest),
        "--workers",
        "1",
        "--all-checks",
        "--checkpoint",
        str(ckpt),
        "--json",
        str(report),
    ]
    assert CliRunner().invoke(main, args).exit_code == 1
    first = without_meta(report)
    lines = ckpt.read_text().splitlines()
    forged, changed = [], 0
    for line in lines[1:]:
        entry = json.loads(line)
        before = json.dumps(entry, sort_keys=True)
        for name in ("b_domain", "c_output", "d_relation"):
            entry["result"][name].update(failed=0, violated=0, worst={})
        changed += json.dumps(entry, sort_keys=True) != before
        forged.append(json.dumps(entry))
    ckpt.write_text("\n".join([lines[0], *forged]) + "\n")
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "did not verify" in res.output
    assert without_meta(report) == first
    meta = json.loads(report.read_text())["meta"]["backend"]
    assert changed and meta["rejected_lines"] == changed and meta["resumed_blocks"] == len(forged) - changed


@pytest.mark.parametrize("module", ["certifier.cli", "trainer.cli"])
def test_blas_defaults_to_one_thread(module):
    """Busy 2-core machines oversubscribe with BLAS's default threads; the commands default to one
    (a user's own setting is kept)."""
    code = f"import os, {module}; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"
    env = {k: v for k, v in ENV.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.stdout.split() == ["1", "1"], out.stderr
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.stdout.split()[0] == "2"


def test_the_declared_python_is_the_one_the_code_needs():
    """pyproject says 3.10+, the README too, and the trainer's TOML parser has its 3.10 fallback."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.10"
    assert any(d.startswith("tomli") and "python_version < '3.11'" in d for d in meta["optional-dependencies"]["train"])
    assert "Python 3.10+" in (ROOT / "README.md").read_text()
    assert "import tomli as tomllib" in (ROOT / "trainer" / "config.py").read_text()


def test_the_calibration_blocks_spread_over_the_cover():
    """C3 times block 0 and blocks spread evenly to the last before choosing the workers: a cover whose
    work sits in a few middle blocks (relation coordinates) is seen, where block 0 alone takes no time."""
    from certifier.run.engine import CALIBRATION_BLOCKS, calibration_blocks

    assert calibration_blocks(0) == [] and calibration_blocks(1) == [0] and calibration_blocks(2) == [0, 1]
    assert calibration_blocks(5) == [0, 1, 2, 3, 4]
    many = calibration_blocks(1720)
    assert len(many) == CALIBRATION_BLOCKS and many[0] == 0 and many[-1] == 1719
    gaps = np.diff(many)
    assert gaps.max() - gaps.min() <= 1  # evenly spread


def test_the_estimate_is_of_the_blocks_left(monkeypatch):
    import certifier.run.engine as E

    class P:  # C2 has no rows: its estimate is 0
        pass

    monkeypatch.setattr(E.os, "cpu_count", lambda: 4)
    cost = {"initial_pairs": 0}
    blocks = [(i, i + 1) for i in range(100)]
    workers, est, c2 = E.estimate(P(), cost, blocks, E.Options(), 0.5, remaining=92)
    assert (workers, est, c2) == (4, 0.5 * 92 / 4, 0.0)
    workers, est, _ = E.estimate(P(), cost, blocks, E.Options(), 1e-4, remaining=92)
    assert workers == 1 and est == pytest.approx(1e-4 * 92)  # a pool would not pay
    workers, _, _ = E.estimate(P(), cost, blocks, E.Options(workers=3), 1e-4, remaining=92)
    assert workers == 3  # asked for


def test_c2s_estimate_is_its_first_blocks_rate_on_the_workers_it_will_get():
    """C2's part of the estimate is its first block's time for every block, the blocks after the first
    spread over the workers they will run on (a pool only where they take parallel_min_seconds or more
    at that rate); it was z alone on one chunk, 10 times low on the double pendulum."""
    import certifier.run.engine as E

    blocks = [(i, i + 1) for i in range(16)]
    long, short = E.C2Start(blocks, object(), 2.0, 2), E.C2Start(blocks, object(), 0.1, 2)
    opts = E.Options(parallel_min_seconds=3.0)
    assert long.rest_on_workers(opts) == 2 and long.estimate(opts) == 2.0 + 2.0 * 15 / 2
    assert short.rest_on_workers(opts) == 1 and short.estimate(opts) == pytest.approx(0.1 * 16)
    alone = E.C2Start(blocks, object(), 2.0, 1)
    assert alone.rest_on_workers(opts) == 1 and alone.estimate(opts) == 2.0 * 16
    cost = {"initial_pairs": 10**9}  # the z-alone estimate would need p: not used when C2 has blocks
    assert E.estimate(None, cost, [(0, 1)] * 3, E.Options(workers=1), 0.5, 2, long)[2] == long.estimate(E.Options())


@pytest.mark.slow  # two runs, one with a pool
def test_c3_that_outruns_its_estimate_in_process_goes_to_a_pool(tmp_path, monkeypatch):
    """The estimate chose this process (here: forced), C3 runs past parallel_min_seconds (here 0) with
    blocks left: the rest run on a pool of every core, it is said, and the report is the in-process one."""
    import certifier.run.engine as E
    from certifier.load import load
    from certifier.report import build_report

    monkeypatch.setattr(E.os, "cpu_count", lambda: 2)
    paths = build_linear(tmp_path, grid=dict(COARSE, min_state_step=0.02, min_input_step=0.02))
    alone = E.run(load(*paths), E.Options(workers=1, chunk_size=300))
    real = E.estimate
    monkeypatch.setattr(E, "estimate", lambda *a, **k: (1, *real(*a, **k)[1:]))
    said: list[str] = []
    spilled = E.run(load(*paths), E.Options(chunk_size=300, parallel_min_seconds=0.0), say=said.append)
    assert spilled.backend["backend"] == "local" and spilled.backend["workers"] == 2
    assert any("blocks left run on 2 workers" in s for s in said), said
    assert alone.backend["backend"] == "in-process"

    def stable(out):
        doc = build_report(load(*paths), out, {})
        doc.pop("meta")
        return doc

    assert stable(spilled) == stable(alone)


def test_a_run_stopped_in_c2_says_how_to_resume(tmp_path, monkeypatch):
    """C3's calibration blocks are saved before C2 runs: Ctrl-C in C2 (or in C3) says how many and how to
    resume (it used to say so only inside C3's loops: a stop in C2 lost the hint)."""
    import certifier.run.engine as E
    from certifier.load import load

    def stop(*args, **kwargs):
        raise KeyboardInterrupt()

    monkeypatch.setattr(E, "initial_step", stop)
    ckpt = tmp_path / "run.ckpt"
    paths = build_linear(tmp_path, grid=COARSE)
    with pytest.raises(KeyboardInterrupt, match=r"blocks are saved in .*run.ckpt; rerun the same command to resume"):
        E.run(load(*paths), E.Options(workers=1, chunk_size=250, checkpoint=str(ckpt)))
    assert len(ckpt.read_text().splitlines()) > 1  # the header and the calibration blocks
