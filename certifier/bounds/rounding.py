"""The networks as deployed and as evaluated: float32 range safety and a priori rounding-error bounds.

For each network and the box of inputs the checks rely on, propagate through the layers (see
``formats.network``) an outward-rounded interval of every intermediate and a bound on how far a float
evaluation can be from the exact one:

* ``float32``: any IEEE float32 evaluation of the chain (onnxruntime's, whatever its summation order
  or fusions), inputs rounded to float32 first, against the exact value at the unrounded input;
* ``float64``: nsr's own float64 evaluation against the exact value.

A network whose intermediates can leave the float32 range on those boxes is refused (bad input,
naming the layer): its float32 evaluation may be inf or NaN where nsr's float64 one is finite.
K is what gets deployed: its ``float32 + float64`` bound goes into kappa. z is never deployed: its
``float64`` bound goes into every comparison of z. Both bounds also set the onnxruntime cross-check's
tolerance. The derivation is in docs/certificate-spec.md (repair 12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cases.system import Box
from formats.errors import FormatError
from formats.network import RANGE_LIMIT, TINY, U32, U64, Affine, Layer, Network, is_identity

# A margin on the float32 bound. Every order and fusion onnxruntime's optimiser applies to the accepted
# forms is bounded explicitly (see ``analyse`` and docs/formats.md, "Orders and fusions"); the factor is
# kept on top of that, not relied on.
FUSION = 2.0


@dataclass(frozen=True)
class NetworkRounding:
    """Rounding bounds of one network over one input box (per output coordinate)."""

    name: str
    box: Box
    float32: np.ndarray  # |float32 evaluation at float32(v) - exact value at v|
    float64: np.ndarray  # |nsr's float64 evaluation at v - exact value at v|
    peak: float  # the largest magnitude any intermediate of a float32 evaluation can reach

    @property
    def deployed(self) -> np.ndarray:
        """|float32 evaluation at float32(v) - nsr's float64 evaluation at v|, per output."""
        return self.float32 + self.float64

    def to_json(self) -> dict:
        return {
            "network": self.name,
            "box": self.box.to_json(),
            "float32_error": self.float32.tolist(),
            "float64_error": self.float64.tolist(),
            "float32_vs_float64": self.deployed.tolist(),
            "peak_intermediate": self.peak,
        }


def _in_range(reach: np.ndarray, where: str, name: str, box: Box, file: str) -> float:
    """The largest entry of ``reach``; FormatError unless it is below half the float32 range."""
    top = float(np.max(reach)) if reach.size else 0.0
    if not top < RANGE_LIMIT:  # also catches inf and NaN
        raise FormatError(
            file,
            where,
            f"can reach {top:.3g} on the boxes the checks use ({name} over {box}), beyond the float32 range: "
            "its float32 evaluation may overflow where nsr's float64 one does not",
        )
    return top


def _unfused_matmul(layer: Layer) -> bool:
    """A MatMul (or a Gemm without bias) that onnxruntime's MatMulAddFusion may merge with a following Add."""
    return isinstance(layer, Affine) and layer.kind in ("matmul", "gemm") and not np.any(layer.b)


def analyse(net: Network, box: Box, name: str, file: str = "model.onnx") -> NetworkRounding:
    """Range safety and rounding bounds of ``net`` on inputs in ``box``; FormatError when out of range.

    The float32 bound and the range check hold for nsr's order of the layers and for onnxruntime's
    fusion of a MatMul with the bias Add after it (identities between them may be dropped first) into
    one Gemm, whose bias then joins the sum in any position: both are bounded, the larger kept."""
    lo, hi = box.low.astype(np.float64), box.high.astype(np.float64)
    mag = np.maximum(np.abs(lo), np.abs(hi))
    e32 = mag * U32 + TINY[U32]  # rounding the inputs to float32: valid as they stay below the range limit
    peak = _in_range(mag + e32, f"the inputs of {name}", name, box, file)
    e64 = np.zeros_like(mag)
    pending = None  # (MatMul layer, its input's e32 and magnitude) while a bias may still fuse into it
    for i, layer in enumerate(net.layers):
        where = f"node '{layer.node}'" if getattr(layer, "node", "") else f"layer {i} of {name}"
        peak = max(peak, _in_range(layer.magnitude(e32, mag), where, name, box, file))
        fused32 = None
        if pending is not None and isinstance(layer, Affine) and layer.kind == "bias":
            mm, e_in, mag_in = pending
            fused = Affine(mm.W, layer.b, "gemm", layer.node)  # W v + b, the bias summed in any order
            peak = max(peak, _in_range(fused.magnitude(e_in, mag_in), where, name, box, file))
            fused32 = fused.float_error(e_in, mag_in, U32)
        if _unfused_matmul(layer):
            pending = (layer, e32, mag)
        elif not is_identity(layer):
            pending = None
        e32 = layer.float_error(e32, mag, U32)
        if fused32 is not None:
            e32 = np.maximum(e32, fused32)
        e64 = layer.float_error(e64, mag, U64)
        lo, hi = layer.interval(lo, hi)
        mag = np.maximum(np.abs(lo), np.abs(hi))
    return NetworkRounding(name, box, e32 * FUSION, e64, peak)


def joint(*boxes: Box) -> Box:
    return Box(np.concatenate([b.low for b in boxes]), np.concatenate([b.high for b in boxes]))


@dataclass(frozen=True)
class Rounding:
    """Both networks' bounds on the boxes the checks use."""

    z: NetworkRounding
    k: NetworkRounding

    @property
    def z_error(self) -> float:
        """What nsr's float64 z may be off by: kept on every comparison of z."""
        return float(np.max(self.z.float64))

    @property
    def k_error(self) -> float:
        """What the deployed float32 K may differ from nsr's float64 K by: added to kappa."""
        return float(np.max(self.k.deployed))

    def to_json(self) -> dict:
        return {
            "z": self.z.to_json(),
            "K": self.k.to_json(),
            "z_error_used": self.z_error,
            "K_error_used": self.k_error,
            "note": "K's bound (any float32 evaluation, inputs rounded to float32, vs nsr's float64 one) is added "
            "to kappa, so the claim holds for float32 inference of K; z's float64 bound is kept on every "
            "comparison of z",
        }


def network_rounding(z: Network, k: Network, target, source, source_reach: float) -> Rounding:
    """Bounds over the boxes the checks use: K over X x Xh x Uh (every related pair and input), z over
    X x (Xh enlarged by ``source_reach``), which holds every point where a passing check compares z:
    cell centres, witnesses and initial cells, and the source successors that are not exempt."""
    zbox = joint(target.states, source.states.enlarged(source_reach))
    kbox = joint(target.states, source.states, source.inputs)
    return Rounding(analyse(z, zbox, "z"), analyse(k, kbox, "K"))
