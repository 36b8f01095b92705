"""Fuzzing the files a user hands nsr-certify (issue 11): random structural and value mutations of
manifest.json and byte mutations of model.onnx. Every outcome is exit 0/1 with a verdict, 2 when refused
as too expensive, or 3 with one line naming the file; never 4, never a traceback, never a half-written
report. A mutated manifest that still PASSes must have been certified *as mutated*: the report's
settings, boxes and claim are the mutated manifest's (so a field nsr ignored could not ride along)."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import COARSE, build_linear
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from certifier.cli import main

JUNK = ["x", -1, 0, 1e-308, 1e308, 10**400, True, None, [], {}, [1, 2], -0.0, 1e-12, "1.0"]


def paths(obj, prefix=()):
    """Every key path of a JSON tree (inner nodes and leaves)."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append((*prefix, k))
            out += paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append((*prefix, i))
            out += paths(v, (*prefix, i))
    return out


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    return build_linear(folder, grid=COARSE)


def outcome_is_clean(res, report: Path) -> None:
    assert "Traceback" not in res.output, res.output
    assert res.exit_code in (0, 1, 2, 3), res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    if res.exit_code == 3:
        assert len(lines) == 1 and lines[0].startswith("nsr-certify: bad input: "), res.output
    if res.exit_code == 2:
        assert "refused" in res.output, res.output
    if res.exit_code in (0, 1):
        assert any(ln.startswith("verdict: ") for ln in lines)
        json.loads(report.read_text())  # whole, valid JSON
    else:
        assert not report.exists()
    assert not [p for p in report.parent.iterdir() if p.name.endswith(".tmp")]  # nothing half-written


@st.composite
def manifest_mutations(draw, base: dict):
    obj = copy.deepcopy(base)
    where = draw(st.sampled_from(paths(obj)))
    node = obj
    for key in where[:-1]:
        node = node[key]
    last = where[-1]
    op = draw(st.sampled_from(["delete", "junk", "scale"]))
    if op == "delete" and isinstance(node, dict):
        del node[last]
    elif op == "scale" and isinstance(node[last], (int, float)) and not isinstance(node[last], bool):
        node[last] = node[last] * draw(st.sampled_from([0.5, 2.0, -1.0, 1.0000001, 1e6]))
    else:
        node[last] = draw(st.sampled_from(JUNK))
    return where, obj


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_manifest_mutations_give_a_verdict_or_one_line(cert, tmp_path_factory, data):
    model, manifest = cert
    base = json.loads(manifest.read_text())
    where, mutated = data.draw(manifest_mutations(base))
    folder = tmp_path_factory.mktemp("m")
    shutil.copy(model, folder / "model.onnx")
    (folder / "manifest.json").write_text(json.dumps(mutated))
    report = folder / "r.json"
    res = CliRunner().invoke(
        main, [str(folder / "model.onnx"), str(folder / "manifest.json"), "--workers", "1", "--json", str(report)]
    )
    outcome_is_clean(res, report)
    if res.exit_code == 0:
        doc = json.loads(report.read_text())
        assert doc["settings"]["epsilon"] == mutated["epsilon"], where
        assert doc["settings"]["delta"] == mutated["delta"], where
        assert doc["settings"]["boxes"] == {k: mutated["systems"][k] for k in ("target", "source")}, where
        assert repr(float(mutated["epsilon"])) in doc["claim"], where


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_model_byte_mutations_never_pass(cert, tmp_path_factory, data):
    model, manifest = cert
    raw = bytearray(model.read_bytes())
    kind = data.draw(st.sampled_from(["flip", "truncate", "insert"]))
    at = data.draw(st.integers(0, len(raw) - 1))
    if kind == "flip":
        raw[at] ^= data.draw(st.integers(1, 255))
    elif kind == "truncate":
        raw = raw[:at]
    else:
        raw[at:at] = bytes(data.draw(st.lists(st.integers(0, 255), min_size=1, max_size=8)))
    folder = tmp_path_factory.mktemp("b")
    (folder / "model.onnx").write_bytes(bytes(raw))
    shutil.copy(manifest, folder / "manifest.json")
    report = folder / "r.json"
    res = CliRunner().invoke(
        main, [str(folder / "model.onnx"), str(folder / "manifest.json"), "--workers", "1", "--json", str(report)]
    )
    outcome_is_clean(res, report)
    assert res.exit_code != 0  # other bytes than the pinned ones never certify
