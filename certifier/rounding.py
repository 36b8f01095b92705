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
from formats.network import FLOAT32_MAX, TINY, U32, U64, Network

# onnxruntime's graph optimisations may fold a scaling or a bias into the next Gemm, rounding those
# weights once more in float32; each such extra rounding is far smaller than the gamma_k term of the
# layer it joins, so doubling the float32 bound covers it.
FUSION = 2.0
# Any intermediate (a partial sum included) must stay below this: half the float32 range, so that the
# rounding on top of the bound cannot reach infinity either.
RANGE_LIMIT = FLOAT32_MAX / 2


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


def analyse(net: Network, box: Box, name: str, file: str = "model.onnx") -> NetworkRounding:
    """Range safety and rounding bounds of ``net`` on inputs in ``box``; FormatError when out of range."""
    lo, hi = box.low.astype(np.float64), box.high.astype(np.float64)
    mag = np.maximum(np.abs(lo), np.abs(hi))
    e32 = mag * U32 + TINY[U32]  # rounding the inputs to float32
    e64 = np.zeros_like(mag)
    peak = 0.0
    for i, layer in enumerate(net.layers):
        reach = layer.magnitude(e32, mag)
        top = float(np.max(reach)) if reach.size else 0.0
        if not top < RANGE_LIMIT:  # also catches inf and NaN
            where = f"node '{layer.node}'" if getattr(layer, "node", "") else f"layer {i} of {name}"
            raise FormatError(
                file,
                where,
                f"can reach {top:.3g} on the boxes the checks use ({name} over {box}), beyond the float32 range: "
                "its float32 evaluation may overflow where nsr's float64 one does not",
            )
        peak = max(peak, top)
        e32 = layer.float_error(e32, mag, U32)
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
