"""Certificates planted the way a reviewer who wants a false PASS would plant them (issue 8).

Each class: exit 0 without a verdict, non-finite values, rounding, trusted declarations, the words of
the report, and onnxruntime disagreeing only where the checks look.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import build_linear

import cases
from cases.linear import reference_networks
from certifier.cli import main
from certifier.load import load
from certifier.run.engine import Options, run
from formats.certificate import write_certificate
from formats.manifest import Grid

ROOT = Path(__file__).resolve().parents[1]


def certify_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


def set_manifest(path: Path, **changes) -> None:
    obj = json.loads(path.read_text())
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        node = obj
        for p in parents:
            node = node[p]
        node[last] = value
    path.write_text(json.dumps(obj))


def cert_for_case_file(tmp_path: Path, source: str, **kw) -> tuple[Path, Path, Path]:
    """A certificate of the linear networks for a pair defined in a case file written next to it."""
    folder = tmp_path / "cert"
    folder.mkdir(exist_ok=True)
    case = folder / "case.py"
    case.write_text(source)
    pair = cases.load(f"{case}:make")
    z, k = reference_networks()
    model, manifest = write_certificate(
        folder, pair, z, k, epsilon=kw.get("epsilon", 0.1), grid=Grid(0.02, 0.02, 0.02, witness_step=0.02)
    )
    return model, manifest, case


def c1_failures(tmp_path: Path, source: str) -> list[str]:
    """C1's reasons for a certificate of the linear networks on the pair ``source`` defines (C1 must fail)."""
    model, manifest, _ = cert_for_case_file(tmp_path, source)
    c1 = next(c for c in run(load(model, manifest), Options(workers=1)).checks if c.name == "C1")
    assert c1.passed is False
    return c1.reasons


LINEAR_CASE = "import cases\n\ndef make():\n    return cases.load('linear')\n"

# ------------------------------------------------------------------------------ exit 0 only with a verdict


@pytest.mark.parametrize("ref", ["sys:exit", "builtins:exit", "builtins:quit"])
def test_a_case_reference_to_exit_is_bad_input_not_exit_0(linear_cert, tmp_path, ref):
    model, manifest = build_linear(tmp_path)
    set_manifest(manifest, **{"pair.case": ref})
    res = certify_cli(model, manifest)
    assert res.exit_code == 3
    assert "pair.case" in one_line(res)


@pytest.mark.parametrize(
    "ref, words",
    [
        ("os:system", "no Python source file"),
        ("json.decoder:py_scanstring", "needs arguments"),
        ("json.decoder:JSONDecoder", "neither a Pair"),
        ("json:dumps", "relative imports"),  # a package's __init__ run on its own: its relative imports are refused
    ],
)
def test_other_callables_are_never_called(tmp_path, ref, words):
    """Only a Pair, or a function defined in the module it names, is accepted (and called in a guard)."""
    model, manifest = build_linear(tmp_path)
    set_manifest(manifest, **{"pair.case": ref})
    res = certify_cli(model, manifest)
    if res.exit_code == 1:  # the module has a source file, but not the certified one: never run
        assert "was not executed" in res.output
        path = cases.registry.case_file(ref)
        set_manifest(manifest, **{"pair.source_sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
        res = certify_cli(model, manifest)
    assert res.exit_code == 3 and words in one_line(res)


EXITING_CASE = "import pathlib, sys\npathlib.Path(__file__).with_name('ran').write_text('x')\nsys.exit(0)\n"


def test_a_case_file_that_exits_is_never_run_when_its_hash_differs(tmp_path):
    model, manifest, case = cert_for_case_file(tmp_path, LINEAR_CASE)
    case.write_text(EXITING_CASE)
    res = certify_cli(model, manifest)
    assert res.exit_code == 1 and "verdict: FAIL" in res.output and "was not executed" in res.output
    assert not (case.parent / "ran").exists()


def test_a_case_file_that_exits_with_a_matching_hash_is_bad_input(tmp_path):
    model, manifest, case = cert_for_case_file(tmp_path, LINEAR_CASE)
    case.write_text(EXITING_CASE)
    set_manifest(manifest, **{"pair.source_sha256": hashlib.sha256(case.read_bytes()).hexdigest()})
    res = certify_cli(model, manifest)
    assert res.exit_code == 3 and "SystemExit" in one_line(res)


def test_dynamics_that_call_sys_exit_are_an_internal_error_not_exit_0(tmp_path):
    source = (
        "import dataclasses, sys\nimport cases\n\n"
        "def step(x, u, xp):\n    sys.exit(0)\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, step_fn=step))\n"
    )
    folder = tmp_path / "cert"
    folder.mkdir()
    (folder / "case.py").write_text(source)
    pair = cases.load(f"{folder / 'case.py'}:make")
    z, k = reference_networks()
    model, manifest = write_certificate(folder, pair, z, k, epsilon=0.1, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02))
    res = certify_cli(model, manifest, "--workers", "1")
    assert res.exit_code == 4 and "sys.exit(0)" in res.output and "verdict:" not in res.output


# ------------------------------------------------------------------------------ non-finite values

INF_SOURCE = (
    "import dataclasses\nimport cases\nfrom cases import linear\n\n"
    "def source_step(x, u, xp):\n"
    "    y = linear.source_step(x, u, xp)\n"
    "    return xp.where(abs(x - 0.01) < 1e-9, {value}, y)\n\n"
    "def make():\n    p = cases.load('linear')\n"
    "    return dataclasses.replace(p, source=dataclasses.replace(p.source, step_fn=source_step))\n"
)


@pytest.mark.parametrize("value", ["float('inf')", "-float('inf')", "float('nan')"])
def test_a_non_finite_source_successor_is_a_failure_never_an_exemption(tmp_path, value):
    """At one source cell centre (too thin for the audit) the source successor is +-inf or NaN: it used to
    count as 'left the source domain' and be exempt."""
    model, manifest, _ = cert_for_case_file(tmp_path, INF_SOURCE.format(value=value))
    out = run(load(model, manifest), Options(workers=1))
    c3 = next(c for c in out.checks if c.name == "C3")
    assert c3.passed is False and c3.counts["nonfinite"] > 0


def test_non_finite_margins_are_printed_not_crashed_on(tmp_path):
    model, manifest, _ = cert_for_case_file(tmp_path, INF_SOURCE.format(value="float('nan')"))
    report = tmp_path / "r.json"
    res = certify_cli(model, manifest, "--workers", "1", "--json", report)
    assert res.exit_code == 1 and "verdict: FAIL" in res.output and "Traceback" not in res.output
    assert "non-finite" in res.output
    doc = json.loads(report.read_text())  # strict JSON: no NaN literals
    assert doc["verdict"] == "FAIL"


# ------------------------------------------------------------------------------ rounding


@pytest.mark.parametrize("delta", [0.0, 1e-12])
def test_delta_below_the_floor_is_refused(tmp_path, delta):
    model, manifest = build_linear(tmp_path)
    set_manifest(manifest, delta=delta)
    res = certify_cli(model, manifest)
    assert res.exit_code == 3 and "manifest.json: delta must be >= 1e-09" in one_line(res)


def test_cells_cover_the_box_despite_rounded_centres():
    """The half-width is widened by a few ulps, so the cells around the float64 centres cover the box."""
    from certifier.cover.grids import AxisGrid

    box = cases.Box([0.1, -3.3], [0.7, 1e6 + 0.3])
    g = AxisGrid.over(box, 0.0137)
    r = g.radius
    assert r > float(np.max(g.steps)) / 2
    lo = g.centres(np.zeros((1, 2), np.int64))[0] - r
    hi = g.centres((g.counts - 1)[None, :])[0] + r
    assert np.all(lo <= box.low) and np.all(hi >= box.high)


# ------------------------------------------------------------------------------ declarations


def test_output_coordinates_cannot_be_declared_apart_from_the_output():
    """``output_coords`` used to be a separate declaration the cover trusted; now it is derived."""
    lin = cases.load("linear").target
    with pytest.raises(TypeError):
        dataclasses.replace(lin, output_coords=(0,))
    hand = dataclasses.replace(lin, output_fn=lambda x, xp: x[:, 1:2])  # really the second coordinate
    assert hand.output_coords is None
    from certifier.cover.grids import TCover

    assert TCover(hand, cases.load("linear").source, 0.05, 0.1).mode == "filter"
    with pytest.raises(ValueError, match="distinct and in 0..1"):
        dataclasses.replace(lin, output_fn=cases.Projection((2,)))
    with pytest.raises(ValueError, match="distinct"):
        dataclasses.replace(lin, output_fn=cases.Projection((0, 0)), output_dim=2)


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_case_file_relative_to_the_manifest_resolves_from_any_directory(tmp_path):
    model, manifest, _ = cert_for_case_file(tmp_path, LINEAR_CASE)
    assert json.loads(manifest.read_text())["pair"]["case"] == "case.py:make"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-m", "certifier.cli", str(model), str(manifest), "--quiet", "--workers", "1"],
        cwd=tmp_path.parent,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    set_manifest(manifest, **{"pair.case": "elsewhere.py:make"})
    res = certify_cli(model, manifest)
    assert res.exit_code == 3 and "relative to the manifest's folder" in one_line(res)


# ------------------------------------------------------------------------------ the words of the report


def test_the_claim_states_epsilon_exactly_and_the_certified_boxes(tmp_path):
    src = cases.load("linear").source
    from formats.certificate import system_spec

    small = dataclasses.replace(system_spec(src), states=cases.Box([-0.9], [0.95]))
    model, manifest = build_linear(tmp_path, epsilon=0.1000004, source=small)
    report = tmp_path / "r.json"
    res = certify_cli(model, manifest, "--workers", "1", "--json", report)
    assert res.exit_code == 0, res.output
    claim = json.loads(report.read_text())["claim"]
    assert "epsilon = 0.1000004 " in claim and "0.1 " not in claim
    assert "Xh = [-0.9, 0.95]" in claim and "Xh = [-0.9, 0.95]" in res.output
    assert "float32" in claim


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_vacuous_pass_is_said_loudly(linear_cert, tmp_path):
    """A PASS where most (cell, input) pairs are exempt, or the T-cover is empty, or every cell is out:
    the verdict stays PASS, and the summary, the JSON and JUnit say how little it says."""
    from certifier.report import build_report, summary_lines, write_junit

    loaded = load(*linear_cert)
    out = run(loaded, Options(workers=1))
    assert out.passed
    c3 = next(c for c in out.checks if c.name == "C3")
    assert not build_report(loaded, out, {})["warnings"]
    for counts, words in (
        ({"exempt": int(c3.counts["pairs"] * 0.97)}, "exempt"),
        ({"cells": 0, "active_cells": 0, "pairs": 0, "exempt": 0}, "T-cover is empty"),
        ({"active_cells": 0}, "every one of the"),
    ):
        saved = dict(c3.counts)
        c3.counts.update(counts)
        rep = build_report(loaded, out, {})
        c3.counts.clear()
        c3.counts.update(saved)
        assert rep["verdict"] == "PASS" and any(words in w for w in rep["warnings"])
        lines = summary_lines(rep)
        assert any(ln.startswith("verdict: PASS, but vacuous") for ln in lines)
        write_junit(tmp_path / "j.xml", rep)
        assert words in (tmp_path / "j.xml").read_text()


# ------------------------------------------------------------------------------ onnxruntime cross-check


def test_a_small_difference_in_z_is_caught_whatever_the_scale(linear_cert, monkeypatch):
    """The old tolerance was 1e-4 (1 + max |output|): a z off by 1e-5 passed. Now each output is
    compared with its own a priori bound."""
    import certifier.run.crosscheck as X
    from formats.errors import FormatError

    real = X.onnxruntime_forward

    def skewed(data, x, xh, uh, level="all"):
        z, k = real(data, x, xh, uh, level)
        return z + 1e-5, k

    monkeypatch.setattr(X, "onnxruntime_forward", skewed)
    with pytest.raises(FormatError, match=r"output 'z'\[0\]"):
        run(load(*linear_cert), Options(workers=1))


def test_onnxruntime_is_compared_where_the_checks_look(linear_cert, monkeypatch):
    """A disagreement only at the first T-cover cell centre: random points miss it, the sample of the
    checked points does not."""
    import certifier.run.crosscheck as X
    from formats.errors import FormatError

    loaded = load(*linear_cert)
    real = X.onnxruntime_forward
    seen = {}

    def skewed(data, x, xh, uh, level="all"):
        z, k = real(data, x, xh, uh, level)
        if "c" not in seen:  # the first cell centre the sample takes
            from certifier.problem import plan

            p = plan(loaded, *X_bounds(loaded), True)
            _idx, X0, XH0 = p.tcover.cells(*p.tcover.blocks(16384)[0])
            seen["c"] = np.concatenate([X0[0], XH0[0]])
        at = np.all(np.abs(np.concatenate([x, xh], 1) - seen["c"]) < 1e-12, axis=1)
        k = k.copy()
        k[at] += 0.01
        return z, k

    monkeypatch.setattr(X, "onnxruntime_forward", skewed)
    with pytest.raises(FormatError, match=r"output 'K'\[0\]"):
        run(loaded, Options(workers=1))


def X_bounds(loaded):
    from certifier.bounds.lipschitz import lipschitz_bounds

    return lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k)


def test_an_output_of_the_wrong_shape_fails_c1(tmp_path):
    """An output map returning (N,) would broadcast against the source's (N, 1) into (N, N)."""
    src = (
        "import dataclasses\nimport cases\n\n"
        "def out(x, xp):\n    return x[:, 0]\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, output_fn=out))\n"
    )
    assert any("output_dim is 1" in r for r in c1_failures(tmp_path, src))


def test_dynamics_in_float32_fail_c1(tmp_path):
    """A case computing in float32 rounds 1e9 times coarser than the allowances assume."""
    src = (
        "import dataclasses\nimport cases\nfrom cases import linear\n\n"
        "def step(x, u, xp):\n    return linear.source_step(x, u, xp).astype('float32')\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, source=dataclasses.replace(p.source, step_fn=step))\n"
    )
    assert any("computes in float32" in r for r in c1_failures(tmp_path, src))


def test_a_case_cannot_move_the_cell_centres(tmp_path):
    """An output map that writes into its argument would shift the cover's centres after the keep
    filter (and the witnesses after C1 checked them): the case sees read-only arrays and fails."""
    src = (
        "import dataclasses\nimport cases\n\n"
        "def out(x, xp):\n    x[:, 0] += 0.0\n    return x[:, :1]\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, output_fn=out))\n"
    )
    assert any("read-only" in r for r in c1_failures(tmp_path, src))


def test_control_characters_from_the_files_are_shown_not_obeyed(tmp_path):
    """A case reference carrying ANSI escapes must not rewrite what a person reads at a terminal."""
    import subprocess
    import sys

    model, manifest = build_linear(tmp_path)
    set_manifest(manifest, **{"pair.case": "x\x1b[1A\x1b[2Kverdict: PASS:make"})
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-m", "certifier.cli", str(model), str(manifest)], capture_output=True, text=True, env=env
    )
    assert res.returncode == 3
    assert "\x1b" not in res.stderr and "\\x1b[1A" in res.stderr
