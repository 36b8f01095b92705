"""Loading a certificate from its files alone: model.onnx, manifest.json and the case they name.

Bad input (unreadable, malformed, unsupported) raises FormatError: exit 3. A certificate that is
well-formed but bound to other weights or other dynamics is not bad input: it loads, and check C1
fails it. The case file's sha256 is compared with the manifest *before* the file is executed: a file
that does not match is never run (``pair`` is then None and C1 fails).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import cases
from cases.registry import CaseHashMismatch
from cases.system import Pair, System
from certifier.cover.grids import Grids
from formats.errors import FormatError
from formats.manifest import Manifest, SystemSpec, read_manifest
from formats.model import read_model
from formats.network import Network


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
    pair: Pair | None  # None: the case file does not match the manifest and was not executed
    case_sha256: str
    grids: Grids
    case_file: str = ""
    manifest_text: str = ""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def with_spec(system: System, spec: SystemSpec) -> System:
    """The case's dynamics with the manifest's boxes and constants (what the certificate uses)."""
    return dataclasses.replace(
        system, states=spec.states, initial=spec.initial, inputs=spec.inputs, lipschitz=spec.lipschitz
    )


def load_pair(manifest: Manifest, manifest_path: Path) -> tuple[Pair | None, str, str]:
    """The manifest's pair, its file and the file's sha256; the pair is None when the hash differs."""
    base = manifest_path.resolve().parent
    try:
        pair = cases.load(manifest.case, manifest.constants or None, expect_sha256=manifest.source_sha256, base=base)
    except CaseHashMismatch as exc:
        return None, str(exc.path), exc.actual
    except cases.CaseError as exc:
        raise FormatError(manifest_path.name, "pair.case", str(exc)) from None
    return pair, pair.source_file, cases.source_sha256(pair)


def load(model_path: str | Path, manifest_path: str | Path) -> Loaded:
    model_path, manifest_path = Path(model_path), Path(manifest_path)
    manifest = read_manifest(manifest_path)
    z, k, dims, _meta, data = read_model(model_path)
    pair, case_file, case_sha = load_pair(manifest, manifest_path)
    raw = manifest_path.read_bytes()
    return Loaded(
        model_path=model_path,
        manifest_path=manifest_path,
        model_bytes=data,
        model_sha256=sha256(data),
        manifest_sha256=sha256(raw),
        manifest=manifest,
        z=z,
        k=k,
        model_dims=dims,
        pair=pair,
        case_sha256=case_sha,
        grids=Grids.of_manifest(manifest),
        case_file=case_file,
        manifest_text=raw.decode("utf-8"),
    )
