"""Loading a certificate from its files alone: model.onnx, manifest.json and the case they name.

Bad input (unreadable, malformed, unsupported, or an ONNX graph whose meaning differs from nsr's
reading of it) raises FormatError: exit 3. A certificate that is well-formed but bound to other weights
or other dynamics is not bad input: it loads, and check C1 fails it.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import cases
from cases.system import Pair, System
from formats.errors import FormatError
from formats.manifest import Manifest, SystemSpec, read_manifest
from formats.model import onnxruntime_forward, read_model
from formats.network import Network

CROSSCHECK_POINTS = 256


@dataclass
class Loaded:
    model_path: Path
    manifest_path: Path
    model_bytes: bytes
    model_sha256: str
    manifest_sha256: str
    manifest: Manifest
    z: Network
    k: Network
    model_dims: dict[str, int]
    pair: Pair
    case_sha256: str
    manifest_text: str = ""
    crosscheck_max_diff: float = 0.0


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def with_spec(system: System, spec: SystemSpec) -> System:
    """The case's dynamics with the manifest's boxes and constants (what the certificate uses)."""
    return dataclasses.replace(
        system, states=spec.states, initial=spec.initial, inputs=spec.inputs, lipschitz=spec.lipschitz
    )


def load(model_path: str | Path, manifest_path: str | Path) -> Loaded:
    model_path, manifest_path = Path(model_path), Path(manifest_path)
    manifest = read_manifest(manifest_path)
    z, k, dims, _meta, data = read_model(model_path)
    try:
        pair = cases.load(manifest.case, manifest.constants or None)
        case_sha = cases.source_sha256(pair)
    except cases.CaseError as exc:
        raise FormatError(manifest_path.name, "pair.case", str(exc)) from None
    loaded = Loaded(
        model_path=model_path,
        manifest_path=manifest_path,
        model_bytes=data,
        model_sha256=sha256(data),
        manifest_sha256=sha256(manifest_path.read_bytes()),
        manifest=manifest,
        z=z,
        k=k,
        model_dims=dims,
        pair=pair,
        case_sha256=case_sha,
        manifest_text=manifest_path.read_text(encoding="utf-8"),
    )
    loaded.crosscheck_max_diff = crosscheck(loaded)
    return loaded


def crosscheck(loaded: Loaded, seed: int = 0) -> float:
    """Compare nsr's NumPy reading of the graph with onnxruntime on sample inputs.

    Disagreement means the file means something nsr does not understand: bad input. The tolerance
    allows for onnxruntime's float32 arithmetic (relative 1e-4 of the output scale).
    """
    rng = np.random.default_rng(seed)
    d = loaded.model_dims
    m = loaded.manifest

    def sample(spec_box, dim):
        if spec_box.dim == dim:
            return spec_box.sample(rng, CROSSCHECK_POINTS)
        return rng.uniform(-1.0, 1.0, size=(CROSSCHECK_POINTS, dim))

    x = sample(m.target.states, d["x"]).astype(np.float32).astype(np.float64)
    xh = sample(m.source.states, d["x_hat"]).astype(np.float32).astype(np.float64)
    uh = sample(m.source.inputs, d["u_hat"]).astype(np.float32).astype(np.float64)
    try:
        z_ort, k_ort = onnxruntime_forward(loaded.model_bytes, x, xh, uh)
    except Exception as exc:
        raise FormatError(
            loaded.model_path.name,
            None,
            f"onnxruntime cannot run it ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})",
        ) from None
    z_np = loaded.z.forward(np.concatenate([x, xh], axis=1))
    k_np = loaded.k.forward(np.concatenate([x, xh, uh], axis=1))
    worst = 0.0
    for name, a, b in (("z", z_np, z_ort), ("K", k_np, k_ort)):
        if a.shape != b.shape:
            raise FormatError(
                loaded.model_path.name,
                f"output '{name}'",
                f"has shape {b.shape} in onnxruntime, {a.shape} in nsr's reading",
            )
        scale = 1.0 + float(np.max(np.abs(a)))
        diff = float(np.max(np.abs(a - b)))
        if not np.isfinite(diff) or diff > 1e-4 * scale:
            raise FormatError(
                loaded.model_path.name,
                f"output '{name}'",
                f"onnxruntime and nsr's reading of the graph disagree by {diff:.3g}: the graph means something nsr does not understand",
            )
        worst = max(worst, diff)
    return worst
