"""Writing a certificate (model.onnx + manifest.json) for a pair, with hashes and provenance.

Used by the trainer's export, the hand-written example and the tests. Both files are written to
temporary names first and renamed, so a crash never leaves a half-written certificate.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import platform
from pathlib import Path

from cases.registry import source_sha256
from cases.system import Pair, System
from formats.files import write_bytes_atomic
from formats.manifest import Grid, Manifest, SystemSpec, write_manifest
from formats.model import build_model
from formats.network import Network
from formats.versions import MANIFEST_VERSION


def system_spec(sys: System) -> SystemSpec:
    return SystemSpec(sys.states, sys.initial, sys.inputs, sys.lipschitz)


def manifest_reference(pair: Pair, out_dir: Path) -> str:
    """The case reference as the manifest stores it: a ``file.py:attr`` path relative to the manifest's
    folder (where the certifier resolves it), anything else as given."""
    ref = pair.reference or pair.name
    target, _, attr = (ref, ":", "make") if ref.endswith(".py") else ref.rpartition(":")  # file.py: file.py:make
    if not target.endswith(".py"):
        return ref
    rel = os.path.relpath(Path(pair.source_file).resolve(), out_dir.resolve())
    return f"{Path(rel).as_posix()}:{attr}"


def provenance(extra: dict | None = None) -> dict:
    import numpy
    import onnx

    from formats import __version__ as nsr_version

    libs = {"python": platform.python_version(), "numpy": numpy.__version__, "onnx": onnx.__version__}
    return {
        "tool": "nsr",
        "version": nsr_version,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "libraries": libs,
        **(extra or {}),
    }


def write_certificate(
    out_dir: str | Path,
    pair: Pair,
    z: Network,
    k: Network,
    *,
    epsilon: float,
    grid: Grid,
    delta: float = 1e-6,
    training: dict | None = None,
    claims: dict | None = None,
    extra_provenance: dict | None = None,
    target: SystemSpec | None = None,
    source: SystemSpec | None = None,
) -> tuple[Path, Path]:
    """Write ``out_dir/model.onnx`` and ``out_dir/manifest.json``; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_bytes = build_model(z, k, (pair.target.n, pair.source.n, pair.source.m)).SerializeToString()
    manifest = Manifest(
        case=manifest_reference(pair, out),
        constants=pair.constants,
        source_sha256=source_sha256(pair),
        target=target or system_spec(pair.target),
        source=source or system_spec(pair.source),
        epsilon=epsilon,
        delta=delta,
        grid=grid,
        model_sha256=hashlib.sha256(model_bytes).hexdigest(),
        model_file="model.onnx",
        training=training or {},
        claims=claims or {},
        provenance=provenance(extra_provenance),
        format_version=MANIFEST_VERSION,
    )
    model_path, manifest_path = out / "model.onnx", out / "manifest.json"
    write_bytes_atomic(model_path, model_bytes)
    write_manifest(manifest_path, manifest)
    return model_path, manifest_path
