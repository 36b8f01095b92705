"""Shared fixtures: the hand-written linear certificate and its planted-bug variants."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))


@pytest.fixture(scope="session")
def linear_cert(tmp_path_factory):
    """A freshly built hand-written linear certificate: (model path, manifest path)."""
    from build_linear import build

    return build(tmp_path_factory.mktemp("linear"))


def build_linear(tmp_path, **bugs):
    from build_linear import build

    return build(tmp_path, **bugs)
