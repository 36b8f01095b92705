"""nsr-certify on the hand-written linear certificate and its planted bugs."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from conftest import COARSE, build_linear
from onnx import numpy_helper

from certifier.cli import main
from certifier.load import load
from certifier.run.engine import Options, run


def certify(model, manifest, **opts):
    return run(load(model, manifest), Options(workers=1, **opts))


def failing(outcome):
    return [c.name for c in outcome.checks if c.passed is False]


def check(outcome, name):
    return next(c for c in outcome.checks if c.name == name)


def test_hand_written_linear_certificate_passes(linear_cert):
    out = certify(*linear_cert)
    assert out.passed, [c.reasons for c in out.checks]
    c3 = check(out, "C3")
    assert c3.counts["pairs"] > 1_000_000 and c3.counts["out_cells"] > 0
    assert all(v >= 0 for v in c3.margins.values())


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_shipped_linear_example_passes():
    """The shipped certificates stay valid (they pin the case files' hashes: rebuild after edits)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "examples" / "linear"
    out = certify(root / "model.onnx", root / "manifest.json")
    assert out.passed, [c.reasons for c in out.checks]


@pytest.mark.parametrize("name", ["demo", "demo-adaptive", "pendulum"])
def test_shipped_examples_still_pin_their_case_files(name):
    """C0 and C1 of every other shipped certificate (hashes, dimensions, boxes, the constant audit): an
    edit of a case file or of the networks' reading shows here in seconds. Their whole check is .ci/run's
    gate (demo, demo-adaptive) and the benchmark (pendulum)."""
    from pathlib import Path

    from certifier.run.engine import check_c0, check_c1

    root = Path(__file__).resolve().parents[1] / "examples" / name
    loaded = load(root / "model.onnx", root / "manifest.json")
    c0, _, _ = check_c0(loaded, True)
    c1 = check_c1(loaded, 4000)
    assert c0.passed and c1.passed, c0.reasons + c1.reasons


@pytest.mark.parametrize(
    "bug, sub, grid",
    [
        (dict(k_gain=0.6), "c_output", COARSE),  # wrong K gain
        (dict(k_bias=0.6), "c_output", COARSE),  # a bias on K
        # V's region wider than the invariant set: only the example's grid has a violated centre.
        (dict(ignore_q=True), "c_output", None),
    ],
)
def test_planted_interface_and_relation_bugs_fail_c3(tmp_path, bug, sub, grid):
    out = certify(*build_linear(tmp_path, grid=grid, **bug))
    assert failing(out) == ["C3"]
    c3 = check(out, "C3")
    assert c3.counts[f"{sub}_failed"] > 0 and c3.counts[f"{sub}_violated"] > 0
    worst = c3.worst[sub]["violated"][0]
    assert worst["status"] == "violated" and worst["margin"] < 0
    assert c3.worst[sub]["tightest"][0]["margin"] <= worst["margin"]


def test_k_without_clamp_fails_c1(tmp_path):
    out = certify(*build_linear(tmp_path, clamp=False))
    assert failing(out) == ["C1"]
    assert any("does not end in a clamp" in r for r in check(out, "C1").reasons)


def test_manifest_lx_below_the_case_fails_c1(tmp_path):
    import cases
    from formats.certificate import system_spec

    pair = cases.load("linear")
    spec = system_spec(pair.target)
    import dataclasses

    low = dataclasses.replace(spec, lipschitz=cases.Lipschitz(1.2, 0.2, 1.0))
    out = certify(*build_linear(tmp_path, target=low))
    assert failing(out) == ["C1"]
    assert any("lipschitz.x = 1.2 is below" in r for r in check(out, "C1").reasons)


def test_case_whose_declared_lx_is_false_fails_c1_by_audit(tmp_path):
    """A user case that declares L_x below the truth: the sampling audit refutes it."""
    case = tmp_path / "wrong_case.py"
    case.write_text(
        "import dataclasses\nimport cases\n\n"
        "def make():\n"
        "    p = cases.load('linear')\n"
        "    t = dataclasses.replace(p.target, lipschitz=cases.Lipschitz(1.2, 0.2, 1.0))\n"
        "    return dataclasses.replace(p, target=t, source_file=__file__)\n"
    )
    import cases
    from cases.linear import reference_networks
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    pair = cases.load(f"{case}:make")
    z, k = reference_networks()
    paths = write_certificate(
        tmp_path / "cert", pair, z, k, epsilon=0.1, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02)
    )
    out = certify(*paths)
    assert failing(out) == ["C1"]
    assert any("declared L_x = 1.2 is wrong" in r for r in check(out, "C1").reasons)


def test_relation_missing_part_of_the_initial_set_fails_c2(tmp_path):
    """Witnesses that keep z > 0 but sit more than epsilon from most source outputs: the paper's
    n_cond1 (V >= 0.5 + eta at a witness) holds, yet no related x0 exists for most of Xh0."""
    out = certify(*build_linear(tmp_path, witness_points=[[0.6, 0.0]]))
    assert failing(out) == ["C2"]
    c2 = check(out, "C2")
    assert c2.counts["violated"] > 0
    assert c2.worst["initial"]["violated"][0]["best_witness"] == [0.6, 0.0]


def test_relation_with_no_witness_region_fails_c2(tmp_path):
    """A relation empty over part of Xh0 (only q far outside X0 is related there)."""
    out = certify(*build_linear(tmp_path, slab=0.9))
    assert failing(out) == ["C2"]
    assert check(out, "C2").counts["failed"] == check(out, "C2").counts["initial_cells"]


def test_successors_leaving_x_fail_c3_b(tmp_path):
    import cases
    from formats.certificate import system_spec

    spec = system_spec(cases.load("linear").target)
    import dataclasses

    narrow = dataclasses.replace(spec, states=cases.Box([-0.9, -1.0], [0.9, 1.0]))
    out = certify(*build_linear(tmp_path, target=narrow, grid=COARSE))
    assert failing(out) == ["C3"]
    c3 = check(out, "C3")
    assert c3.counts["b_domain_violated"] > 0
    assert c3.counts["c_output_failed"] == 0


def test_one_flipped_weight_byte_fails_c1(tmp_path):
    model, manifest = build_linear(tmp_path)
    m = onnx.load(model)
    init = next(t for t in m.graph.initializer if t.name == "K/W0")
    arr = numpy_helper.to_array(init).copy()
    raw = bytearray(arr.tobytes())
    raw[1] ^= 0x01
    init.CopyFrom(numpy_helper.from_array(np.frombuffer(bytes(raw), np.float32).reshape(arr.shape), init.name))
    model.write_bytes(m.SerializeToString())
    out = certify(model, manifest)
    assert failing(out) == ["C1"]
    assert any("model sha256" in r for r in check(out, "C1").reasons)


def test_wrong_dimensions_fail_c1(tmp_path):
    import hashlib

    from cases.linear import reference_networks
    from formats.model import build_model
    from formats.network import mlp

    model, manifest = build_linear(tmp_path)
    z, _ = reference_networks()
    k = mlp([(np.ones((1, 5)), np.zeros(1))], ("x", "x_hat", "u_hat"), clamp=([-1.0], [1.0]))
    z3 = mlp([(np.ones((1, 4)), np.zeros(1))], ("x", "x_hat"))
    data = build_model(z3, k, (3, 1, 1)).SerializeToString()
    model.write_bytes(data)
    obj = json.loads(manifest.read_text())
    obj["model"]["sha256"] = hashlib.sha256(data).hexdigest()
    manifest.write_text(json.dumps(obj))
    out = certify(model, manifest)
    assert failing(out) == ["C1"]
    assert any("model input 'x' has width 3, the case needs 2" in r for r in check(out, "C1").reasons)


def test_case_file_changed_fails_c1(tmp_path):
    model, manifest = build_linear(tmp_path)
    obj = json.loads(manifest.read_text())
    obj["pair"]["source_sha256"] = "0" * 64
    manifest.write_text(json.dumps(obj))
    out = certify(model, manifest)
    assert failing(out) == ["C1"]
    assert any("other dynamics" in r for r in check(out, "C1").reasons)


def report_without_meta(path):
    rep = json.loads(path.read_text())
    rep.pop("meta")
    return rep


@pytest.mark.slow  # end to end, minutes: the second tier
def test_same_verdict_and_numbers_for_any_chunk_size_and_worker_count(tmp_path):
    """Chunk sizes 1000 and 8192, workers 1 and 2: identical JSON apart from timings (meta),
    on a certificate that fails (so worst cells and margins are compared too)."""
    import dataclasses

    import cases
    from certifier.report import build_report
    from formats.certificate import system_spec

    # The source box is its initial box (half the T-cover), on the coarse grid: still several blocks of
    # 1000 and 8192.
    small = dataclasses.replace(system_spec(cases.load("linear").source), states=cases.Box([-0.5], [0.5]))
    paths = build_linear(tmp_path, ignore_q=True, source=small, grid=COARSE)
    reports = []
    for chunk, workers in ((1000, 1), (8192, 1), (1000, 2), (8192, 2)):
        loaded = load(*paths)
        out = run(loaded, Options(workers=workers, chunk_size=chunk, fail_fast=False, parallel_min_seconds=0.0))
        assert out.backend["workers"] == workers  # several blocks: two workers really share them
        rep = build_report(loaded, out, {})
        rep.pop("meta")
        reports.append(json.dumps(rep, sort_keys=True))
    assert all(r == reports[0] for r in reports)
    assert json.loads(reports[0])["verdict"] == "FAIL"


# ------------------------------------------------------------------------------------------ the CLI


def test_cli_pass_json_and_junit(linear_cert, tmp_path):
    res = CliRunner().invoke(
        main,
        [
            str(linear_cert[0]),
            str(linear_cert[1]),
            "--json",
            str(tmp_path / "r.json"),
            "--junit",
            str(tmp_path / "r.xml"),
            "--workers",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["verdict"] == "PASS" and rep["format"] == "nsr-report"
    assert rep["inputs"]["model"]["sha256"] and rep["meta"]["timestamp"]
    assert [c["status"] for c in rep["checks"]] == ["pass"] * 4
    assert "while the source stays in Xh" in rep["claim"]
    assert rep["paper_conditions"]["n_lip1"]["lhs"] > 0
    xml = (tmp_path / "r.xml").read_text()
    assert xml.count("<testcase") == 4 and "<failure" not in xml


def test_cli_changed_weight_exits_1(tmp_path):
    model, manifest = build_linear(tmp_path)
    m = onnx.load(model)
    init = next(t for t in m.graph.initializer if t.name == "K/W0")
    arr = numpy_helper.to_array(init).copy()
    arr[0, 0] *= 0.5
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    model.write_bytes(m.SerializeToString())
    res = CliRunner().invoke(main, [str(model), str(manifest), "--junit", str(tmp_path / "r.xml")])
    assert res.exit_code == 1
    assert "verdict: FAIL" in res.output
    assert "<failure" in (tmp_path / "r.xml").read_text()


def _break(kind, model, manifest):
    if kind == "truncated":
        data = model.read_bytes()
        model.write_bytes(data[: len(data) // 3])
        return "model.onnx"
    if kind == "unknown-op":
        m = onnx.load(model)
        node = next(n for n in m.graph.node if n.op_type == "Relu")
        node.op_type = "Tanh"
        model.write_bytes(m.SerializeToString())
        return f"node '{node.name}' unsupported op 'Tanh'"
    if kind == "nan-weight":
        m = onnx.load(model)
        init = m.graph.initializer[0]
        arr = numpy_helper.to_array(init).copy()
        arr.flat[0] = np.nan
        init.CopyFrom(numpy_helper.from_array(arr, init.name))
        model.write_bytes(m.SerializeToString())
        return f"initializer '{init.name}' holds NaN"
    obj = json.loads(manifest.read_text())
    if kind == "missing-field":
        del obj["grid"]["input_step"]
        msg = "manifest.json: grid.input_step is missing"
    elif kind == "mistyped-field":
        obj["epsilon"] = "small"
        msg = 'manifest.json: epsilon must be a finite number, got "small"'
    else:
        obj["format_version"] = "9.0"
        msg = "manifest.json: format_version major version 9 is not supported"
    manifest.write_text(json.dumps(obj))
    return msg


@pytest.mark.parametrize(
    "kind", ["truncated", "unknown-op", "nan-weight", "missing-field", "mistyped-field", "unknown-major"]
)
def test_cli_malformed_input_exits_3_with_one_line(tmp_path, kind):
    model, manifest = build_linear(tmp_path)
    msg = _break(kind, model, manifest)
    res = CliRunner().invoke(main, [str(model), str(manifest)])
    assert res.exit_code == 3, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("nsr-certify: bad input: ")
    assert msg in lines[0]
    assert "Traceback" not in res.output


def test_cli_refuses_above_max_pairs(linear_cert):
    res = CliRunner().invoke(main, [str(linear_cert[0]), str(linear_cert[1]), "--max-pairs", "1000"])
    assert res.exit_code == 2
    assert "--max-pairs" in res.output


def test_cli_usage_error_exits_2():
    assert CliRunner().invoke(main, []).exit_code == 2


def test_cover_sizes_do_not_overflow_and_huge_grids_are_refused():
    """The paper's vehicle grid has ~5e21 cells: counted exactly (no int64 wrap-around, which would
    make the cost check pass), and refused by --max-pairs."""
    import cases
    from certifier.cover.grids import TCover

    pair = cases.load("vehicle")
    tc = TCover(pair.target, pair.source, 0.002, 0.02)
    assert tc.candidates > 10**21
    with pytest.raises(OverflowError):
        tc.blocks(16384)


def _nan_case(tmp_path, where: str, region: str):
    """A linear pair whose dynamics (or output map) give NaN where ``region`` (an expression in p) holds."""
    case = tmp_path / "nan_case.py"
    case.write_text(
        "import dataclasses\nimport cases\nfrom cases import linear\n\n"
        "def step(x, u, xp):\n"
        "    y = linear.target_step(x, u, xp)\n"
        f"    p = x[:, 0:1]\n    return xp.where({region}, float('nan'), y)\n\n"
        "def output(x, xp):\n"
        f"    p = x[:, 0:1]\n    return xp.where({region}, float('nan'), x[:, 0:1])\n\n"
        "def make():\n"
        "    p = cases.load('linear')\n"
        f"    t = dataclasses.replace(p.target, {where}={'step' if where == 'step_fn' else 'output'})\n"
        "    return dataclasses.replace(p, target=t)\n"
    )
    import cases
    from cases.linear import reference_networks
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    pair = cases.load(f"{case}:make")
    z, k = reference_networks()
    # The coarse grid (0.04): p = 0.30 is a cell centre and a witness there.
    return write_certificate(tmp_path / "cert", pair, z, k, epsilon=0.1, grid=Grid(0.04, 0.04, 0.04, witness_step=0.04))


@pytest.mark.parametrize("where", ["step_fn", "output_fn"])
def test_nan_from_the_case_fails_instead_of_passing(tmp_path, where):
    """A case whose dynamics (or output map) return NaN at one cell centre (too thin for the audit to
    sample): comparisons with NaN must fail (a NaN margin is not a passing margin), and cells whose
    outputs are NaN stay in the cover and fail."""
    paths = _nan_case(tmp_path, where, "abs(p - 0.30) < 1e-6")
    out = run(load(*paths), Options(workers=1, audit_samples=200, fail_fast=False))
    # a witness at p = 0.31 has a NaN output too: C2 meets it as well
    assert failing(out) == (["C3"] if where == "step_fn" else ["C2", "C3"])
    c3 = check(out, "C3")
    assert c3.counts["nonfinite"] > 0
    assert any("NaN" in r for r in c3.reasons)
    if where == "step_fn":
        assert c3.counts["b_domain_failed"] > 0  # a NaN margin counts as failing, not passing


@pytest.mark.parametrize("where", ["step_fn", "output_fn"])
def test_nan_found_by_the_audit_refutes_the_constant(tmp_path, where):
    """Where the audit samples a non-finite value, that is a finding (no finite constant holds), not a
    ratio of 0."""
    paths = _nan_case(tmp_path, where, "p > 0.9")
    out = run(load(*paths), Options(workers=1, audit_samples=200))
    assert failing(out) == ["C1"]
    assert any("is not finite" in r for r in check(out, "C1").reasons)


def test_onnxruntime_disagreement_is_bad_input(linear_cert, monkeypatch):
    """If onnxruntime computes something else than nsr's reading of the graph, the file means
    something nsr does not understand: refused as bad input, never certified."""
    import certifier.run.crosscheck as X
    from formats.errors import FormatError

    real = X.onnxruntime_forward

    def skewed(data, x, xh, uh, level="all"):
        z, k = real(data, x, xh, uh, level)
        return z, k + 0.01

    monkeypatch.setattr(X, "onnxruntime_forward", skewed)
    with pytest.raises(FormatError, match=r"output 'K'\[0\] onnxruntime gives .* above the float32 bound"):
        run(load(*linear_cert), Options(workers=1))


def test_k_clamped_wider_than_u_fails_c1(tmp_path):
    out = certify(*build_linear(tmp_path, clamp_to=3.0))
    assert failing(out) == ["C1"]
    assert any("final clamp" in r and "is not inside U" in r for r in check(out, "C1").reasons)


def test_cells_without_output_slack_fail_c0(tmp_path):
    out = certify(*build_linear(tmp_path, grid=dict(state_step=0.2, input_step=0.2)))
    assert failing(out) == ["C0"]
    assert any("no output slack" in r for r in check(out, "C0").reasons)
    assert [c.passed for c in out.checks[1:]] == [None, None, None]


@pytest.mark.parametrize(
    "which, box, message",
    [
        ("target", dict(states=([-1.5, -1.0], [1.2, 1.0])), "is not inside the case's"),
        ("source", dict(initial=([-0.5], [1.5])), "is not inside the case's"),
        (
            "target",
            dict(initial=([-0.6, -0.5], [0.6, 0.5]), states=([-0.5, -1.0], [1.2, 1.0])),
            "initial is not inside",
        ),
    ],
)
def test_inconsistent_boxes_fail_c1(tmp_path, which, box, message):
    import dataclasses

    import cases
    from formats.certificate import system_spec

    pair = cases.load("linear")
    spec = system_spec(getattr(pair, which))
    spec = dataclasses.replace(spec, **{k: cases.Box(*v) for k, v in box.items()})
    out = certify(*build_linear(tmp_path, **{which: spec}))
    assert failing(out) == ["C1"]
    assert any(message in r for r in check(out, "C1").reasons)


def test_witness_outside_x0_fails_c1(tmp_path):
    out = certify(*build_linear(tmp_path, witness_points=[[0.0, 0.0], [0.9, 0.0]]))
    assert failing(out) == ["C1"]
    assert any("grid.witnesses.points[1]" in r and "is not in X0" in r for r in check(out, "C1").reasons)


def test_cli_report_into_a_missing_folder_is_a_usage_error(linear_cert, tmp_path):
    res = CliRunner().invoke(
        main, [str(linear_cert[0]), str(linear_cert[1]), "--json", str(tmp_path / "no" / "r.json")]
    )
    assert res.exit_code == 2 and "does not exist" in res.output


def test_cli_refuses_an_initial_check_above_max_pairs(tmp_path):
    """The cost check covers C2 too: 10,000 initial cells x witnesses is refused before any work."""
    model, manifest = build_linear(tmp_path, grid=dict(initial_step=0.0001))
    res = CliRunner().invoke(main, [str(model), str(manifest), "--max-pairs", "10000000"])
    assert res.exit_code == 2
    assert "(initial cell, witness) pairs is above --max-pairs" in res.output
