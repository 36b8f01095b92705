"""Feed-forward ReLU networks as nsr reads them from ONNX: a chain of affine maps, ReLUs and clamps.

Weights are stored as float32 in the file and held here as float64 (the certifier's arithmetic).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Affine:
    """``v -> W v + b`` with ``W`` of shape (out, in). ``kind`` says what node it came from."""

    W: np.ndarray
    b: np.ndarray
    kind: str = "gemm"
    node: str = ""


@dataclass(frozen=True)
class Relu:
    node: str = ""


@dataclass(frozen=True)
class Clamp:
    """Coordinate-wise ``min(max(v, low), high)``; 1-Lipschitz per coordinate."""

    low: np.ndarray
    high: np.ndarray
    node: str = ""


Layer = Affine | Relu | Clamp
BLOCK = 1024


@dataclass(frozen=True)
class Network:
    """A chain of layers applied to the concatenation of named graph inputs."""

    inputs: tuple[str, ...]
    layers: tuple[Layer, ...] = field(default_factory=tuple)

    @property
    def in_dim(self) -> int:
        for layer in self.layers:
            if isinstance(layer, Affine):
                return int(layer.W.shape[1])
        raise ValueError("network has no affine layer")

    @property
    def out_dim(self) -> int:
        for layer in reversed(self.layers):
            if isinstance(layer, Affine):
                return int(layer.W.shape[0])
        raise ValueError("network has no affine layer")

    def affine_layers(self) -> list[Affine]:
        return [layer for layer in self.layers if isinstance(layer, Affine)]

    def final_clamp(self) -> Clamp | None:
        """The clamp that ends the network, if it ends in one."""
        return self.layers[-1] if self.layers and isinstance(self.layers[-1], Clamp) else None

    def forward(self, v: np.ndarray) -> np.ndarray:
        """Evaluate on rows of ``v`` (N, in_dim), in float64.

        Rows go through the layers in blocks of exactly ``BLOCK`` rows (the last one padded), so a
        row's result does not depend on how many rows came with it: BLAS picks other kernels for
        small batches, whose rounding differs. This is what makes certifier results identical for
        every chunk size.
        """
        v = np.asarray(v, dtype=np.float64)
        n = v.shape[0]
        if n == 0:
            return np.zeros((0, self.out_dim))
        pad = (-n) % BLOCK
        if pad:
            v = np.concatenate([v, np.zeros((pad, v.shape[1]))])
        out = np.concatenate([self._forward(v[i : i + BLOCK]) for i in range(0, v.shape[0], BLOCK)])
        return out[:n]

    def _forward(self, v: np.ndarray) -> np.ndarray:
        out = v
        for layer in self.layers:
            if isinstance(layer, Affine):
                out = out @ layer.W.T
                out += layer.b
            elif isinstance(layer, Relu):
                np.maximum(out, 0.0, out=out)
            else:
                out = np.minimum(np.maximum(out, layer.low), layer.high)
        return out


def mlp(weights: list[tuple[np.ndarray, np.ndarray]], inputs: tuple[str, ...], clamp=None) -> Network:
    """A ReLU MLP from (W, b) pairs, ReLU between affine layers, an optional final clamp (low, high)."""
    layers: list[Layer] = []
    for i, (W, b) in enumerate(weights):
        layers.append(Affine(np.asarray(W, np.float64), np.asarray(b, np.float64).reshape(-1)))
        if i < len(weights) - 1:
            layers.append(Relu())
    if clamp is not None:
        layers.append(Clamp(np.asarray(clamp[0], np.float64), np.asarray(clamp[1], np.float64)))
    return Network(inputs=inputs, layers=tuple(layers))
