"""The code fingerprint (workers and checkpoints are refused unless theirs matches) covers every module of
every nsr package that a run can import, subpackages included: formats/, cases/ and certifier/, and trainer/
and simulate/, which case code may import (the import watch trusts them)."""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import shutil
from pathlib import Path

import pytest

from cases.registry import NSR_PACKAGES
from certifier.run import checkpoint


def _module_files(package: str) -> dict[str, Path]:
    """Every module of ``package`` by name and file, found without executing the modules (trainer's import
    torch) except for subpackages' ``__init__``, which ``walk_packages`` needs for their paths."""
    root = importlib.import_module(package)
    out = {package: Path(root.__file__)}
    for info in pkgutil.walk_packages(root.__path__, prefix=package + "."):
        out[info.name] = Path(importlib.util.find_spec(info.name).origin)
    return out


def test_every_importable_module_is_hashed():
    hashed = {p.resolve() for p in checkpoint.code_files()}
    assert set(NSR_PACKAGES) >= {"formats", "cases", "certifier", "trainer", "simulate"}
    seen = 0
    for package in NSR_PACKAGES:
        for name, file in _module_files(package).items():
            assert file.resolve() in hashed, name
            seen += 1
    assert seen > 50 and any(p.parts[-2:] == ("cover", "refine.py") for p in hashed)
    assert any(p.parts[-2:] == ("trainer", "guess.py") for p in hashed)


@pytest.fixture
def code_copy(tmp_path, monkeypatch) -> Path:
    """A copy of nsr's packages that the fingerprint reads instead of the installed ones."""
    for package in NSR_PACKAGES:
        shutil.copytree(
            checkpoint.CODE_ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    monkeypatch.setattr(checkpoint, "CODE_ROOT", tmp_path)
    return tmp_path


def test_a_trusted_package_outside_the_certifier_changes_the_fingerprint(code_copy):
    """Case code may import trainer/ (cases.registry trusts it): a byte changed there is other code."""
    before = checkpoint.code_fingerprint()
    target = code_copy / "trainer" / "guess.py"
    target.write_bytes(target.read_bytes() + b"\n")
    assert checkpoint.code_fingerprint() != before


def test_the_onnx_versions_are_in_the_fingerprint(monkeypatch):
    before = checkpoint.code_fingerprint()
    real = checkpoint._version
    monkeypatch.setattr(checkpoint, "_version", lambda dist: "0.0.0" if dist == "onnxruntime" else real(dist))
    assert checkpoint.code_fingerprint() != before


def test_a_byte_changed_in_a_subpackage_changes_the_fingerprint(code_copy):
    before = checkpoint.code_fingerprint()
    target = code_copy / "certifier" / "cover" / "refine.py"
    target.write_bytes(target.read_bytes() + b"\n")
    changed = checkpoint.code_fingerprint()
    assert changed != before
    target.rename(code_copy / "certifier" / "cover" / "refined.py")  # a renamed file is other code too
    assert checkpoint.code_fingerprint() not in (before, changed)
