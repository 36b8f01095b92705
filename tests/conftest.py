"""Shared fixtures: the hand-written linear certificate and its planted-bug variants."""

from __future__ import annotations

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
