"""Float32 range safety holds for every order onnxruntime may run, not only nsr's (issue 16, item 1).

Planted certificates built from examples/linear: K's first layer gets a second, dead-weight unit
a1 x1 (weight 0 in the next layer) and is rewritten so that nsr's reading is unchanged but onnxruntime
forms an unscaled product ``a1 x1 / S`` (S = 2**-123) that overflows float32 on the slab x1 > 1.1995
of the box, where the cross-check has no point: 0 * inf = NaN reaches K. Each is run through
onnxruntime with its default graph optimisations (ORT_ENABLE_ALL) and with none (ORT_DISABLE_ALL) on
that corner, and through nsr-certify, which must refuse it as bad input (exit 3, one line).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from conftest import write_model
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import helper, numpy_helper
from test_model_strict import f32, model_of, refused

from cases.linear import reference_networks
from cases.system import Box
from certifier.bounds.rounding import analyse
from certifier.cli import main
from formats.errors import FormatError
from formats.manifest import MAX_COORDINATE, parse_manifest
from formats.model import build_model, onnxruntime_forward, parse_model
from formats.network import FLOAT32_MAX, RANGE_LIMIT, Affine, Network, mlp

ROOT = Path(__file__).resolve().parents[1]
LINEAR = ROOT / "examples" / "linear"
S = 2.0**-123  # FLOAT32_MAX * S is about 32
A1 = float(np.float32(32 / 1.1995))  # A1 x1 / S overflows float32 only where x1 > 1.1995
CORNER = (np.array([[1.2, 0.3]]), np.array([[0.2]]), np.array([[0.1]]))  # x1 at the box's edge (1.2)


def plant(folder: Path, form: str) -> bytes:
    """examples/linear with K's first Gemm rewritten as ``form``; the manifest's hash updated."""
    for name in ("model.onnx", "manifest.json"):
        shutil.copy(LINEAR / name, folder / name)
    m = onnx.load(str(folder / "model.onnx"))
    g = m.graph
    G = numpy_helper.to_array(next(t for t in g.initializer if t.name == "K/W0")).astype(np.float64)
    W = np.vstack([G, [[A1, 0.0, 0.0, 0.0]]])  # the second unit's weight in K/W2 is 0
    inits = [t for t in g.initializer if t.name not in ("K/W0", "K/b0", "K/W2")]
    inits.append(numpy_helper.from_array(f32([[1.0, 0.0]]), "K/W2"))
    i = [n.name for n in g.node].index("K/gemm0")
    out = g.node[i].output[0]
    if form == "gemm_alpha":  # nsr folds alpha into B; onnxruntime computes alpha (B v)
        inits += [numpy_helper.from_array(f32(W / S), "K/W0"), numpy_helper.from_array(f32([20.0, 0.0]), "K/b0")]
        nodes = [helper.make_node("Gemm", ["K/in", "K/W0", "K/b0"], [out], name="K/gemm0", transB=1, alpha=S)]
    else:  # Mul by S, MatMul, Sub: MatMulScaleFusion turns it into S (v B) under ORT_ENABLE_ALL
        inits += [
            numpy_helper.from_array(f32(S), "K/s"),
            numpy_helper.from_array(f32(W.T / S), "K/W0"),
            numpy_helper.from_array(f32([-20.0, 0.0]), "K/b0"),
        ]
        nodes = [
            helper.make_node("Mul", ["K/in", "K/s"], ["K/scaled"], name="K/scale0"),
            helper.make_node("MatMul", ["K/scaled", "K/W0"], ["K/mm0"], name="K/matmul0"),
            helper.make_node("Sub", ["K/mm0", "K/b0"], [out], name="K/sub0"),
        ]
    del g.node[i]
    for j, node in enumerate(nodes):
        g.node.insert(i + j, node)
    del g.initializer[:]
    g.initializer.extend(inits)
    return write_model(folder, m.SerializeToString())


def certify(folder: Path):
    return CliRunner().invoke(main, [str(folder / "model.onnx"), str(folder / "manifest.json"), "-q", "--workers", "1"])


def bad_input(res, *needles: str) -> None:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 3 and len(lines) == 1, res.output
    assert lines[0].startswith("nsr-certify: bad input: ") and "Traceback" not in res.output
    for needle in needles:
        assert needle in lines[0], res.output


def true_k() -> float:
    _, k = reference_networks()
    return float(k.forward(np.concatenate(CORNER, axis=1))[0, 0])


# ----------------------------------------------------------------------------------- Gemm alpha


def test_a_scaled_gemm_overflows_in_onnxruntime_and_is_refused(tmp_path):
    """Gemm alpha = 2**-123, B = W / alpha: nsr's alpha B is W, but onnxruntime forms B v first, which
    is infinite on the corner (with or without its graph optimisations): K is NaN there. Before the
    repair nsr-certify passed this certificate."""
    data = plant(tmp_path, "gemm_alpha")
    for level in ("all", "none"):
        _, k = onnxruntime_forward(data, *CORNER, level)
        assert np.isnan(k[0, 0]), (level, k)
    assert np.isfinite(true_k())
    bad_input(certify(tmp_path), "K/gemm0", "alpha")


@pytest.mark.parametrize("attr", [{"alpha": 0.5}, {"beta": 2.0}, {"alpha": -1.0}, {"beta": 0.0}])
def test_gemm_alpha_or_beta_other_than_one_is_refused(attr):
    k = [helper.make_node("Gemm", ["kc", "Wk", "bk"], ["K"], name="kg", transB=1, **attr)]
    z = [helper.make_node("Gemm", ["zc", "Wz"], ["z"], name="zg", transB=1)]
    model = model_of(z, k, {"Wz": f32([[1.0, -1.0]]), "Wk": f32([[0.5, 0.5, 0.5]]), "bk": f32([1.0])})
    refused(model, "must be 1")


def test_gemm_alpha_and_beta_written_as_one_are_read():
    k = [helper.make_node("Gemm", ["kc", "Wk", "bk"], ["K"], name="kg", transB=1, alpha=1.0, beta=1.0)]
    z = [helper.make_node("Gemm", ["zc", "Wz"], ["z"], name="zg", transB=1)]
    _, net, _, _ = parse_model(
        model_of(z, k, {"Wz": f32([[1.0, -1.0]]), "Wk": f32([[0.5, 0.5, 0.5]]), "bk": f32([1.0])}).SerializeToString()
    )
    assert np.array_equal(net.layers[0].W, [[0.5, 0.5, 0.5]]) and np.array_equal(net.layers[0].b, [1.0])


# ------------------------------------------------------------------------------ scalar Mul + MatMul


def test_a_scalar_mul_before_a_matmul_overflows_when_fused_and_is_refused(tmp_path):
    """Mul(S) then MatMul then Sub: as written (ORT_DISABLE_ALL) onnxruntime is right on the corner;
    with its default optimisations it fuses the Mul into FusedMatMul's alpha, forms v B unscaled, and K
    is NaN. nsr's reading (two layers, both in range) saw no overflow; now the file is refused."""
    data = plant(tmp_path, "scalar_mul")
    _, fused = onnxruntime_forward(data, *CORNER, "all")
    _, written = onnxruntime_forward(data, *CORNER, "none")
    assert np.isnan(fused[0, 0])
    assert abs(written[0, 0] - true_k()) < 1e-5
    bad_input(certify(tmp_path), "K/scale0", "MatMul 'K/matmul0'")


def _chain_model(k_nodes, inits):
    z = [helper.make_node("Gemm", ["zc", "Wz"], ["z"], name="zg", transB=1)]
    return model_of(z, k_nodes, {"Wz": f32([[1.0, -1.0]]), **inits})


MUL = helper.make_node("Mul", ["kc", "s"], ["k1"], name="kmul")
MATMUL = helper.make_node("MatMul", ["k1", "Wk"], ["K"], name="kmm")


@pytest.mark.parametrize("shape", [(), (1,), (1, 1)])
def test_a_one_element_mul_before_a_matmul_is_refused(shape):
    refused(
        _chain_model([MUL, MATMUL], {"s": np.full(shape, 0.5, np.float32), "Wk": f32([[1.0], [1.0], [1.0]])}),
        "one-element",
    )


@pytest.mark.parametrize("op", ["MatMul", "Gemm"])
def test_a_one_element_mul_after_a_matmul_or_gemm_is_refused(op):
    w = f32([[1.0], [1.0], [1.0]]) if op == "MatMul" else f32([[1.0, 1.0, 1.0]])
    nodes = [
        helper.make_node(op, ["kc", "Wk"], ["k1"], name="kmm", **({"transB": 1} if op == "Gemm" else {})),
        helper.make_node("Mul", ["s", "k1"], ["K"], name="kmul"),
    ]
    refused(_chain_model(nodes, {"s": f32(3.0), "Wk": w}), "one-element constant next to")


def test_an_identity_between_a_scalar_mul_and_a_matmul_does_not_hide_it():
    """NoopElimination drops Add(0), making the Mul and the MatMul neighbours."""
    nodes = [
        helper.make_node("Mul", ["kc", "s"], ["k0"], name="kmul"),
        helper.make_node("Add", ["k0", "zero"], ["k1"], name="kadd0"),
        MATMUL,
    ]
    inits = {"s": f32(0.5), "zero": f32([0.0, 0.0, 0.0]), "Wk": f32([[1.0], [1.0], [1.0]])}
    refused(_chain_model(nodes, inits), "kmul")


def test_scalings_onnxruntime_does_not_fuse_are_read():
    """A vector Mul (width 3) next to a MatMul, and a scalar Mul with a Relu between it and the MatMul."""
    vec = _chain_model([MUL, MATMUL], {"s": f32([0.5, 2.0, 1.0]), "Wk": f32([[1.0], [1.0], [1.0]])})
    parse_model(vec.SerializeToString())
    nodes = [
        helper.make_node("Mul", ["kc", "s"], ["k0"], name="kmul"),
        helper.make_node("Relu", ["k0"], ["k1"], name="krelu"),
        MATMUL,
    ]
    parse_model(_chain_model(nodes, {"s": f32(0.5), "Wk": f32([[1.0], [1.0], [1.0]])}).SerializeToString())


# ------------------------------------------------------------------------------ MatMul + Add fusion


def test_the_matmul_add_fusion_is_range_checked():
    """MatMul then Add may run as one Gemm (MatMulAddFusion), the bias joining the sum anywhere: with
    v = (0.2 F, 0.2 F), W = [1, -1] and b = 0.35 F the partial sum b + 0.2 F passes half the float32
    range although the MatMul's partial sums (0.2 F) and its sum plus b (0.35 F) do not."""
    big = 0.2 * FLOAT32_MAX
    net = Network(
        ("x", "x_hat"),
        (
            Affine(np.array([[1.0, -1.0]]), np.zeros(1), "matmul"),
            Affine(np.eye(1), np.array([0.35 * FLOAT32_MAX]), "bias"),
        ),
    )
    with pytest.raises(FormatError, match="beyond the float32 range"):
        analyse(net, Box([big, big], [big, big]), "z")
    # a Gemm's own bias was always summed in any order: the same bias inside it is refused the same way
    fused = Network(("x", "x_hat"), (Affine(np.array([[1.0, -1.0]]), np.array([0.35 * FLOAT32_MAX]), "gemm"),))
    with pytest.raises(FormatError, match="beyond the float32 range"):
        analyse(fused, Box([big, big], [big, big]), "z")


def test_the_matmul_add_fusion_error_is_bounded():
    """With 40 inputs and a bias of 2**20, a fused Gemm may round the bias 41 times, the separate Add
    once: the float32 bound is at least the fused Gemm's."""
    n = 40
    W = np.full((1, n), 2.0**-10)
    b = np.array([2.0**20])
    box = Box(-np.ones(n), np.ones(n))
    pair = Network(tuple(f"v{i}" for i in range(n)), (Affine(W, np.zeros(1), "matmul"), Affine(np.eye(1), b, "bias")))
    gemm = Network(pair.inputs, (Affine(W, b, "gemm"),))
    assert np.all(analyse(pair, box, "K").float32 >= analyse(gemm, box, "K").float32)


# ---------------------------------------------------------------------------------------- inputs


def test_inputs_that_round_to_infinity_in_float32_are_refused():
    """x = 2**128 is finite in float64 and infinite in float32; times 2**-100 nsr's K is 2**28 and
    onnxruntime's inf (no intermediate of nsr's is out of range). The input itself is checked now."""
    k = mlp([(np.full((1, 3), 2.0**-100), [0.0])], ("x", "x_hat", "u_hat"))
    z = mlp([(np.ones((1, 2)), [0.0])], ("x", "x_hat"))
    data = build_model(z, k, (1, 1, 1)).SerializeToString()
    top = 2.0**128
    with np.errstate(over="ignore"):
        _, ko = onnxruntime_forward(data, np.array([[top]]), np.array([[0.0]]), np.array([[0.0]]), "all")
        _, kn = onnxruntime_forward(data, np.array([[top]]), np.array([[0.0]]), np.array([[0.0]]), "none")
    assert np.isinf(ko[0, 0]) and np.isinf(kn[0, 0])
    assert np.isfinite(k.forward(np.array([[top, 0.0, 0.0]]))[0, 0])
    with pytest.raises(FormatError, match="the inputs of K"):
        analyse(k, Box([-top, -1.0, -1.0], [top, 1.0, 1.0]), "K")
    analyse(k, Box([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]), "K")


def test_a_manifest_box_reaching_half_the_float32_range_is_bad_input(tmp_path):
    for name in ("model.onnx", "manifest.json"):
        shutil.copy(LINEAR / name, tmp_path / name)
    man = json.loads((tmp_path / "manifest.json").read_text())
    man["systems"]["target"]["states"]["high"][0] = 2.0**128
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    bad_input(certify(tmp_path), "manifest.json", "systems.target.states", "float32")


def test_the_manifest_box_limit_is_half_the_float32_range():
    assert MAX_COORDINATE == RANGE_LIMIT == FLOAT32_MAX / 2
    man = json.loads((LINEAR / "manifest.json").read_text())
    man["systems"]["source"]["inputs"]["low"][0] = -RANGE_LIMIT
    with pytest.raises(FormatError, match=r"systems\.source\.inputs"):
        parse_manifest(man)
    man["systems"]["source"]["inputs"]["low"][0] = float(np.nextafter(-RANGE_LIMIT, 0.0))
    man["grid"]["input_step"] = 1e37  # (the cell count is checked too)
    parse_manifest(man)  # just below: accepted


@pytest.mark.parametrize("name", ["linear", "demo", "demo-adaptive", "pendulum"])
def test_the_shipped_examples_use_only_kept_forms(name):
    """No scaled Gemm, no scalar Mul, no MatMul: what the examples ship is read as before."""
    data = (ROOT / "examples" / name / "model.onnx").read_bytes()
    parse_model(data)
    m = onnx.load_model_from_string(data)
    ops = {n.op_type for n in m.graph.node}
    assert ops <= {"Concat", "Gemm", "Relu", "Max", "Min"}, ops
    assert not [a for n in m.graph.node for a in n.attribute if a.name in ("alpha", "beta")]


# ------------------------------------------------------------------------------------------ fuzz


@st.composite
def scaled_chains(draw):
    """Well-formed K chains whose first layer is a scaled form (a Gemm with alpha, a scalar Mul before or
    after a MatMul, the weights divided by the scale) or a tiny-weight Gemm, on boxes up to 2**128."""
    form = draw(st.sampled_from(["alpha", "mul_matmul", "matmul_mul", "tiny"]))
    s = draw(st.sampled_from([2.0**-126, 2.0**-126, 2.0**-60, 0.5, 3.0]))
    o = draw(st.integers(1, 3))
    mag = st.floats(2.0, 3.9) if form != "tiny" else st.floats(0.5, 4.0)
    W = np.array([draw(mag) * draw(st.sampled_from([-1.0, 1.0])) for _ in range(3 * o)]).reshape(o, 3)
    b = f32([draw(st.floats(-1, 1, width=32)) for _ in range(o)])
    inits = {"Wz": f32([[1.0, -1.0]]), "b": b, "W2": np.ones((1, o), np.float32)}
    if form == "alpha":
        inits["B"] = f32(W / s)
        first = [helper.make_node("Gemm", ["kc", "B", "b"], ["h"], name="kg", transB=1, alpha=s)]
    elif form == "tiny":
        inits["B"] = f32(W * 2.0**-100)
        first = [helper.make_node("Gemm", ["kc", "B", "b"], ["h"], name="kg", transB=1)]
    else:
        inits["s"], inits["B"] = f32(s), f32(W.T / s)
        pre = form == "mul_matmul"
        first = [
            helper.make_node("Mul", ["kc", "s"] if pre else ["m", "s"], ["sc"] if pre else ["p"], name="kmul"),
            helper.make_node("MatMul", ["sc", "B"] if pre else ["kc", "B"], ["p"] if pre else ["m"], name="kmm"),
            helper.make_node("Sub", ["p", "b"], ["h"], name="ksub"),
        ]
        if not pre:
            first = [first[1], first[0], first[2]]
    k_nodes = [
        *first,
        helper.make_node("Relu", ["h"], ["r"], name="krelu"),
        helper.make_node("Gemm", ["r", "W2"], ["K"], name="kout", transB=1),
    ]
    z = [helper.make_node("Gemm", ["zc", "Wz"], ["z"], name="zg", transB=1)]
    scale = draw(st.sampled_from([1.0, 1.0, 2.0**100, 2.0**126, 2.0**128]))
    return model_of(z, k_nodes, inits), scale


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(scaled_chains())
def test_fuzz_scaled_forms_are_refused_or_agree_with_onnxruntime_at_every_corner(model_and_scale):
    """nsr refuses the file (or its box), or onnxruntime, with its default optimisations and with none,
    agrees with nsr's reading within the float32 bound on random points and on every corner and edge."""
    model, scale = model_and_scale
    data = model.SerializeToString()
    try:
        _, k, _, _ = parse_model(data)
        bound = analyse(k, Box(-scale * np.ones(3), scale * np.ones(3)), "K").deployed
    except FormatError as err:
        assert "\n" not in str(err)
        return
    grid = np.stack(np.meshgrid(*[[-1.0, -0.5, 0.0, 0.5, 1.0]] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = scale * np.concatenate([np.random.default_rng(0).uniform(-1, 1, (100, 3)), grid])
    ours = k.forward(pts)
    for level in ("all", "none"):
        with np.errstate(over="ignore"):
            _, ort = onnxruntime_forward(data, pts[:, :1], pts[:, 1:2], pts[:, 2:3], level)
        assert np.all(np.abs(ours - ort) <= bound), (level, ours[~(np.abs(ours - ort) <= bound)][:3], bound)


def test_the_cross_check_also_runs_the_graph_as_written(linear_cert, monkeypatch):
    """A file whose unoptimised graph (ORT_DISABLE_ALL) means something else is caught too."""
    import certifier.run.crosscheck as X
    from certifier.load import load
    from certifier.run.engine import Options, run

    real = X.onnxruntime_forward

    def skewed(data, x, xh, uh, level="all"):
        z, k = real(data, x, xh, uh, level)
        return z, (k + 1e-3 if level == "none" else k)

    monkeypatch.setattr(X, "onnxruntime_forward", skewed)
    with pytest.raises(FormatError, match=r"output 'K'\[0\]"):
        run(load(*linear_cert), Options(workers=1))
