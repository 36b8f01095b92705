"""Round trips and validation of model.onnx and manifest.json."""

from __future__ import annotations

import copy
import json
import warnings

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from formats.errors import FormatError
from formats.manifest import parse_manifest, read_manifest
from formats.model import build_model, onnxruntime_forward, parse_model, read_model
from formats.network import mlp
from formats.versions import NewerMinorVersion


def random_nets(rng, n=3, nh=2, mh=1, m=2, width=16):
    def layers(sizes):
        return [(rng.normal(size=(o, i)) / np.sqrt(i), rng.normal(size=o) * 0.1) for i, o in zip(sizes[:-1], sizes[1:])]

    z = mlp(layers([n + nh, width, width, 1]), ("x", "x_hat"))
    k = mlp(layers([n + nh + mh, width, m]), ("x", "x_hat", "u_hat"), clamp=(-np.ones(m), np.ones(m)))
    return z, k


def test_model_round_trip_agrees_with_onnxruntime():
    rng = np.random.default_rng(0)
    z, k = random_nets(rng)
    data = build_model(z, k, (3, 2, 1)).SerializeToString()
    z2, k2, dims, meta = parse_model(data)
    assert dims == {"x": 3, "x_hat": 2, "u_hat": 1}
    assert meta["nsr.format"] == "nsr-model"
    x, xh, uh = rng.uniform(-1, 1, (500, 3)), rng.uniform(-1, 1, (500, 2)), rng.uniform(-1, 1, (500, 1))
    x, xh, uh = (a.astype(np.float32).astype(np.float64) for a in (x, xh, uh))
    zo, ko = onnxruntime_forward(data, x, xh, uh)
    zn = z2.forward(np.concatenate([x, xh], 1))
    kn = k2.forward(np.concatenate([x, xh, uh], 1))
    assert np.max(np.abs(zn - zo)) < 1e-6 and np.max(np.abs(kn - ko)) < 1e-6
    # The weights read back are the float32 weights written.
    for a, b in zip(z.affine_layers(), z2.affine_layers()):
        np.testing.assert_array_equal(a.W.astype(np.float32).astype(np.float64), b.W)
    assert np.all(np.abs(kn) <= 1.0)


def _graph_with(node, extra_inits=()):
    """A tiny valid-looking model whose z branch contains ``node`` after the concat."""
    x = helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, ["N", 1])
    xh = helper.make_tensor_value_info("x_hat", onnx.TensorProto.FLOAT, ["N", 1])
    uh = helper.make_tensor_value_info("u_hat", onnx.TensorProto.FLOAT, ["N", 1])
    zo = helper.make_tensor_value_info("z", onnx.TensorProto.FLOAT, ["N", 1])
    ko = helper.make_tensor_value_info("K", onnx.TensorProto.FLOAT, ["N", 1])
    W = numpy_helper.from_array(np.ones((1, 2), np.float32), "W")
    Wk = numpy_helper.from_array(np.ones((1, 3), np.float32), "Wk")
    nodes = [
        helper.make_node("Concat", ["x", "x_hat"], ["c"], name="n0", axis=1),
        node,
        helper.make_node("Gemm", ["t", "W"], ["z"], name="n2", transB=1),
        helper.make_node("Concat", ["x", "x_hat", "u_hat"], ["ck"], name="k0", axis=1),
        helper.make_node("Gemm", ["ck", "Wk"], ["K"], name="k1", transB=1),
    ]
    g = helper.make_graph(nodes, "g", [x, xh, uh], [zo, ko], initializer=[W, Wk, *extra_inits])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_unsupported_op_is_refused_by_node_name():
    data = _graph_with(helper.make_node("Tanh", ["c"], ["t"], name="n3"))
    with pytest.raises(FormatError, match=r"model.onnx: node 'n3' unsupported op 'Tanh'"):
        parse_model(data)


def test_nan_weight_is_refused():
    rng = np.random.default_rng(0)
    z, k = random_nets(rng)
    model = build_model(z, k, (3, 2, 1))
    init = model.graph.initializer[0]
    arr = numpy_helper.to_array(init).copy()
    arr.flat[0] = np.nan
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    with pytest.raises(FormatError, match=f"initializer '{init.name}' holds NaN"):
        parse_model(model.SerializeToString())


def test_truncated_model_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    z, k = random_nets(rng)
    data = build_model(z, k, (3, 2, 1)).SerializeToString()
    p = tmp_path / "model.onnx"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="model.onnx"):
        read_model(p)


def test_wrong_concat_order_is_refused():
    data = _graph_with(helper.make_node("Relu", ["c"], ["t"], name="n1"))
    m = onnx.load_model_from_string(data)
    m.graph.node[0].input[:] = ["x_hat", "x"]
    with pytest.raises(FormatError, match="node 'n0' must concatenate x, x_hat"):
        parse_model(m.SerializeToString())


def good_manifest(linear_cert):
    return json.loads(linear_cert[1].read_text())


def test_manifest_round_trip(linear_cert):
    m = read_manifest(linear_cert[1])
    again = parse_manifest(json.loads(json.dumps(m.to_json())))
    assert again == m


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("grid.state_step", -0.1, "grid.state_step must be > 0, got -0.1"),
        ("grid.state_step", "0.1", 'grid.state_step must be a finite number, got "0.1"'),
        ("epsilon", None, "epsilon is missing"),
        ("systems.target.states.low", [1.5, 0.0], "systems.target.states.low[0] = 1.5 is above high[0] = 1.2"),
        ("systems.target.states.low", [0.0, 2.0], "systems.target.states.low[1] = 2.0 is above high[1] = 1.0"),
        ("systems.source.lipschitz.x", -1, "systems.source.lipschitz.x must be >= 0, got -1"),
        ("model.sha256", "abc", "model.sha256 must be a lowercase hex sha256"),
        ("format_version", "2.0", "format_version major version 2 is not supported"),
        ("format", "other", "format must be 'nsr-manifest'"),
        ("pair", None, "pair is missing"),
    ],
)
def test_manifest_errors_name_the_field(linear_cert, path, value, message):
    obj = copy.deepcopy(good_manifest(linear_cert))
    *parents, last = path.split(".")
    node = obj
    for p in parents:
        node = node[p]
    if value is None:
        del node[last]
    else:
        node[last] = value
    with pytest.raises(FormatError) as err:
        parse_manifest(obj)
    assert str(err.value).startswith("manifest.json: ")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_newer_minor_version_warns(linear_cert):
    obj = good_manifest(linear_cert)
    obj["format_version"] = "1.7"
    obj["a_field_from_the_future"] = 1
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parse_manifest(obj)
    assert any(issubclass(w.category, NewerMinorVersion) for w in caught)


def test_not_json(tmp_path):
    p = tmp_path / "manifest.json"
    p.write_text("{ not json")
    with pytest.raises(FormatError, match="manifest.json: is not valid JSON"):
        read_manifest(p)
