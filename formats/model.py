"""``model.onnx``: both networks in one ONNX graph, in a small documented op subset.

Graph inputs ``x`` (N, n), ``x_hat`` (N, nh), ``u_hat`` (N, mh), float32. Outputs ``z`` (N, 1), the
logit of V, and ``K`` (N, m), the interface, clamped into U inside the graph. Each output is a chain
that starts at a ``Concat`` of graph inputs (``x, x_hat`` for z; ``x, x_hat, u_hat`` for K) and goes
through these ops only, with every constant an initializer:

* ``Gemm`` (transA = 0, any transB, alpha, beta), ``MatMul`` by a constant, ``Add``/``Sub``/``Mul`` by
  a constant vector (input scaling and biases), ``Relu``, and the clamp: ``Clip`` with constant bounds,
  or ``Max`` with a constant followed by ``Min`` with a constant.

Anything else is refused with the node's name and op. The reader uses ``onnx.numpy_helper`` only.
See docs/formats.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from formats.errors import FormatError
from formats.network import Affine, Clamp, Layer, Network, Relu
from formats.versions import MODEL_FORMAT, MODEL_VERSION, check_version

INPUTS = ("x", "x_hat", "u_hat")
BRANCH_INPUTS = {"z": ("x", "x_hat"), "K": ("x", "x_hat", "u_hat")}
OPSET = 17
SUPPORTED = ("Concat", "Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Clip", "Max", "Min")


# ----------------------------------------------------------------------------------------- writing


def _branch_nodes(prefix: str, net: Network, out_name: str, inits: list, nodes: list) -> None:
    cur = f"{prefix}/in"
    nodes.append(helper.make_node("Concat", list(net.inputs), [cur], name=f"{prefix}/concat", axis=1))
    n_layers = len(net.layers)
    for i, layer in enumerate(net.layers):
        last = i == n_layers - 1
        if isinstance(layer, Clamp):
            lo, hi = f"{prefix}/clamp{i}_low", f"{prefix}/clamp{i}_high"
            inits.append(numpy_helper.from_array(layer.low.astype(np.float32), lo))
            inits.append(numpy_helper.from_array(layer.high.astype(np.float32), hi))
            mid = f"{prefix}/t{i}_max"
            nodes.append(helper.make_node("Max", [cur, lo], [mid], name=f"{prefix}/clamp{i}_max"))
            nxt = out_name if last else f"{prefix}/t{i}"
            nodes.append(helper.make_node("Min", [mid, hi], [nxt], name=f"{prefix}/clamp{i}_min"))
            cur = nxt
            continue
        nxt = out_name if last else f"{prefix}/t{i}"
        if isinstance(layer, Relu):
            nodes.append(helper.make_node("Relu", [cur], [nxt], name=f"{prefix}/relu{i}"))
        elif layer.kind == "scale":
            s, o = f"{prefix}/scale{i}", f"{prefix}/offset{i}"
            inits.append(numpy_helper.from_array(np.diag(layer.W).astype(np.float32), s))
            inits.append(numpy_helper.from_array(layer.b.astype(np.float32), o))
            mid = f"{prefix}/t{i}_mul"
            nodes.append(helper.make_node("Mul", [cur, s], [mid], name=f"{prefix}/scale{i}_mul"))
            nodes.append(helper.make_node("Add", [mid, o], [nxt], name=f"{prefix}/scale{i}_add"))
        else:
            w, b = f"{prefix}/W{i}", f"{prefix}/b{i}"
            inits.append(numpy_helper.from_array(layer.W.astype(np.float32), w))
            inits.append(numpy_helper.from_array(layer.b.astype(np.float32), b))
            nodes.append(helper.make_node("Gemm", [cur, w, b], [nxt], name=f"{prefix}/gemm{i}", transB=1))
        cur = nxt


def build_model(z: Network, k: Network, dims: tuple[int, int, int], metadata: dict | None = None):
    """An ``onnx.ModelProto`` holding both networks; ``dims`` = (n, nh, mh)."""
    n, nh, mh = dims
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", d]) for name, d in zip(INPUTS, (n, nh, mh))]
    outputs = [
        helper.make_tensor_value_info("z", TensorProto.FLOAT, ["N", 1]),
        helper.make_tensor_value_info("K", TensorProto.FLOAT, ["N", k.out_dim]),
    ]
    inits: list = []
    nodes: list = []
    _branch_nodes("z", z, "z", inits, nodes)
    _branch_nodes("K", k, "K", inits, nodes)
    graph = helper.make_graph(nodes, "nsr", inputs, outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="nsr")
    model.ir_version = 8
    meta = {"nsr.format": MODEL_FORMAT, "nsr.format_version": MODEL_VERSION, **(metadata or {})}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.checker.check_model(model)
    return model


def write_model(path: str | Path, z: Network, k: Network, dims: tuple[int, int, int], metadata=None) -> bytes:
    """Write ``model.onnx`` atomically (temporary name, then rename); returns the bytes written."""
    data = build_model(z, k, dims, metadata).SerializeToString()
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return data


# ----------------------------------------------------------------------------------------- reading


def _const(file: str, node, name: str, inits: dict) -> np.ndarray:
    if name not in inits:
        raise FormatError(file, f"node '{node.name}'", f"input '{name}' must be an initializer (a constant)")
    arr = inits[name]
    if not np.all(np.isfinite(arr)):
        raise FormatError(file, f"initializer '{name}'", "holds NaN or infinite values")
    return arr


def _attrs(node) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _input_dims(file: str, graph) -> dict[str, int]:
    dims = {}
    for vi in graph.input:
        if vi.name not in INPUTS:
            continue
        tt = vi.type.tensor_type
        if tt.elem_type != TensorProto.FLOAT:
            raise FormatError(file, f"input '{vi.name}'", "must be float32")
        shape = tt.shape.dim
        if len(shape) != 2 or not shape[1].HasField("dim_value"):
            raise FormatError(file, f"input '{vi.name}'", "must have shape (N, d) with a fixed d")
        dims[vi.name] = int(shape[1].dim_value)
    missing = [name for name in INPUTS if name not in dims]
    if missing:
        raise FormatError(file, "graph.input", f"missing input(s) {', '.join(missing)}")
    return dims


def _chain(file: str, graph, out_name: str, inits: dict, dims: dict[str, int]) -> Network:
    """Walk back from a graph output to its Concat and turn the nodes into layers."""
    producers = {o: node for node in graph.node for o in node.output}
    chain = []
    cur = out_name
    seen: set[int] = set()
    while True:
        if cur not in producers:
            raise FormatError(file, f"output '{out_name}'", f"tensor '{cur}' is not produced by any node")
        node = producers[cur]
        if id(node) in seen:
            raise FormatError(file, f"node '{node.name}'", "is part of a cycle")
        seen.add(id(node))
        if node.op_type not in SUPPORTED or node.domain not in ("", "ai.onnx"):
            raise FormatError(file, f"node '{node.name}'", f"unsupported op '{node.op_type}'")
        chain.append(node)
        if node.op_type == "Concat":
            break
        data = [i for i in node.input if i and i not in inits]
        if len(data) != 1:
            raise FormatError(file, f"node '{node.name}'", "must have exactly one non-constant input")
        cur = data[0]
        if cur in dims:
            raise FormatError(file, f"output '{out_name}'", "must start with a Concat of the graph inputs")
    chain.reverse()
    concat = chain[0]
    want = BRANCH_INPUTS[out_name]
    if tuple(concat.input) != want:
        raise FormatError(
            file, f"node '{concat.name}'", f"must concatenate {', '.join(want)} in that order, got {list(concat.input)}"
        )
    if _attrs(concat).get("axis", None) not in (1, -1):
        raise FormatError(file, f"node '{concat.name}'", "must concatenate on axis 1")
    dim = sum(dims[name] for name in want)
    layers: list[Layer] = []
    for node in chain[1:]:
        layer = _layer_of(file, node, inits, dim)
        if isinstance(layer, Affine):
            dim = int(layer.W.shape[0])
        layers.append(layer)
    if not any(isinstance(layer, Affine) for layer in layers):
        raise FormatError(file, f"output '{out_name}'", "has no affine layer")
    return Network(inputs=want, layers=tuple(layers))


def _attrs(node) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _vector(file: str, node, name: str, inits: dict, dim: int) -> np.ndarray:
    c = _const(file, node, name, inits).astype(np.float64)
    if c.size == 1:
        return np.full(dim, float(c.reshape(-1)[0]))
    if c.reshape(-1).size != dim or (c.ndim == 2 and c.shape[0] != 1) or c.ndim > 2:
        raise FormatError(file, f"node '{node.name}'", f"constant '{name}' of shape {c.shape} does not fit width {dim}")
    return c.reshape(-1).copy()


def _layer_of(file: str, node, inits: dict, dim: int) -> Layer:
    op = node.op_type
    at = _attrs(node)
    where = f"node '{node.name}'"
    if op == "Relu":
        return Relu(node.name)
    if op in ("Gemm", "MatMul"):
        if node.input[0] in inits or len(node.input) < 2:
            raise FormatError(file, where, f"{op}'s first input must be the data, its second a constant")
        if op == "Gemm" and at.get("transA", 0) != 0:
            raise FormatError(file, where, "Gemm with transA = 1 is not supported")
        B = _const(file, node, node.input[1], inits).astype(np.float64)
        if B.ndim != 2:
            raise FormatError(file, where, f"weight must be 2-D, got shape {B.shape}")
        W = B.T.copy() if op == "MatMul" or not at.get("transB", 0) else B.copy()
        if op == "Gemm":
            W *= float(at.get("alpha", 1.0))
        if W.shape[1] != dim:
            raise FormatError(file, where, f"expects width {W.shape[1]} but receives {dim}")
        b = np.zeros(W.shape[0])
        if op == "Gemm" and len(node.input) > 2 and node.input[2]:
            b = _vector(file, node, node.input[2], inits, W.shape[0]) * float(at.get("beta", 1.0))
        return Affine(W, b, op.lower(), node.name)
    if op in ("Add", "Sub", "Mul"):
        consts = [i for i in node.input if i in inits]
        if op == "Sub" and node.input[0] in inits:
            raise FormatError(file, where, "Sub must subtract a constant from the data")
        c = _vector(file, node, consts[0], inits, dim)
        if op == "Mul":
            return Affine(np.diag(c), np.zeros(dim), "scale", node.name)
        return Affine(np.eye(dim), -c if op == "Sub" else c, "bias", node.name)
    if op == "Clip":
        lo = (
            _vector(file, node, node.input[1], inits, dim)
            if len(node.input) > 1 and node.input[1]
            else np.full(dim, -np.inf)
        )
        hi = (
            _vector(file, node, node.input[2], inits, dim)
            if len(node.input) > 2 and node.input[2]
            else np.full(dim, np.inf)
        )
        return Clamp(lo, hi, node.name)
    c = _vector(file, node, [i for i in node.input if i in inits][0], inits, dim)
    if op == "Max":
        return Clamp(c, np.full(dim, np.inf), node.name)
    return Clamp(np.full(dim, -np.inf), c, node.name)


def parse_model(data: bytes, file: str = "model.onnx") -> tuple[Network, Network, dict[str, int], dict[str, str]]:
    """Parse ONNX bytes into (z network, K network, input dims, metadata). Raises FormatError."""
    try:
        model = onnx.load_model_from_string(data)
    except Exception as exc:  # truncated or not protobuf at all
        raise FormatError(file, None, f"is not a readable ONNX model ({type(exc).__name__})") from None
    graph = model.graph
    if len(graph.node) == 0:
        raise FormatError(file, "graph", "is empty (not an ONNX model, or truncated)")
    meta = {p.key: p.value for p in model.metadata_props}
    if "nsr.format" in meta:
        check_version(file, meta.get("nsr.format"), meta.get("nsr.format_version"), MODEL_FORMAT, MODEL_VERSION)
    inits = {}
    for t in graph.initializer:
        try:
            inits[t.name] = numpy_helper.to_array(t)
        except Exception as exc:
            raise FormatError(file, f"initializer '{t.name}'", f"cannot be read ({exc})") from None
    dims = _input_dims(file, graph)
    outs = {o.name for o in graph.output}
    for name in ("z", "K"):
        if name not in outs:
            raise FormatError(file, "graph.output", f"missing output '{name}'")
    z = _chain(file, graph, "z", inits, dims)
    k = _chain(file, graph, "K", inits, dims)
    if z.out_dim != 1:
        raise FormatError(file, "output 'z'", f"must have width 1, got {z.out_dim}")
    return z, k, dims, meta


def read_model(path: str | Path) -> tuple[Network, Network, dict[str, int], dict[str, str], bytes]:
    """Read ``model.onnx`` from disk; also returns the raw bytes (for hashing and onnxruntime)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(path.name, None, f"cannot be read ({exc.strerror})") from None
    z, k, dims, meta = parse_model(data, path.name)
    return z, k, dims, meta, data


def clamp_range(net: Network) -> tuple[np.ndarray, np.ndarray] | None:
    """The output range forced by the clamps that end ``net`` (None when it does not end in one)."""
    trailing = []
    for layer in reversed(net.layers):
        if not isinstance(layer, Clamp):
            break
        trailing.append(layer)
    if not trailing:
        return None
    lo = np.full(net.out_dim, -np.inf)
    hi = np.full(net.out_dim, np.inf)
    for layer in reversed(trailing):
        lo = np.minimum(np.maximum(lo, layer.low), layer.high)
        hi = np.minimum(np.maximum(hi, layer.low), layer.high)
    return lo, hi


def onnxruntime_forward(data: bytes, x: np.ndarray, xh: np.ndarray, uh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate the model with onnxruntime (float32), for cross-checks."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    sess = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    feeds = {"x": x.astype(np.float32), "x_hat": xh.astype(np.float32), "u_hat": uh.astype(np.float32)}
    z, k = sess.run(["z", "K"], feeds)
    return z.astype(np.float64), k.astype(np.float64)
