"""Shared fixtures: the hand-written linear certificate and its planted-bug variants."""

from __future__ import annotations

import hashlib
import json
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

# The linear certificate on a grid twice as coarse as the example's: it still passes (25,000 cells
# instead of 100,000, about 2 s instead of 9), for tests that need a run, not the example's figures.
COARSE = {"state_step": 0.04, "input_step": 0.04, "initial_step": 0.04}


@pytest.fixture(scope="session")
def linear_cert(tmp_path_factory):
    """A freshly built hand-written linear certificate: (model path, manifest path)."""
    from build_linear import build

    return build(tmp_path_factory.mktemp("linear"))


def build_linear(tmp_path, **bugs):
    from build_linear import build

    return build(tmp_path, **bugs)


def tent_z(b: float, w: float = 1e-3, a: float = 1.5):
    """For the linear pair: z = 0.7 - |x_hat-ish face| - a tent(x_hat; b, w), below 0 for every witness on
    (b - w, b + w): a claim 1 (C2) false inside an initial cell, away from its grid points."""
    import numpy as np

    from formats.network import mlp

    W1 = np.array([[0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    b1 = np.array([0, 0, -b + w, -b, -b - w])
    W2 = np.array([[-1.0, -1.0, -a / w, 2 * a / w, -a / w]])
    return mlp([(W1, b1), (W2, np.array([0.7]))], ("x", "x_hat"))


def write_model(folder: Path, data: bytes, manifest_from: Path | None = None) -> bytes:
    """A planted model: ``data`` as folder/model.onnx, and folder/manifest.json (read from
    ``manifest_from``, else from the folder) re-pinned to its sha256, so only the model differs."""
    (folder / "model.onnx").write_bytes(data)
    man = json.loads(((manifest_from or folder) / "manifest.json").read_text())
    man["model"]["sha256"] = hashlib.sha256(data).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(man))
    return data


@pytest.fixture(autouse=True)
def _signal_handlers_restored():
    """Each test leaves SIGINT and SIGTERM as it found them: a test that stops a run in-process (the
    first signal makes the CLI ignore further ones) must not leave later tests' subprocesses deaf to
    Ctrl-C (they inherit an ignored signal)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        if signal.getsignal(s) is not handler and handler is not None:
            signal.signal(s, handler)
