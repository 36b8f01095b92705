"""nsr's file formats: the certificate manifest, the ONNX model layout, and the report.

Numpy and onnx only (no torch): another tool can write a certificate that nsr-certify accepts by
following docs/formats.md.
"""

__version__ = "0.1.0"

from formats.errors import FormatError
from formats.manifest import Grid, Manifest, SystemSpec, parse_manifest, read_manifest, write_manifest
from formats.model import build_model, parse_model, read_model, write_model
from formats.network import Affine, Clamp, Network, Relu, mlp

__all__ = [
    "Affine",
    "Clamp",
    "FormatError",
    "Grid",
    "Manifest",
    "Network",
    "Relu",
    "SystemSpec",
    "build_model",
    "mlp",
    "parse_manifest",
    "parse_model",
    "read_manifest",
    "read_model",
    "write_manifest",
    "write_model",
]
