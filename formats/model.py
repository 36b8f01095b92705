"""``model.onnx``: both networks in one ONNX graph, in a small documented op subset, read strictly.

Graph inputs ``x`` (N, n), ``x_hat`` (N, nh), ``u_hat`` (N, mh), float32. Outputs ``z`` (N, 1), the
logit of V, and ``K`` (N, m), the interface, clamped into U inside the graph. Each output is a chain
that starts at a ``Concat`` of graph inputs (``x, x_hat`` for z; ``x, x_hat, u_hat`` for K) and goes
through the ops of ``READERS`` only, every constant a dense float32 initializer.

The reader is strict because a PASS is only a proof about the graph onnxruntime runs if nsr's reading
of it is exactly onnxruntime's: it runs ``onnx.checker`` first, refuses default-domain opsets below 13
(the older Clip, Max and Min read their bounds differently), every op outside the table, every
attribute its reader does not know, arities other than the op's, sparse initializers, external data,
initializers that are also graph inputs, non-float32 constants, constants whose broadcast would change
a shape, tensors produced twice, and nodes or outputs off the two chains. It also refuses the forms
whose float32 order onnxruntime's optimiser may change in ways nsr does not bound: Gemm alpha or beta
other than 1, a one-element Mul next to a MatMul or Gemm (docs/formats.md, "Orders and fusions").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import AttributeProto, TensorProto, helper, numpy_helper

from formats.errors import FormatError
from formats.network import Affine, Clamp, Layer, Network, Relu, is_identity
from formats.versions import MODEL_FORMAT, MODEL_VERSION, check_version

INPUTS = ("x", "x_hat", "u_hat")
BRANCH_INPUTS = {"z": ("x", "x_hat"), "K": ("x", "x_hat", "u_hat")}
OPSET = 17  # what the writer uses
MIN_OPSET = 13  # Clip's bounds became inputs in 11, Max/Min/Gemm/Relu reached their current form by 13

# ----------------------------------------------------------------------------------------- writing


def inward_float32(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clamp bounds as float32 numbers inside [low, high]: float32(0.3) > 0.3 would put K outside U."""
    lo = np.asarray(low, np.float64).astype(np.float32)
    hi = np.asarray(high, np.float64).astype(np.float32)
    lo = np.where(lo.astype(np.float64) < low, np.nextafter(lo, np.float32(np.inf)), lo)
    hi = np.where(hi.astype(np.float64) > high, np.nextafter(hi, np.float32(-np.inf)), hi)
    return lo.astype(np.float32), hi.astype(np.float32)


def _branch_nodes(prefix: str, net: Network, out_name: str, inits: list, nodes: list) -> None:
    cur = f"{prefix}/in"
    nodes.append(helper.make_node("Concat", list(net.inputs), [cur], name=f"{prefix}/concat", axis=1))
    n_layers = len(net.layers)
    for i, layer in enumerate(net.layers):
        last = i == n_layers - 1
        nxt = out_name if last else f"{prefix}/t{i}"
        if isinstance(layer, Clamp):
            lo, hi = f"{prefix}/clamp{i}_low", f"{prefix}/clamp{i}_high"
            low32, high32 = inward_float32(layer.low, layer.high)
            inits.append(numpy_helper.from_array(low32, lo))
            inits.append(numpy_helper.from_array(high32, hi))
            mid = f"{prefix}/t{i}_max"
            nodes.append(helper.make_node("Max", [cur, lo], [mid], name=f"{prefix}/clamp{i}_max"))
            nodes.append(helper.make_node("Min", [mid, hi], [nxt], name=f"{prefix}/clamp{i}_min"))
        elif isinstance(layer, Relu):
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
    from formats.files import write_bytes_atomic

    data = build_model(z, k, dims, metadata).SerializeToString()
    write_bytes_atomic(path, data)
    return data


# ----------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Node:
    """A node as a reader sees it: its inputs split into the one data tensor and the constants."""

    file: str
    proto: onnx.NodeProto
    attrs: dict
    width: int  # width of the data input
    consts: dict  # input position -> float64 array

    @property
    def where(self) -> str:
        return f"node '{self.proto.name}'"

    def refuse(self, message: str) -> FormatError:
        return FormatError(self.file, self.where, message)

    def const(self, pos: int) -> np.ndarray:
        return self.consts[pos]

    def vector(self, pos: int, width: int | None = None) -> np.ndarray:
        """A constant broadcast against (N, width) without changing the shape: (), (1,), (w,), (1, 1), (1, w)."""
        c = self.const(pos)
        w = self.width if width is None else width
        ok = c.ndim == 0 or (c.ndim == 1 and c.shape[0] in (1, w))
        ok = ok or (c.ndim == 2 and c.shape[0] == 1 and c.shape[1] in (1, w))
        if not ok:
            raise self.refuse(
                f"constant '{self.proto.input[pos]}' of shape {list(c.shape)} does not broadcast to width {w} without changing the shape"
            )
        return np.broadcast_to(c.reshape(-1), (w,)).astype(np.float64).copy()


@dataclass(frozen=True)
class OpRule:
    """What one op may look like: input count (min, max, optional trailing inputs may be empty), the
    positions that must be data or constants, its attributes with their types, and its reader."""

    arity: tuple[int, int]
    data: tuple[int, ...]  # positions that may hold the data tensor (exactly one of them does)
    attrs: dict[str, int]  # name -> AttributeProto type
    read: Callable[[Node], Layer | None]


def _gemm(node: Node) -> Layer:
    at = node.attrs
    if at.get("transA", 0) != 0:
        raise node.refuse("Gemm with transA = 1 is not supported (the data must be the first operand)")
    if at.get("transB", 0) not in (0, 1):
        raise node.refuse(f"transB must be 0 or 1, got {at['transB']}")
    for key in ("alpha", "beta"):
        # onnxruntime computes alpha (B v) and beta C: the unscaled B v may overflow (or lose everything
        # to underflow) where nsr's alpha B does not. Scaled Gemms are refused, not bounded.
        if float(at.get(key, 1.0)) != 1.0:
            raise node.refuse(
                f"Gemm with {key} = {at[key]!r} is not supported ({key} must be 1: fold it into the constant)"
            )
    B = node.const(1)
    if B.ndim != 2:
        raise node.refuse(f"weight must be 2-D, got shape {list(B.shape)}")
    W = B.T if not at.get("transB", 0) else B
    if W.shape[1] != node.width:
        raise node.refuse(f"expects width {W.shape[1]} but receives {node.width}")
    b = np.zeros(W.shape[0])
    if 2 in node.consts:
        b = node.vector(2, W.shape[0])
    return Affine(W.copy(), b, "gemm", node.proto.name)


def _matmul(node: Node) -> Layer:
    B = node.const(1)
    if B.ndim != 2:
        raise node.refuse(f"weight must be 2-D, got shape {list(B.shape)} (a 1-D operand changes the rank)")
    if B.shape[0] != node.width:
        raise node.refuse(f"expects width {B.shape[0]} but receives {node.width}")
    return Affine(B.T.copy(), np.zeros(B.shape[1]), "matmul", node.proto.name)


def _const_pos(node: Node) -> int:
    return next(iter(node.consts))


def _add(node: Node) -> Layer:
    return Affine(np.eye(node.width), node.vector(_const_pos(node)), "bias", node.proto.name)


def _sub(node: Node) -> Layer:
    return Affine(np.eye(node.width), -node.vector(1), "bias", node.proto.name)


def _mul(node: Node) -> Layer:
    return Affine(np.diag(node.vector(_const_pos(node))), np.zeros(node.width), "scale", node.proto.name)


def _relu(node: Node) -> Layer:
    return Relu(node.proto.name)


def _bound(node: Node, pos: int, default: float) -> np.ndarray:
    if pos not in node.consts:
        return np.full(node.width, default)
    c = node.const(pos)
    if c.ndim != 0:
        raise node.refuse(f"Clip's bound '{node.proto.input[pos]}' must be a scalar (shape []), got {list(c.shape)}")
    return np.full(node.width, float(c))


def _clip(node: Node) -> Layer:
    lo, hi = _bound(node, 1, -np.inf), _bound(node, 2, np.inf)
    if np.any(lo > hi):
        raise node.refuse("Clip's min is above its max")
    return Clamp(lo, hi, node.proto.name)


def _max(node: Node) -> Layer:
    return Clamp(node.vector(_const_pos(node)), np.full(node.width, np.inf), node.proto.name)


def _min(node: Node) -> Layer:
    return Clamp(np.full(node.width, -np.inf), node.vector(_const_pos(node)), node.proto.name)


FLOAT, INT = AttributeProto.FLOAT, AttributeProto.INT
# The op subset: the table's keys are the allowed ops (Concat starts each chain and has no reader).
READERS: dict[str, OpRule] = {
    "Concat": OpRule((1, 3), (), {"axis": INT}, lambda node: None),
    "Gemm": OpRule((2, 3), (0,), {"alpha": FLOAT, "beta": FLOAT, "transA": INT, "transB": INT}, _gemm),
    "MatMul": OpRule((2, 2), (0,), {}, _matmul),
    "Add": OpRule((2, 2), (0, 1), {}, _add),
    "Sub": OpRule((2, 2), (0,), {}, _sub),
    "Mul": OpRule((2, 2), (0, 1), {}, _mul),
    "Relu": OpRule((1, 1), (0,), {}, _relu),
    "Clip": OpRule((1, 3), (0,), {}, _clip),
    "Max": OpRule((2, 2), (0, 1), {}, _max),
    "Min": OpRule((2, 2), (0, 1), {}, _min),
}


def _name(node, index: int) -> str:
    return node.name or f"#{index}"


def _attributes(file: str, node, rule: OpRule) -> dict:
    out = {}
    for a in node.attribute:
        if a.name not in rule.attrs:
            raise FormatError(
                file, f"node '{node.name}'", f"attribute '{a.name}' is not read by nsr for {node.op_type}"
            )
        if a.type != rule.attrs[a.name]:
            raise FormatError(file, f"node '{node.name}'", f"attribute '{a.name}' has the wrong type")
        if a.ref_attr_name:
            raise FormatError(file, f"node '{node.name}'", f"attribute '{a.name}' refers to a function attribute")
        out[a.name] = helper.get_attribute_value(a)
    return out


def _initializers(file: str, graph) -> dict[str, np.ndarray]:
    if len(graph.sparse_initializer):
        raise FormatError(file, f"sparse_initializer '{graph.sparse_initializer[0].values.name}'", "is not supported")
    graph_inputs = {vi.name for vi in graph.input}
    inits: dict[str, np.ndarray] = {}
    for t in graph.initializer:
        where = f"initializer '{t.name}'"
        if t.name in inits:
            raise FormatError(file, where, "is defined twice")
        if t.name in graph_inputs:
            raise FormatError(file, where, "is also a graph input (onnxruntime would let a caller replace it)")
        if t.data_location == TensorProto.EXTERNAL or len(t.external_data):
            raise FormatError(file, where, "uses external data (everything must be inside model.onnx)")
        if t.data_type != TensorProto.FLOAT:
            raise FormatError(file, where, f"must be float32, got {TensorProto.DataType.Name(t.data_type)}")
        if t.HasField("segment"):
            raise FormatError(file, where, "is segmented")
        if t.raw_data and len(t.float_data):
            raise FormatError(file, where, "holds both raw_data and float_data")
        try:
            arr = numpy_helper.to_array(t)
        except Exception as exc:
            raise FormatError(file, where, f"cannot be read ({exc})") from None
        if arr.dtype != np.float32:
            raise FormatError(file, where, f"must be float32, got {arr.dtype}")
        if not np.all(np.isfinite(arr)):
            raise FormatError(file, where, "holds NaN or infinite values")
        tiny = (arr != 0) & (np.abs(arr) < np.finfo(np.float32).tiny)
        if np.any(tiny):  # a runtime with denormals-are-zero reads them as 0: w v is lost whole, |w| |v| <= 1
            i = int(np.flatnonzero(tiny)[0])
            raise FormatError(
                file,
                where,
                f"holds the subnormal float32 {float(arr.flat[i])!r} at flat index {i}: constants must be 0 or "
                "normal (a runtime that treats subnormals as zero computes another network)",
            )
        inits[t.name] = arr.astype(np.float64)
    return inits


def _input_dims(file: str, graph) -> dict[str, int]:
    names = [vi.name for vi in graph.input]
    extra = [n for n in names if n not in INPUTS]
    if extra:
        raise FormatError(file, "graph.input", f"has input(s) {', '.join(extra)} besides x, x_hat, u_hat")
    if len(set(names)) != len(names):
        raise FormatError(file, "graph.input", "names an input twice")
    dims = {}
    for vi in graph.input:
        tt = vi.type.tensor_type
        if not vi.type.HasField("tensor_type") or tt.elem_type != TensorProto.FLOAT:
            raise FormatError(file, f"input '{vi.name}'", "must be a float32 tensor")
        shape = tt.shape.dim
        if len(shape) != 2 or not shape[1].HasField("dim_value") or shape[1].dim_value < 1:
            raise FormatError(file, f"input '{vi.name}'", "must have shape (N, d) with a fixed d")
        if shape[0].HasField("dim_value"):
            raise FormatError(file, f"input '{vi.name}'", "must have a symbolic batch dimension (N), not a fixed one")
        dims[vi.name] = int(shape[1].dim_value)
    missing = [name for name in INPUTS if name not in dims]
    if missing:
        raise FormatError(file, "graph.input", f"missing input(s) {', '.join(missing)}")
    return dims


def _outputs(file: str, graph) -> None:
    names = [o.name for o in graph.output]
    if sorted(names) != ["K", "z"]:
        raise FormatError(file, "graph.output", f"must be exactly z and K, got {names}")
    for o in graph.output:
        tt = o.type.tensor_type
        if tt.elem_type != TensorProto.FLOAT or len(tt.shape.dim) not in (0, 2):
            raise FormatError(file, f"output '{o.name}'", "must be a float32 tensor of shape (N, d)")


def _model_level(file: str, model) -> None:
    """Everything outside the nodes that could change what onnxruntime runs."""
    ops = [o for o in model.opset_import if o.domain in ("", "ai.onnx")]
    if not ops:
        raise FormatError(file, "opset_import", "has no default-domain opset")
    if len(ops) > 1:  # onnxruntime may take another entry than nsr: each op's meaning depends on the one used
        raise FormatError(
            file,
            "opset_import",
            f"names the default domain {len(ops)} times (versions {', '.join(str(o.version) for o in ops)}): "
            "exactly one is allowed",
        )
    version = ops[0].version
    newest = onnx.defs.onnx_opset_version()
    if version < MIN_OPSET:
        raise FormatError(file, "opset_import", f"opset {version} is below {MIN_OPSET} (re-export with opset >= 13)")
    if version > newest:
        raise FormatError(file, "opset_import", f"opset {version} is newer than this onnx knows ({newest})")
    if len(model.functions):
        raise FormatError(file, f"function '{model.functions[0].name}'", "model-local functions are not supported")
    if len(model.training_info):
        raise FormatError(file, "training_info", "is not supported")
    if len(model.configuration):
        raise FormatError(file, "configuration", "is not supported")
    if len(model.graph.quantization_annotation):
        raise FormatError(file, "graph.quantization_annotation", "is not supported")
    for vi in model.graph.value_info:
        if vi.type.tensor_type.elem_type != TensorProto.FLOAT:
            raise FormatError(file, f"value_info '{vi.name}'", "must be a float32 tensor")


def _chain(file: str, graph, out_name: str, inits: dict, dims: dict[str, int], producers: dict) -> tuple[Network, set]:
    """Walk back from a graph output to its Concat and turn the nodes into layers."""
    chain = []
    cur = out_name
    seen: set[int] = set()
    while True:
        if cur not in producers:
            raise FormatError(file, f"output '{out_name}'", f"tensor '{cur}' is not produced by any node")
        index, node = producers[cur]
        if index in seen:
            raise FormatError(file, f"node '{node.name}'", "is part of a cycle")
        seen.add(index)
        chain.append(node)
        if node.op_type == "Concat":
            break
        rule = READERS[node.op_type]
        data = [(pos, name) for pos, name in enumerate(node.input) if name and name not in inits]
        if len(data) != 1 or data[0][0] not in rule.data:
            raise FormatError(file, f"node '{node.name}'", "must have exactly one data input, in a data position")
        cur = data[0][1]
        if cur in dims:
            raise FormatError(file, f"output '{out_name}'", "must start with a Concat of the graph inputs")
    chain.reverse()
    concat = chain[0]
    want = BRANCH_INPUTS[out_name]
    if tuple(concat.input) != want:
        raise FormatError(
            file, f"node '{concat.name}'", f"must concatenate {', '.join(want)} in that order, got {list(concat.input)}"
        )
    if _attributes(file, concat, READERS["Concat"]).get("axis") not in (1, -1):
        raise FormatError(file, f"node '{concat.name}'", "must concatenate on axis 1")
    width = sum(dims[name] for name in want)
    layers: list[Layer] = []
    for proto in chain[1:]:
        rule = READERS[proto.op_type]
        consts = {pos: inits[name] for pos, name in enumerate(proto.input) if name and name in inits}
        node = Node(file, proto, _attributes(file, proto, rule), width, consts)
        layer = rule.read(node)
        if isinstance(layer, Affine):
            if layer.out_dim == 0:  # an empty layer: every bound over its outputs would be over nothing
                raise node.refuse("has output width 0 (a layer needs at least one unit)")
            width = layer.out_dim
        layers.append(layer)
    if not any(isinstance(layer, Affine) for layer in layers):
        raise FormatError(file, f"output '{out_name}'", "has no affine layer")
    _no_scalar_next_to_matmul(file, chain[1:], layers, inits)
    return Network(inputs=want, layers=tuple(layers)), seen


def _neighbour(layers: list[Layer], i: int, step: int) -> int | None:
    """The next layer from ``i`` in direction ``step`` that is not an identity (which onnxruntime may drop)."""
    j = i + step
    while 0 <= j < len(layers) and is_identity(layers[j]):
        j += step
    return j if 0 <= j < len(layers) else None


def _no_scalar_next_to_matmul(file: str, protos: list, layers: list[Layer], inits: dict) -> None:
    """Refuse a Mul by a one-element constant next to a MatMul or Gemm (identities between them do not
    count). onnxruntime's MatMulScaleFusion folds such scalings, leading and trailing, into one alpha of a
    FusedMatMul that it applies after the products: the unscaled products and partial sums may overflow,
    or underflow and then be scaled up, where nsr's separate layers stay in range and accurate."""
    for i, (proto, layer) in enumerate(zip(protos, layers)):
        if proto.op_type != "Mul" or is_identity(layer):
            continue
        const = next(inits[name] for name in proto.input if name in inits)
        if const.size != 1:
            continue
        for j in (_neighbour(layers, i, -1), _neighbour(layers, i, 1)):
            if j is not None and protos[j].op_type in ("MatMul", "Gemm"):
                raise FormatError(
                    file,
                    f"node '{proto.name}'",
                    f"multiplies by a one-element constant next to {protos[j].op_type} '{protos[j].name}': onnxruntime "
                    "may apply that scaling after the products (fold it into the weights instead)",
                )


def _nodes(file: str, graph, inits: dict, dims: dict) -> dict:
    """Check every node against its op's rule; the producer of each tensor (exactly one)."""
    producers: dict[str, tuple[int, onnx.NodeProto]] = {}
    for index, node in enumerate(graph.node):
        if not node.name:
            node.name = _name(node, index)
        where = f"node '{node.name}'"
        if node.domain not in ("", "ai.onnx") or node.op_type not in READERS:
            raise FormatError(
                file, where, f"unsupported op '{node.op_type}'" + (f" (domain '{node.domain}')" if node.domain else "")
            )
        if node.overload or len(node.device_configurations):
            raise FormatError(file, where, "overloads and device configurations are not supported")
        rule = READERS[node.op_type]
        lo, hi = rule.arity
        if not lo <= len(node.input) <= hi:
            raise FormatError(file, where, f"{node.op_type} takes {lo}-{hi} inputs here, got {len(node.input)}")
        required = lo if node.op_type != "Concat" else len(node.input)
        if any(not name for name in node.input[:required]):
            raise FormatError(file, where, f"{node.op_type} has an empty required input")
        if len(node.output) != 1 or not node.output[0]:
            raise FormatError(file, where, "must have exactly one output")
        out = node.output[0]
        if out in producers:
            raise FormatError(file, where, f"produces '{out}', which node '{producers[out][1].name}' also produces")
        if out in inits or out in dims:
            raise FormatError(file, where, f"produces '{out}', which is also an initializer or a graph input")
        _attributes(file, node, rule)
        if node.op_type == "Concat" and "axis" not in {a.name for a in node.attribute}:
            raise FormatError(file, where, "Concat needs its axis attribute")
        producers[out] = (index, node)
    return producers


def parse_model(data: bytes, file: str = "model.onnx") -> tuple[Network, Network, dict[str, int], dict[str, str]]:
    """Parse ONNX bytes into (z network, K network, input dims, metadata). Raises FormatError."""
    try:
        model = onnx.load_model_from_string(data)
    except Exception as exc:  # truncated or not protobuf at all
        raise FormatError(file, None, f"is not a readable ONNX model ({type(exc).__name__})") from None
    graph = model.graph
    if len(graph.node) == 0:
        raise FormatError(file, "graph", "is empty (not an ONNX model, or truncated)")
    _model_level(file, model)
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise FormatError(file, None, f"fails onnx.checker ({first})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if "nsr.format" in meta:
        check_version(file, meta.get("nsr.format"), meta.get("nsr.format_version"), MODEL_FORMAT, MODEL_VERSION)
    inits = _initializers(file, graph)
    dims = _input_dims(file, graph)
    _outputs(file, graph)
    producers = _nodes(file, graph, inits, dims)
    z, z_nodes = _chain(file, graph, "z", inits, dims, producers)
    k, k_nodes = _chain(file, graph, "K", inits, dims, producers)
    off = [graph.node[i].name for i in range(len(graph.node)) if i not in z_nodes | k_nodes]
    if off:
        raise FormatError(file, f"node '{off[0]}'", "is on neither the z nor the K chain")
    if z_nodes & k_nodes:
        raise FormatError(file, "graph", "the z and K chains share nodes")
    used = {name for node in graph.node for name in node.input}
    unused = [name for name in inits if name not in used]
    if unused:
        raise FormatError(file, f"initializer '{unused[0]}'", "is not used by any node")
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


OPTIMISATIONS = ("all", "none")  # onnxruntime's default graph optimisations, and none


def onnxruntime_forward(
    data: bytes, x: np.ndarray, xh: np.ndarray, uh: np.ndarray, optimisation: str = "all"
) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate the model with onnxruntime (float32 inputs), for cross-checks; ``optimisation`` "all" is
    its default (ORT_ENABLE_ALL, which fuses nodes), "none" is ORT_DISABLE_ALL (the nodes as written)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    level = ort.GraphOptimizationLevel
    opts.graph_optimization_level = {"all": level.ORT_ENABLE_ALL, "none": level.ORT_DISABLE_ALL}[optimisation]
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    sess = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    feeds = {"x": x.astype(np.float32), "x_hat": xh.astype(np.float32), "u_hat": uh.astype(np.float32)}
    z, k = sess.run(["z", "K"], feeds)
    return z.astype(np.float64), k.astype(np.float64)
