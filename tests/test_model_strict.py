"""The strict ONNX reader: every graph nsr accepts means to onnxruntime what it means to nsr.

Planted the way a hostile reviewer would (each one passed the old reader), then a hypothesis fuzz that
builds random chains (ops, opsets, attribute forms, shapes, constants, sparse or dense) and asserts:
nsr refuses the file, or nsr's reading and onnxruntime agree within the a priori float32 bound on every
sampled point.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from cases.system import Box
from certifier.bounds.rounding import analyse
from formats.errors import FormatError
from formats.model import build_model, clamp_range, inward_float32, onnxruntime_forward, parse_model
from formats.network import mlp

F = TensorProto.FLOAT


def model_of(z_nodes, k_nodes, inits, opset=17, sparse=(), extra_inputs=(), dims=(1, 1, 1)):
    """A model with the given chains after the two Concats (``zc`` and ``kc`` are their outputs)."""
    n, nh, mh = dims
    ins = [
        helper.make_tensor_value_info("x", F, ["N", n]),
        helper.make_tensor_value_info("x_hat", F, ["N", nh]),
        helper.make_tensor_value_info("u_hat", F, ["N", mh]),
        *extra_inputs,
    ]
    outs = [helper.make_tensor_value_info("z", F, ["N", 1]), helper.make_tensor_value_info("K", F, ["N", None])]
    nodes = [
        helper.make_node("Concat", ["x", "x_hat"], ["zc"], name="zcat", axis=1),
        *z_nodes,
        helper.make_node("Concat", ["x", "x_hat", "u_hat"], ["kc"], name="kcat", axis=1),
        *k_nodes,
    ]
    g = helper.make_graph(nodes, "g", ins, outs, initializer=[numpy_helper.from_array(v, k) for k, v in inits.items()])
    g.sparse_initializer.extend(sparse)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    return m


def f32(a):
    return np.asarray(a, dtype=np.float32)


Z_GEMM = helper.make_node("Gemm", ["zc", "Wz"], ["z"], name="zg", transB=1)
K_GEMM = helper.make_node("Gemm", ["kc", "Wk"], ["kt"], name="kg", transB=1)
BASE = {"Wz": f32([[1.0, -1.0]]), "Wk": f32([[0.5, 0.5, 0.5]])}


def clamp_nodes(*nodes):
    return [K_GEMM, *nodes]


def refused(model, match: str | None = None):
    with pytest.raises(FormatError, match=match) as err:
        parse_model(model.SerializeToString())
    assert "\n" not in str(err.value)
    return str(err.value)


def test_the_base_model_is_read():
    m = model_of(
        [Z_GEMM],
        clamp_nodes(helper.make_node("Clip", ["kt", "lo", "hi"], ["K"], name="kclip")),
        {**BASE, "lo": f32(-1.0).reshape(()), "hi": f32(1.0).reshape(())},
    )
    z, k, dims, _ = parse_model(m.SerializeToString())
    assert dims == {"x": 1, "x_hat": 1, "u_hat": 1}
    assert clamp_range(k)[0].tolist() == [-1.0] and clamp_range(k)[1].tolist() == [1.0]


def test_opset_10_clip_with_attribute_bounds_is_refused():
    """Opset 10's Clip takes min/max as attributes: the old reader read it as the identity."""
    clip = helper.make_node("Clip", ["kt"], ["K"], name="kclip", min=-1.0, max=1.0)
    refused(model_of([Z_GEMM], clamp_nodes(clip), BASE, opset=10), "opset 10 is below 13")


def test_clip_attributes_are_refused_at_any_opset():
    clip = helper.make_node("Clip", ["kt"], ["K"], name="kclip", min=-1.0, max=1.0)
    refused(model_of([Z_GEMM], clamp_nodes(clip), BASE, opset=13))


def test_max_with_three_inputs_is_refused():
    """Max(x, a, b) is max of all three: the old reader kept one constant."""
    mx = helper.make_node("Max", ["kt", "a", "b"], ["K"], name="kmax")
    refused(model_of([Z_GEMM], clamp_nodes(mx), {**BASE, "a": f32([-1.0]), "b": f32([0.5])}), "kmax")


def test_a_sparse_initializer_is_refused():
    """onnxruntime used a sparse initializer sharing a dense one's name; nsr ignored it."""
    sparse = helper.make_sparse_tensor(
        numpy_helper.from_array(f32(2.0), "Wk"), numpy_helper.from_array(np.array([0], np.int64), "Wk_i"), [1, 3]
    )
    refused(
        model_of([Z_GEMM], [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)], BASE, sparse=[sparse])
    )


def test_an_initializer_that_is_also_a_graph_input_is_refused():
    extra = [helper.make_tensor_value_info("Wz", F, [1, 2])]
    refused(
        model_of(
            [Z_GEMM], [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)], BASE, extra_inputs=extra
        )
    )


def test_external_data_is_refused(tmp_path):
    m = model_of([Z_GEMM], [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)], BASE)
    t = next(t for t in m.graph.initializer if t.name == "Wk")
    t.data_location = TensorProto.EXTERNAL
    t.external_data.add(key="location", value="weights.bin")
    t.ClearField("raw_data")
    refused(m)


def test_a_double_constant_is_refused():
    m = model_of([Z_GEMM], [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)], BASE)
    m.graph.initializer.append(numpy_helper.from_array(np.array([1.0]), "unused64"))
    refused(m)


def test_a_node_off_the_two_chains_is_refused():
    stray = helper.make_node("Relu", ["zc"], ["stray"], name="stray")
    refused(
        model_of([Z_GEMM, stray], [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)], BASE), "stray"
    )


def test_an_unknown_attribute_is_refused():
    relu = helper.make_node("Relu", ["kt"], ["K"], name="kr", alpha=0.5)
    refused(model_of([Z_GEMM], clamp_nodes(relu), BASE))


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 1), (3, 1)])
def test_a_constant_whose_broadcast_changes_the_shape_is_refused(shape):
    add = helper.make_node("Add", ["kt", "c"], ["K"], name="kadd")
    refused(model_of([Z_GEMM], clamp_nodes(add), {**BASE, "c": np.ones(shape, np.float32)}))


def test_an_add_with_one_input_is_refused_as_bad_input():
    add = helper.make_node("Add", ["kt"], ["K"], name="kadd")
    refused(model_of([Z_GEMM], clamp_nodes(add), BASE))


def test_a_clip_with_a_vector_bound_is_refused():
    clip = helper.make_node("Clip", ["kt", "lo"], ["K"], name="kclip")
    refused(model_of([Z_GEMM], clamp_nodes(clip), {**BASE, "lo": f32([-1.0])}), "must be a scalar")


def test_an_unused_initializer_is_refused():
    refused(
        model_of(
            [Z_GEMM],
            [helper.make_node("Gemm", ["kc", "Wk"], ["K"], name="kg", transB=1)],
            {**BASE, "spare": f32([1.0])},
        ),
        "spare",
    )


def test_intermediates_beyond_the_float32_range_are_refused():
    """A hidden unit scaled by 1e38 twice is finite in float64 and infinite in float32."""
    z = mlp(
        [(np.array([[1e38, 0.0]]), [0.0]), (np.array([[1e38]]), [0.0]), (np.array([[1e-38]]), [0.0])], ("x", "x_hat")
    )
    with pytest.raises(FormatError, match="beyond the float32 range"):
        analyse(z, Box([-1.0, -1.0], [1.0, 1.0]), "z")


def test_clamp_bounds_are_written_inward():
    """float32(0.3) > 0.3: the writer rounds inward, so K's clamp lies inside U = [-0.3, 0.3]."""
    lo, hi = inward_float32(np.array([-0.3]), np.array([0.3]))
    assert float(lo[0]) >= -0.3 and float(hi[0]) <= 0.3
    assert float(np.float32(0.3)) > 0.3  # what the writer used to store
    z = mlp([(np.ones((1, 2)), [0.0])], ("x", "x_hat"))
    k = mlp([(np.ones((1, 3)), [0.0])], ("x", "x_hat", "u_hat"), clamp=(np.array([-0.3]), np.array([0.3])))
    _, k2, _, _ = parse_model(build_model(z, k, (1, 1, 1)).SerializeToString())
    lo, hi = clamp_range(k2)
    assert lo[0] >= -0.3 and hi[0] <= 0.3


# ------------------------------------------------------------------------------------------ fuzz


def _layer(draw, prefix: str, i: int, cur: str, width: int, inits: dict):
    """One random node (sometimes malformed); returns (nodes, new tensor, new width)."""
    out = f"{prefix}{i}"
    ops = ["Gemm", "Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Relu", "Clip", "Max", "Min"]
    first = draw(st.sampled_from(["Gemm", "Gemm", *SCALED, None])) if i == 0 else None
    kind = first or draw(st.sampled_from([*ops * 4, "ClipAttr", *SCALED * 4]))
    name = f"{prefix}n{i}"
    val = st.floats(-4, 4, allow_nan=False, width=32)
    if kind in SCALED:  # a scalar Mul next to a MatMul, the weights divided by it (issue 16)
        s = draw(st.sampled_from(SCALES))
        inits[f"{name}s"] = np.array(s, np.float32).reshape(draw(st.sampled_from([(), (1,), (1, 1)])))
        o = draw(st.integers(1, 4))
        big = st.floats(2, 3.9).map(lambda v: v * draw(st.sampled_from([-1.0, 1.0])))  # so v W / s can overflow
        W = np.array(draw(st.lists(big, min_size=o * width, max_size=o * width))).reshape(width, o)
        inits[f"{name}W"] = (W / s).astype(np.float32)
        mul = [cur, f"{name}s"] if draw(st.booleans()) else [f"{name}s", cur]
        if kind == "ScaleMatMul":
            nodes = [helper.make_node("Mul", mul, [f"{out}m"], name=f"{name}mul")]
            nodes.append(helper.make_node("MatMul", [f"{out}m", f"{name}W"], [f"{out}p"], name=name))
        else:
            nodes = [helper.make_node("MatMul", [cur, f"{name}W"], [f"{out}m"], name=name)]
            nodes.append(
                helper.make_node(
                    "Mul", [f"{out}m", mul[1] if mul[0] == cur else mul[0]], [f"{out}p"], name=f"{name}mul"
                )
            )
        inits[f"{name}b"] = np.full((o,), draw(val), np.float32)
        nodes.append(
            helper.make_node(draw(st.sampled_from(["Sub", "Add"])), [f"{out}p", f"{name}b"], [out], name=f"{name}b")
        )
        return nodes, out, o
    if kind in ("Gemm", "MatMul"):
        o = draw(st.integers(1, 4))
        trans = draw(st.sampled_from([0, 1])) if kind == "Gemm" else 0
        shape = (o, width) if trans else (width, o)
        W = np.array(draw(st.lists(val, min_size=o * width, max_size=o * width)), np.float32).reshape(shape)
        W = W * np.float32(draw(st.sampled_from([1.0, 1.0, 2.0**-100])))  # tiny weights admit huge boxes
        inits[f"{name}W"] = W
        ins = [cur, f"{name}W"]
        attrs = {}
        if kind == "Gemm":
            attrs = {"transB": trans}
            if draw(st.booleans()):
                attrs["alpha"] = draw(st.sampled_from([1.0, 0.5, -2.0, 0.3, *SCALES]))
                if attrs["alpha"] < 1e-30:  # weights large enough that B v can overflow
                    W = (np.where(W < 0, -1.0, 1.0) * np.clip(np.abs(W), 2.0, 3.9)).astype(np.float32)
                inits[f"{name}W"] = (W / np.float32(attrs["alpha"])).astype(np.float32)  # alpha B is W
            if draw(st.booleans()):
                bshape = draw(st.sampled_from([(o,), (1, o), (), (1,)] * 3 + [(2, o)]))
                inits[f"{name}b"] = np.full(bshape, draw(val), np.float32)
                ins.append(f"{name}b")
                if draw(st.booleans()):
                    attrs["beta"] = draw(st.sampled_from([1.0, 0.5, 3.0]))
        return [helper.make_node(kind, ins, [out], name=name, **attrs)], out, o
    if kind in ("Add", "Sub", "Mul", "Max", "Min"):
        cshape = draw(st.sampled_from([(), (1,), (width,), (1, width), (1, 1)] * 3 + [(2, width), (1, 1, width)]))
        inits[f"{name}c"] = np.array(np.full(cshape, draw(val)), np.float32)
        ins = [cur, f"{name}c"]
        if draw(st.booleans()):
            ins.reverse()
        if kind in ("Max", "Min") and draw(st.integers(0, 4)) == 0:
            inits[f"{name}d"] = f32(draw(val))
            ins.append(f"{name}d")
        return [helper.make_node(kind, ins, [out], name=name)], out, width
    if kind == "Relu":
        return [helper.make_node("Relu", [cur], [out], name=name)], out, width
    if kind == "ClipAttr":
        return [helper.make_node("Clip", [cur], [out], name=name, min=-1.0, max=1.0)], out, width
    lo, hi = sorted([draw(val), draw(val)])
    bshape = draw(st.sampled_from([(), (), (1,)]))
    inits[f"{name}lo"], inits[f"{name}hi"] = np.full(bshape, lo, np.float32), np.full(bshape, hi, np.float32)
    ins = [cur, draw(st.sampled_from([f"{name}lo", ""])), f"{name}hi"]
    return [helper.make_node("Clip", ins, [out], name=name)], out, width


SCALED = ("ScaleMatMul", "MatMulScale")
SCALES = [2.0**-126] * 3 + [2.0**-60, 0.5, 3.0, 2.0**60]
# Input boxes [-scale, scale]: ordinary, large, and near (or past) half the float32 range.
BOX_SCALES = [1.0] * 4 + [2.0**60, 2.0**100, 2.0**126, 2.0**128, 2.0**128]


@st.composite
def random_models(draw):
    inits: dict = {}
    chains = []
    for prefix, cur, width in (("z", "zc", 2), ("k", "kc", 3)):
        nodes = []
        for i in range(draw(st.integers(1, 4))):
            new, cur, width = _layer(draw, prefix, i, cur, width, inits)
            nodes += new
        if prefix == "z":  # end in one output
            inits["zW"] = np.ones((width, 1), np.float32)
            nodes.append(helper.make_node("MatMul", [cur, "zW"], ["z"], name="zlast"))
        else:
            nodes.append(helper.make_node("Relu", [cur], ["K"], name="klast"))
        chains.append(nodes)
    opset = draw(st.sampled_from([17] * 6 + [13] * 3 + [10, 11]))
    sparse = []
    if draw(st.integers(0, 9)) == 0:
        name = next(iter(inits))
        sparse = [
            helper.make_sparse_tensor(
                numpy_helper.from_array(f32(1.0), name),
                numpy_helper.from_array(np.array([0], np.int64), f"{name}_i"),
                list(inits[name].shape) or [1],
            )
        ]
    return model_of(chains[0], chains[1], inits, opset=opset, sparse=sparse), draw(st.sampled_from(BOX_SCALES))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(random_models())
def test_fuzz_either_refused_or_agreeing_with_onnxruntime_within_the_float32_bound(model_and_scale):
    """On random points, every corner and the points of every edge of the box, with onnxruntime's
    default graph optimisations and with none: a file nsr reads agrees within the bound everywhere."""
    model, scale = model_and_scale
    data = model.SerializeToString()
    try:
        z, k, dims, _ = parse_model(data)
    except FormatError as err:
        assert "\n" not in str(err)
        return
    box = Box(-scale * np.ones(3), scale * np.ones(3))
    try:
        rz, rk = analyse(z, Box(-scale * np.ones(2), scale * np.ones(2)), "z"), analyse(k, box, "K")
    except FormatError:
        return  # refused as out of float32 range
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[[-1.0, -0.5, 0.0, 0.5, 1.0]] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = scale * np.concatenate([rng.uniform(-1, 1, (200, 3)), grid])
    zn, kn = z.forward(pts[:, :2]), k.forward(pts)
    for level in ("all", "none"):
        try:
            zo, ko = onnxruntime_forward(data, pts[:, :1], pts[:, 1:2], pts[:, 2:3], level)
        except Exception:
            return  # nsr refuses what onnxruntime cannot run (certifier.run.crosscheck: bad input)
        assert zn.shape == zo.shape and kn.shape == ko.shape
        assert np.all(np.abs(zn - zo) <= rz.deployed), (level, np.max(np.abs(zn - zo)), rz.deployed)
        assert np.all(np.abs(kn - ko) <= rk.deployed), (level, np.max(np.abs(kn - ko)), rk.deployed)


def test_the_float32_bound_holds_where_float32_loses_most():
    """K = relu(v + M) - M with M = 2**20: onnxruntime's float32 loses up to M 2**-24 = 0.06; the
    bound covers it on dense points and is within a small factor of what is seen."""
    M = 2.0**20
    k = mlp([(np.ones((1, 3)), [M]), (np.ones((1, 1)), [-M])], ("x", "x_hat", "u_hat"))
    z = mlp([(np.ones((1, 2)), [0.0])], ("x", "x_hat"))
    data = build_model(z, k, (1, 1, 1)).SerializeToString()
    _, k2, _, _ = parse_model(data)
    bound = analyse(k2, Box(-np.ones(3), np.ones(3)), "K").deployed
    pts = np.random.default_rng(1).uniform(-1, 1, (20000, 3))
    _, ko = onnxruntime_forward(data, pts[:, :1], pts[:, 1:2], pts[:, 2:3])
    diff = np.abs(k2.forward(pts) - ko)
    assert np.all(diff <= bound) and diff.max() > bound[0] / 100
