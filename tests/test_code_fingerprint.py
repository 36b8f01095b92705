"""The code fingerprint (workers and checkpoints are refused unless theirs matches) covers every module of
formats/, cases/ and certifier/ that a run can import, subpackages included."""

from __future__ import annotations

import importlib
import pkgutil
import shutil
from pathlib import Path

from certifier.run import checkpoint


def test_every_importable_module_is_hashed():
    hashed = {p.resolve() for p in checkpoint.code_files()}
    seen = 0
    for package in ("formats", "cases", "certifier"):
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, prefix=package + "."):
            module = importlib.import_module(info.name)
            assert Path(module.__file__).resolve() in hashed, info.name
            seen += 1
    assert seen > 40 and any(p.parts[-2:] == ("cover", "refine.py") for p in hashed)


def test_a_byte_changed_in_a_subpackage_changes_the_fingerprint(tmp_path, monkeypatch):
    for package in ("formats", "cases", "certifier"):
        shutil.copytree(
            checkpoint.CODE_ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    monkeypatch.setattr(checkpoint, "CODE_ROOT", tmp_path)
    before = checkpoint.code_fingerprint()
    target = tmp_path / "certifier" / "cover" / "refine.py"
    target.write_bytes(target.read_bytes() + b"\n")
    changed = checkpoint.code_fingerprint()
    assert changed != before
    target.rename(tmp_path / "certifier" / "cover" / "refined.py")  # a renamed file is other code too
    assert checkpoint.code_fingerprint() not in (before, changed)
