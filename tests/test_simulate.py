"""nsr-simulate: certified models show no violation; a planted unsound one is caught."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import numpy_helper

from simulate.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["linear", "demo"])
def test_certified_examples_show_no_violation_under_adversarial_inputs(tmp_path, name):
    ex = ROOT / "examples" / name
    res = CliRunner().invoke(
        main,
        [
            str(ex / "model.onnx"),
            str(ex / "manifest.json"),
            "--out",
            str(tmp_path),
            "--runs",
            "300",
            "--steps",
            "150",
            "--inputs",
            "adversarial",
        ],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["violations"] == 0 and summary["runs"] == 300
    assert 0 <= summary["worst_error"] <= summary["epsilon"]
    traces = np.load(tmp_path / "traces.npz")
    assert traces["error"].shape == (20, 151)
    pytest.importorskip("matplotlib")
    assert {"trajectories.png", "error.png"} <= {p.name for p in tmp_path.iterdir()}


@pytest.mark.parametrize("mode", ["controller", "random"])
def test_other_input_modes_run(tmp_path, mode):
    ex = ROOT / "examples" / "demo"
    res = CliRunner().invoke(
        main,
        [
            str(ex / "model.onnx"),
            str(ex / "manifest.json"),
            "--out",
            str(tmp_path),
            "--runs",
            "50",
            "--steps",
            "100",
            "--inputs",
            mode,
            "--no-plot",
        ],
    )
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "summary.json").read_text())["inputs"] == mode


def test_falsifier_catches_a_planted_unsound_certificate(tmp_path):
    """The demo with K's output layer scaled by 0.8, the manifest re-pinned to it: the falsifier finds
    runs whose outputs drift more than epsilon apart while the source stays in its domain, and exits 1."""
    bad = tmp_path / "bad"
    shutil.copytree(ROOT / "examples" / "demo", bad)
    m = onnx.load(bad / "model.onnx")
    last = [n for n in m.graph.node if n.name.startswith("K/gemm")][-1]
    init = next(t for t in m.graph.initializer if t.name == last.input[1])
    init.CopyFrom(numpy_helper.from_array((numpy_helper.to_array(init) * 0.8).astype(np.float32), init.name))
    onnx.save(m, bad / "model.onnx")
    man = json.loads((bad / "manifest.json").read_text())
    man["model"]["sha256"] = hashlib.sha256((bad / "model.onnx").read_bytes()).hexdigest()
    (bad / "manifest.json").write_text(json.dumps(man))
    res = CliRunner().invoke(
        main,
        [
            str(bad / "model.onnx"),
            str(bad / "manifest.json"),
            "--out",
            str(tmp_path / "sim"),
            "--runs",
            "200",
            "--steps",
            "50",
            "--inputs",
            "adversarial",
            "--no-plot",
        ],
    )
    assert res.exit_code == 1, res.output
    assert "VIOLATION" in res.output
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["violations"] > 0 and summary["worst_error"] > summary["epsilon"]
    ex = summary["violation_examples"][0]
    assert {"run", "step", "error", "seed", "x0", "x_hat0"} <= set(ex)


def test_a_model_other_than_the_manifests_is_refused(tmp_path):
    """The linear model with the demo's manifest: not the certified network, so nothing to falsify."""
    res = CliRunner().invoke(
        main,
        [
            str(ROOT / "examples" / "linear" / "model.onnx"),
            str(ROOT / "examples" / "demo" / "manifest.json"),
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code == 3 and "the manifest pins" in res.output


def test_bad_input_exits_3(tmp_path):
    (tmp_path / "model.onnx").write_bytes(b"not a model")
    ex = ROOT / "examples" / "demo"
    res = CliRunner().invoke(
        main, [str(tmp_path / "model.onnx"), str(ex / "manifest.json"), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 3 and "bad input" in res.output
