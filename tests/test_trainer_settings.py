"""Issue 18: settings from the case, the budget, the source box, the linear guess, reproducibility record."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cases  # noqa: E402
from certifier.bounds.lipschitz import lipschitz_bounds  # noqa: E402
from formats.errors import FormatError  # noqa: E402
from trainer.config import SettingError, load_config  # noqa: E402
from trainer.guess import linear_guess  # noqa: E402
from trainer.nets import PolytopeZ  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAIR_A = str(ROOT / "examples" / "pair_a.py")


MATCHED = """
from cases.system import Box, Lipschitz, Pair, System, projection


def make(constants="sound"):
    src = System("integrator", Box([-0.5], [0.5]), Box([-0.25], [0.25]), Box([-0.5], [0.5]),
                 lambda x, u, xp: x + 0.1 * u, projection((0,)), Lipschitz(1.0, 0.1, 1.0), 1)
    tgt = System("lag", Box([-0.7], [0.7]), Box([-0.25], [0.25]), Box([-3.0], [3.0]),
                 lambda x, u, xp: 0.9 * x + 0.2 * u, projection((0,)), Lipschitz(0.9, 0.2, 1.0), 1)
    return Pair("matched", src, tgt, lambda x, xp: -x, source_file=__file__,
                defaults={"epsilon": 0.1, "state_step": 0.005, "input_step": 0.01, "initial_step": 0.005})
"""


def _matched(tmp_path) -> str:
    """A 1-D pair whose linearisation matches exactly (x' = 0.9 x + 0.2 u simulating xh' = xh + 0.1 uh)."""
    f = tmp_path / "matched.py"
    f.write_text(MATCHED)
    return str(f)


def _cli(args):
    from click.testing import CliRunner

    from trainer.cli import main

    return CliRunner().invoke(main, args)


def test_the_cases_defaults_are_the_settings_and_flags_and_files_override_them(tmp_path):
    cfg = load_config("pendulum", None, "default", {})
    d = cases.load("pendulum").defaults
    assert (cfg.epsilon, cfg.state_step, cfg.min_state_step) == (d["epsilon"], d["state_step"], d["min_state_step"])
    assert cfg.sources["epsilon"] == "case" and cfg.sources["min_input_step"] == "case"
    f = tmp_path / "t.toml"
    f.write_text("state_step = 0.025\n")
    cfg = load_config("pendulum", str(f), "default", {"epsilon": 0.04})
    assert cfg.state_step == 0.025 and cfg.sources["state_step"] == "file"
    assert cfg.epsilon == 0.04 and cfg.sources["epsilon"] == "flag"
    assert cfg.min_state_step == d["min_state_step"]
    pa = load_config(PAIR_A, None, "default", {})
    assert (pa.epsilon, pa.state_step, pa.input_step, pa.min_input_step) == (0.1, 0.05, 0.1, 0.1 / 16)


def test_an_unknown_setting_in_a_case_is_refused_with_one_line(tmp_path):
    src = Path(PAIR_A).read_text().replace('"epsilon": 0.1,', '"epsilon": 0.1, "epsilonn": 0.2,')
    case = tmp_path / "bad_case.py"
    case.write_text(src)
    with pytest.raises(FormatError, match="bad_case.py: defaults.epsilonn is not a training setting"):
        load_config(str(case), None, "default", {})
    res = _cli([str(case), "--out", str(tmp_path / "o")])
    assert res.exit_code == 3, res.output
    assert res.output.strip().splitlines() == [
        "nsr-train: bad input: bad_case.py: defaults.epsilonn is not a training setting"
    ]
    assert not (tmp_path / "o" / "manifest.json").exists()


def test_source_box_parsing_and_bounds():
    cfg = load_config("pendulum", None, "default", {"source_box": "0.2"})
    assert cfg.source_box == [[-0.2, 0.2], [-0.2, 0.2]] and cfg.sources["source_box"] == "flag"
    cfg = load_config("pendulum", None, "default", {"source_box": "-0.1:0.2,-0.3:0.3"})
    assert cfg.source_box == [[-0.1, 0.2], [-0.3, 0.3]]
    with pytest.raises(FormatError, match="source_box"):
        load_config("pendulum", None, "default", {"source_box": "wide"})
    from trainer.train import narrowed

    src = cases.load("pendulum").source
    s = narrowed(src, [[-0.1, 0.1], [-0.1, 0.1]])
    assert s.states.high.tolist() == [0.1, 0.1] and s.initial.high.tolist() == [0.1, 0.1]  # X0 cut to the box
    with pytest.raises(SettingError, match="not inside the case's source box"):
        narrowed(src, [[-0.6, 0.6], [-0.1, 0.1]])


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_the_manifest_names_the_smaller_source_box_and_records_how_to_reproduce(tmp_path):
    res = _cli(["linear", "--out", str(tmp_path), "--source-box", "0.5", "--max-rounds", "1", "-q"])
    assert res.exit_code in (0, 1), res.output
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["systems"]["source"]["states"] == {"low": [-0.5], "high": [0.5]}
    tb = m["training"]
    assert tb["seed"] == 0 and tb["torch"] == torch.__version__ and tb["torch_threads"] == 1 and tb["cpu"]
    assert tb["config_sources"]["source_box"] == "flag"


def test_exit_code_says_whether_the_in_process_check_passed(tmp_path):
    """A matched pair: the Girard-Pappas guess certifies at once (exit 0, and nsr-certify agrees); linear
    with random weights and one short round does not (exit 1, the best attempt still written)."""
    from click.testing import CliRunner

    from certifier.cli import main as certify

    res = _cli([_matched(tmp_path), "--out", str(tmp_path / "g"), "--max-rounds", "1"])
    assert res.exit_code == 0, res.output
    assert "linear (Girard-Pappas) guess" in res.output
    out = CliRunner().invoke(certify, [str(tmp_path / "g" / "model.onnx"), str(tmp_path / "g" / "manifest.json")])
    assert out.exit_code == 0 and "verdict: PASS" in out.output, out.output
    res = _cli(
        ["linear", "--out", str(tmp_path / "r"), "--init", "random", "--max-rounds", "1", "--config", _tiny(tmp_path)]
    )
    assert res.exit_code == 1, res.output
    assert (tmp_path / "r" / "manifest.json").is_file() and (tmp_path / "r" / "checkpoint.pt").is_file()
    assert "did not pass" in res.output and "C3 (" in res.output or "C2 (" in res.output


def _tiny(tmp_path) -> str:
    f = tmp_path / "tiny.toml"
    f.write_text("round_every = 5\n")
    return str(f)


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_the_budget_bounds_the_whole_run_checks_included(tmp_path):
    """Pair A's adaptive round takes minutes; a 0.15-minute budget cuts it, and the run still writes the
    best attempt and a checkpoint, and exits 1 (the cut round is not a pass)."""
    t = time.perf_counter()
    res = _cli(
        [
            PAIR_A,
            "--out",
            str(tmp_path),
            "--max-minutes",
            "0.15",
            "--source-box",
            "0.5",
            "--target-box",
            "-0.7:0.7,-1.5:1.5",
        ]
    )
    wall = time.perf_counter() - t
    assert res.exit_code == 1, res.output
    assert wall < 0.15 * 60 + 15, (wall, res.output)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["training"]["best_round"]["complete"] is False
    assert (tmp_path / "checkpoint.pt").is_file()
    assert "cut by the budget" in res.output


@pytest.mark.parametrize(
    "sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")], ids=["INT", "TERM"]
)
@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_stop_signal_writes_the_best_attempt_and_a_checkpoint(tmp_path, sig, code, word):
    """Ctrl-C, or SIGTERM (a CI job's timeout): the best attempt and a checkpoint are written, and the
    exit code says which signal stopped the run."""
    # unbuffered: the signal comes right after round 1's line, not when a pipe buffer fills rounds later
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "trainer.cli",
            "linear",
            "--out",
            str(tmp_path),
            "--init",
            "random",
            "--config",
            _tiny(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=ROOT,
        # as from a terminal: SIGINT handled (a process that inherits it ignored keeps ignoring it)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("round 1:"):
            proc.send_signal(sig)
            break
    # The rest through the same file object (communicate() reads the pipe itself and would drop what the
    # loop above had already buffered: the lines right after round 1's, when they came in the same read).
    watchdog = threading.Timer(60, proc.kill)
    watchdog.start()
    try:
        rest = proc.stdout.read()
        proc.wait()
    finally:
        watchdog.cancel()
    if proc.returncode == -signal.SIGKILL:
        raise AssertionError(f"nsr-train went on after {sig!r}:\n" + "".join(lines) + rest)
    out = "".join(lines) + rest
    assert proc.returncode == code, out
    assert f"{word}: writing the best attempt" in out
    assert (tmp_path / "manifest.json").is_file() and (tmp_path / "checkpoint.pt").is_file()
    assert json.loads((tmp_path / "manifest.json").read_text())["training"]["interrupted"] is True


def test_the_linear_guess_is_the_hand_written_pendulum_certificate():
    from cases.pendulum import interface_gains, reference_networks

    pair = cases.load("pendulum")
    g = linear_guess(pair.target, pair.source, 0.05)
    np.testing.assert_allclose(g.gains[0], interface_gains()[0], rtol=1e-6, atol=1e-9)
    z = PolytopeZ(g.faces, g.bounds, ("x", "x_hat"))
    zr, _ = reference_networks()
    v = np.random.default_rng(0).uniform(-0.6, 0.6, (2000, 4))
    np.testing.assert_allclose(z.export().forward(v), zr.forward(v), atol=1e-9)
    assert g.residual < 1e-9


def test_the_linear_guess_for_pair_a_is_the_issues_interface_and_relation():
    pair = cases.load(PAIR_A)
    g = linear_guess(pair.target, pair.source, 0.1)
    # u = (uh + 0.3 v - 50 e - 15 e_w) / 1.2 on (p, v, ph, vh, uh)
    np.testing.assert_allclose(1.2 * g.gains[0], [-50, -14.7, 50, 15, 1], atol=1e-6)
    np.testing.assert_allclose(sorted(g.bounds), [0.05, 0.1, 0.5], atol=1e-9)  # |s|, |e|, |e_w|


@pytest.mark.parametrize("faces", [1, 2, 3, 5])
def test_polytope_z_exports_exactly_and_its_bound_is_the_certifiers(faces):
    rng = np.random.default_rng(faces)
    z = PolytopeZ(rng.normal(size=(faces, 4)), rng.uniform(0.1, 1, faces), ("x", "x_hat"))
    v = rng.uniform(-1, 1, (500, 4))
    want = np.min(z.b.detach().numpy() - np.abs(v @ z.G.detach().numpy().T), axis=1)
    np.testing.assert_allclose(z.export().forward(v)[:, 0], want, atol=1e-12)
    ours = float(z.lipschitz_bound().detach())
    assert ours == pytest.approx(lipschitz_bounds(z.export()).abs_product, rel=1e-8)


def test_collapse_is_detected_and_restarts_from_another_guess(tmp_path):
    from trainer.train import RoundResult, Trainer

    case = _matched(tmp_path)
    tr = Trainer(load_config(case, None, "default", {}), cases.load(case))
    lam0 = tr.guess.lam

    def rr(frac_fail, LK):
        return RoundResult(0, 0.0, False, 0, frac_fail, 1000, True, 1.0, LK)

    tr.history = [rr(10, 1.0)]
    assert tr.collapsed() is None
    tr.history = [rr(10, 1e-5)]
    assert "nearly constant" in tr.collapsed()
    tr.history = [rr(10, 1.0)] * 3
    assert "stayed" in tr.collapsed()
    tr.history = [rr(10, 1.0), rr(5, 1.0), rr(1, 1.0)]
    assert tr.collapsed() is None
    tr.history = [rr(10, 1e-5)]
    tr.restart()
    assert tr.guess.lam != lam0 and tr.collapsed() is None  # counted from the restart


def test_advice_names_the_failing_check_and_the_setting():
    from trainer.train import RoundResult, Trainer, advice

    tr = Trainer(load_config("linear", None, "default", {}), cases.load("linear"))
    r = RoundResult(
        0, 0.0, False, 0, 7, 100, True, 1.0, 1.0, sub_failed={"b_domain": 0, "c_output": 7, "d_relation": 2}
    )
    line = advice(tr, r)
    assert "7 pairs fail C3 (c)" in line and "dominant root-cell term" in line
    assert tr.cfg.min_state_step is None  # uniform cells: the minimum steps are to be set, not shrunk
    assert "set min_state_step and min_input_step" in line and "shrink" not in line
    adaptive = Trainer(
        load_config("linear", None, "default", {"min_state_step": 0.005, "min_input_step": 0.005}), cases.load("linear")
    )
    assert "shrink min_state_step / min_input_step" in advice(adaptive, r)
    r = RoundResult(0, 0.0, False, 3, 0, 100, True, 1.0, 1.0)
    assert "initial_step" in advice(tr, r)


def test_a_target_input_box_too_small_for_the_guess_is_said_at_the_start():
    """A new user's double integrator with U = [-5, 5] trained for minutes on an interface its clamp cut
    (the guess asked for |u| up to 8 on its relation) with nothing pointing at U; the mass-spring-damper
    of examples/ on U = [-4, 4] shows the same. The trainer says so at the start, naming U; on U = [-10, 10],
    as shipped, it says nothing."""
    import dataclasses

    from cases.system import Box
    from trainer.train import Trainer

    cfg = load_config(str(ROOT / "examples" / "pair_msd.py"), None, "default", {})
    pair = cases.load(cfg.case, cfg.constants)
    assert Trainer(cfg, pair).guess_saturation() is None
    narrow = dataclasses.replace(pair, target=dataclasses.replace(pair.target, inputs=Box([-4.0], [4.0])))
    line = Trainer(cfg, narrow).guess_saturation()
    assert line is not None and "U = [[-4.0, 4.0]]" in line and "K's clamp saturates" in line


def test_a_round_cut_by_the_budget_says_its_share_is_of_the_pairs_it_checked():
    """A cut round's '100% pass' is of the few pairs it reached, not of the cover (a new user read it as a
    pass that nsr-certify then failed): the line says how many pairs it checked."""
    from trainer.cli import round_line
    from trainer.train import RoundResult

    full = RoundResult(3, 1.0, False, 0, 0, 1_000_000, True, 1.0, 1.0)
    cut = RoundResult(3, 1.0, False, 0, 0, 1_381, True, 1.0, 1.0, complete=False)
    assert "100.000% of (cell, input) pairs pass" in round_line(1, full, {"phase": "fit"}, 2.0)
    line = round_line(1, cut, {"phase": "fit"}, 2.0)
    assert "100.000% of the 1,381 (cell, input) pairs checked before the budget cut the round pass" in line
    none = RoundResult(3, 1.0, False, 0, 0, 0, True, 1.0, 1.0, complete=False)  # cut before any pair
    assert "no (cell, input) pair checked before the budget cut the round" in round_line(1, none, {}, 2.0)
    assert none.fraction_passing == 0.0 and none.score > cut.score  # never the best attempt over a checked round
    empty = RoundResult(3, 1.0, False, 0, 0, 0, True, 1.0, 1.0)  # a complete round with no pair (all out)
    assert empty.fraction_passing == 1.0


# The issue-18 pairs end to end (nsr-train CASE --out D, then nsr-certify) take 20-30 minutes each on 2 cores:
# a benchmark, not a test: python benchmarks/train_pairs.py pendulum (docs/reproduction.md section 8).


def test_a_stop_whose_exception_was_lost_still_stops_the_run(tmp_path):
    """Python drops an exception a signal handler raises while a __del__ or weakref callback runs. The
    handler also records the stop (formats.errors), and the training and round loops raise it between
    their steps: a Ctrl-C lost that way still ends the run with the best attempt kept."""
    import formats.errors as E
    from trainer.train import train

    cfg = load_config("linear", None, "default", {"max_rounds": 3, "round_every": 5, "init": "random"})
    E._STOP[:] = [KeyboardInterrupt]  # as if the handler ran and its exception was dropped
    try:
        t = time.perf_counter()
        tr = train(cfg, cases.load("linear"))
    finally:
        E._STOP.clear()
    assert tr.interrupted and not tr.history and time.perf_counter() - t < 30
