"""Bad or awkward input that used to crash (exit 4) or print two lines (issue 16, item 6).

* a state box of width 0 in a coordinate the output projects (the cover divided by the width): a
  degenerate but valid box, certified like any other (the filtered cover always took it);
* a Gemm of width 0 in z or K (C0 took the max of an empty array): refused by the model reader;
* a projection-cover block holding no cell (random awkward grids): handled, and no cell is lost;
* a node name with a newline (a second stderr line reading "verdict: PASS"): shown as \\x0a;
* a manifest nested 100,000 deep (json's RecursionError) and a case path too long for the file system
  (OSError from the lookup): bad input naming the file or the case, not internal errors (helper-19).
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
import onnx
import pytest
from click.testing import CliRunner
from conftest import build_linear
from onnx import helper

import cases
from cases.linear import reference_networks
from certifier.cli import main
from certifier.cover.grids import TCover
from formats.certificate import system_spec, write_certificate
from formats.manifest import Grid
from formats.model import build_model
from formats.network import mlp

ROOT = Path(__file__).resolve().parents[1]


def one_line(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


def a_verdict(res) -> None:
    """Exit 0 or 1 with a verdict line, nothing crashed."""
    assert res.exit_code in (0, 1) and "Traceback" not in res.output, res.output
    assert any(ln.startswith("verdict: ") for ln in res.output.splitlines()), res.output


def kept(tc: TCover, chunk: int) -> tuple[np.ndarray, int]:
    """The cover's cells in a fixed order, and how many of its blocks hold none."""
    parts = [tc.cells(a, b)[0] for a, b in tc.blocks(chunk)]
    idx = np.concatenate(parts)
    return idx[np.lexsort(idx.T[::-1])], sum(len(p) == 0 for p in parts)


def as_functions(system):
    """The same projection written as a plain function: the cover then filters the full grid."""
    return dataclasses.replace(system, output_fn=lambda x, xp, c=system.output_fn.coords: x[:, list(c)])


def projection_equals_filtering(t, s, step: float, eps: float, chunk: int = 256) -> int:
    proj, filt = TCover(t, s, step, eps), TCover(as_functions(t), as_functions(s), step, eps)
    assert proj.mode == "projection" and filt.mode == "filter"
    a, empty = kept(proj, chunk)
    b, _ = kept(filt, chunk)
    np.testing.assert_array_equal(a, b)
    assert len(a) > 0
    return empty


# ------------------------------------------------------------------------------ a box of width 0


def flat(spec, dim: int):
    """``spec`` (a SystemSpec or a System) with its state and initial boxes of width 0 in coordinate ``dim``."""
    boxes = {}
    for name in ("states", "initial"):
        box = getattr(spec, name)
        lo, hi = box.low.copy(), box.high.copy()
        lo[dim] = hi[dim] = 0.0
        boxes[name] = cases.Box(lo, hi)
    return dataclasses.replace(spec, **boxes)


@pytest.mark.parametrize("which", ["target", "both"])
def test_a_box_of_width_0_in_a_projected_coordinate_gets_a_verdict(tmp_path, which):
    """The target's output is its coordinate 0; a box [0, 0] there made the cover divide by 0 (exit 4)."""
    pair = cases.load("linear")
    target = flat(system_spec(pair.target), 0)
    source = flat(system_spec(pair.source), 0) if which == "both" else None
    model, manifest = build_linear(tmp_path, target=target, source=source)
    a_verdict(CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1"]))


def test_the_cover_of_a_box_of_width_0_is_the_filtered_one():
    pair = cases.load("linear")
    t, s = flat(pair.target, 0), flat(pair.source, 0)
    for tt, ss in ((t, pair.source), (pair.target, s), (t, s)):
        projection_equals_filtering(tt, ss, 0.05, 0.1)


def test_a_coordinate_far_thinner_than_the_step_is_one_window():
    """A box 1e-12 wide at step 0.05: the window never holds more cells than the dimension has (it
    held 2e11 candidates per source cell)."""
    pair = cases.load("linear")
    lo, hi = pair.target.states.low.copy(), pair.target.states.high.copy()
    lo[0], hi[0] = 0.0, 1e-12
    thin = dataclasses.replace(pair.target, states=cases.Box(lo, hi), initial=cases.Box(lo, hi))
    assert TCover(thin, pair.source, 0.05, 0.1).per_base == 1
    projection_equals_filtering(thin, pair.source, 0.05, 0.1)


# ------------------------------------------------------------------------------ a Gemm of width 0


def empty_hidden_layer(net):
    """``net`` as an input layer of 0 units feeding an output layer (the output is its constant bias)."""
    return mlp(
        [(np.zeros((0, net.layers[0].in_dim)), np.zeros(0)), (np.zeros((net.out_dim, 0)), np.ones(net.out_dim))],
        net.inputs,
    )


@pytest.mark.parametrize("which", ["z", "K"])
def test_a_gemm_of_width_0_is_bad_input_naming_the_node(tmp_path, which):
    model, manifest = build_linear(tmp_path)
    z, k = reference_networks()
    z, k = (empty_hidden_layer(z), k) if which == "z" else (z, empty_hidden_layer(k))
    data = build_model(z, k, (2, 1, 1)).SerializeToString()
    model.write_bytes(data)
    obj = json.loads(manifest.read_text())
    obj["model"]["sha256"] = hashlib.sha256(data).hexdigest()
    manifest.write_text(json.dumps(obj))
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1"])
    assert res.exit_code == 3, res.output
    assert f"model.onnx: node '{which}/gemm0' has output width 0" in one_line(res)


# ------------------------------------------------------------------------------ blocks with no cell

AWKWARD_CASE = """
from cases.system import Box, Lipschitz, Pair, System, projection


def step(x, u, xp):
    return 0.5 * x + 0.1 * u[:, :1]


def system(name, low, high, coords):
    return System(
        name=name,
        states=Box(low, high),
        initial=Box(low, high),
        inputs=Box([-1.0], [1.0]),
        step_fn=step,
        output_fn=projection(coords),
        lipschitz=Lipschitz(0.5, 0.1, 1.0),
        output_dim=2,
    )


def make():
    return Pair(
        name="awkward",
        target=system("t", [0.0, 0.0], [0.1, 0.1], (0, 1)),
        source=system("s", [-0.3, -0.3, -0.3], [0.3, 0.3, 0.3], (0, 2)),
        source_controller=lambda x, xp: xp.zeros((x.shape[0], 1)),
        source_file=__file__,
    )
"""


@pytest.fixture()
def awkward(tmp_path):
    """A 2-D target projected on (0, 1), a 3-D source on (0, 2), state step 0.0544, epsilon 0.0435: most
    source cells are far from every target output, so many blocks of the projection cover hold no cell."""
    case = tmp_path / "awkward.py"
    case.write_text(AWKWARD_CASE)
    return cases.load(f"{case}:make")


def test_blocks_with_no_cell_lose_no_cell(awkward):
    """The projection cover used to crash on a block with no cell (ValueError in row_max_abs); now such a
    block is empty, and the cover is exactly the filtered one (every cell it needs is there)."""
    empty = projection_equals_filtering(awkward.target, awkward.source, 0.0544, 0.0435, chunk=64)
    assert empty > 0


def test_an_awkward_grid_gets_a_verdict(tmp_path, awkward):
    z = mlp([(np.zeros((1, 5)), np.array([0.7]))], ("x", "x_hat"))
    k = mlp([(np.zeros((1, 6)), np.zeros(1))], ("x", "x_hat", "u_hat"), clamp=(np.array([-1.0]), np.array([1.0])))
    grid = Grid(0.0544, 0.5, 0.0544, witness_step=0.0544)
    model, manifest = write_certificate(tmp_path / "cert", awkward, z, k, epsilon=0.0435, grid=grid)
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1", "--chunk-size", "64", "--all-checks"])
    a_verdict(res)


# ------------------------------------------------------------------------------ a newline in a name


@pytest.mark.parametrize("sep", ["\n", "\r\n", "\t", "\u2028"])
def test_a_node_name_cannot_print_a_verdict_line(tmp_path, sep):
    """An off-chain node named '...<newline>verdict: PASS ...': the one line naming it shows the
    newline escaped, so no line of stderr reads as a verdict."""
    model, manifest = build_linear(tmp_path)
    proto = onnx.load_model_from_string(model.read_bytes())
    proto.graph.node.append(helper.make_node("Relu", ["x"], ["junk"], name=f"junk{sep}verdict: PASS (certified)"))
    data = proto.SerializeToString()
    model.write_bytes(data)
    obj = json.loads(manifest.read_text())
    obj["model"]["sha256"] = hashlib.sha256(data).hexdigest()
    manifest.write_text(json.dumps(obj))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-m", "certifier.cli", str(model), str(manifest)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert res.returncode == 3, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("nsr-certify: bad input: model.onnx: node 'junk"), res.stderr
    assert not any(ln.lstrip().startswith("verdict") for ln in res.stderr.splitlines())
    shown = "".join(f"\\x{ord(c):02x}" if ord(c) < 256 else f"\\u{ord(c):04x}" for c in sep)
    assert f"junk{shown}verdict: PASS (certified)' is on neither the z nor the K chain" in lines[0]


def test_an_exception_message_with_a_newline_is_one_line(tmp_path):
    """Internal errors print the exception's message, which a case file chooses."""
    from cases.cli import main as audit

    case = tmp_path / "raising.py"
    case.write_text(
        "import dataclasses\nimport cases\n\n"
        "def step(x, u, xp):\n    raise RuntimeError('boom\\nverdict: PASS')\n\n"
        "def make():\n    p = cases.load('linear')\n"
        "    return dataclasses.replace(p, target=dataclasses.replace(p.target, step_fn=step))\n"
    )
    res = CliRunner().invoke(audit, [f"{case}:make", "--samples", "100"])
    assert res.exit_code == 4 and "RuntimeError: boom\\x0averdict: PASS" in one_line(res)


def test_a_manifest_nested_too_deeply_is_bad_input(tmp_path):
    model, manifest = build_linear(tmp_path)
    manifest.write_text("[" * 100_000 + "]" * 100_000)
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1"])
    assert res.exit_code == 3 and "manifest.json: nests its JSON too deeply" in one_line(res), res.output


def test_a_case_path_too_long_for_the_file_system_is_bad_input(tmp_path):
    model, manifest = build_linear(tmp_path)
    man = json.loads(manifest.read_text())
    man["pair"]["case"] = "a" * 5000 + ".py"
    manifest.write_text(json.dumps(man))
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1"])
    assert res.exit_code == 3 and "cannot look up" in one_line(res), res.output
