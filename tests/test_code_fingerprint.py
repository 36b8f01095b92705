"""The code fingerprint (workers and checkpoints are refused unless theirs matches) covers every module of
every nsr package that a run can import, subpackages included: formats/, cases/ and certifier/, and trainer/
and simulate/, which case code may import (the import watch trusts them)."""

from __future__ import annotations

import importlib
import importlib.util
import os
import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import formats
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
    hashed = {p.resolve() for _, p in checkpoint.code_files()}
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
    roots = {}
    for package, (folder,) in checkpoint.code_roots().items():
        shutil.copytree(folder, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
        roots[package] = [tmp_path / package]
    monkeypatch.setattr(checkpoint, "code_roots", lambda: roots)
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


def test_an_extension_module_beside_a_source_changes_the_fingerprint(code_copy):
    """``name.cpython-*.so`` beside ``name.py`` is what the import system loads: every file is hashed."""
    before = checkpoint.code_fingerprint()
    (code_copy / "formats" / "errors.cpython-311-x86_64-linux-gnu.so").write_bytes(b"\x7fELF")
    assert checkpoint.code_fingerprint() != before


def test_a_package_shadowed_on_the_path_is_the_one_hashed(tmp_path):
    """A worker whose ``sys.path`` finds another copy of formats/ first runs that copy: it is the one hashed."""
    code = "from certifier.run.checkpoint import code_fingerprint; print(code_fingerprint())"
    env = dict(os.environ, PYTHONPATH=str(checkpoint.__file__).rsplit("/certifier/", 1)[0])
    run = dict(capture_output=True, text=True, cwd=tmp_path, timeout=120)  # not the repository: '' leads sys.path
    plain = subprocess.run([sys.executable, "-c", code], env=env, **run)
    shadow = tmp_path / "shadow"
    shutil.copytree(Path(formats.__file__).parent, shadow / "formats", ignore=shutil.ignore_patterns("__pycache__"))
    (shadow / "formats" / "errors.py").write_text((shadow / "formats" / "errors.py").read_text() + "\n# older\n")
    env["PYTHONPATH"] = f"{shadow}{os.pathsep}{env['PYTHONPATH']}"
    shadowed = subprocess.run([sys.executable, "-c", code], env=env, **run)
    assert plain.returncode == shadowed.returncode == 0, plain.stderr + shadowed.stderr
    assert len(plain.stdout.strip()) == 64 and plain.stdout != shadowed.stdout
