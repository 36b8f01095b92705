"""Finding pairs by name: built-in cases, ``package.module:attr`` or ``path/file.py:attr``.

A certificate binds the sha256 of the file that defines its pair. ``case_file`` finds that file without
running it, so the certifier compares the hash *before* executing anything (a file that does not match
is never run). Running a case is guarded: whatever its code raises, ``SystemExit`` and
``KeyboardInterrupt`` included, becomes a :class:`CaseError`, never an exit without a verdict. The
reference must name a :class:`Pair`, or a function defined in that module that returns one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import inspect
import sys
import types
from pathlib import Path

from cases.system import Pair

BUILTIN = {
    "demo": "cases.demo",
    "linear": "cases.linear",
    "vehicle": "cases.vehicle",
    "double-pendulum": "cases.double_pendulum",
    "pendulum": "cases.pendulum",
}


class CaseError(ValueError):
    """A case reference that cannot be resolved (unknown name, missing file or attribute)."""


class CaseHashMismatch(CaseError):
    """The case file is not the one the certificate was made for (it was not executed)."""

    def __init__(self, ref: str, path: Path, actual: str, expected: str) -> None:
        self.path, self.actual, self.expected = path, actual, expected
        super().__init__(f"case '{ref}': {path} has sha256 {actual}, the manifest pins {expected}")


def _guarded(ref: str, what: str, fn):
    """Run case code; anything it raises (SystemExit and KeyboardInterrupt too) is a CaseError."""
    try:
        return fn()
    except CaseError:
        raise
    except BaseException as exc:  # noqa: BLE001 - a case must never end the process without a verdict
        kind = type(exc).__name__
        detail = f" {exc}" if str(exc) else ""
        raise CaseError(f"case '{ref}': {what} raised {kind}{detail}") from None


def _split(ref: str) -> tuple[str, str]:
    if ref in BUILTIN:
        return BUILTIN[ref], "make"
    if ":" not in ref:
        raise CaseError(
            f"unknown case '{ref}' (built-in: {', '.join(BUILTIN)}; or 'package.module:attr', 'path/file.py:attr')"
        )
    target, attr = ref.rsplit(":", 1)
    if not attr.isidentifier():
        raise CaseError(f"case '{ref}': '{attr}' is not an attribute name")
    return target, attr


def case_file(ref: str, base: Path | None = None) -> Path:
    """The file that defines the pair ``ref`` names, found without executing it.

    A relative ``path/file.py`` is taken relative to ``base`` (the manifest's folder) when given."""
    target, _attr = _split(ref)
    if target.endswith(".py"):
        path = Path(target)
        if base is not None and not path.is_absolute():
            path = base / path
        if not path.is_file():
            where = (
                f" (relative to the manifest's folder {base})"
                if base is not None and not Path(target).is_absolute()
                else ""
            )
            raise CaseError(f"case '{ref}': no file {path}{where}")
        return path.resolve()
    spec = _guarded(ref, f"finding module '{target}'", lambda: importlib.util.find_spec(target))
    if spec is None:
        raise CaseError(f"case '{ref}': no module '{target}'")
    origin = spec.origin or ""
    if not origin.endswith(".py") or not Path(origin).is_file():
        raise CaseError(f"case '{ref}': module '{target}' has no Python source file to bind a certificate to")
    return Path(origin).resolve()


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _from_module(module, attr: str, ref: str, constants: str | None) -> Pair:
    if not hasattr(module, attr):
        raise CaseError(f"case '{ref}': module has no attribute '{attr}'")
    obj = getattr(module, attr)
    if isinstance(obj, Pair):
        if constants not in (None, obj.constants):
            raise CaseError(f"case '{ref}': constant set '{constants}' is not available")
        return obj
    if not (isinstance(obj, types.FunctionType) and obj.__module__ == module.__name__):
        raise CaseError(f"case '{ref}': '{attr}' is neither a Pair nor a function defined in that module returning one")
    params = inspect.signature(obj).parameters
    if "constants" in params:
        sets = getattr(module, "CONSTANTS", None)
        if constants is not None and sets is not None and constants not in sets:
            raise CaseError(f"case '{ref}': unknown constant set '{constants}' (available: {', '.join(sets)})")
        pair = _guarded(ref, f"calling {attr}", lambda: obj(constants=constants) if constants is not None else obj())
    else:
        if any(p.default is p.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in params.values()):
            raise CaseError(f"case '{ref}': {attr} needs arguments")
        pair = _guarded(ref, f"calling {attr}", obj)
        if isinstance(pair, Pair) and constants not in (None, pair.constants):
            raise CaseError(f"case '{ref}': constant set '{constants}' is not available")
    if not isinstance(pair, Pair):
        raise CaseError(f"case '{ref}': {attr}() returned {type(pair).__name__}, not a Pair")
    return pair


def _exec_file(ref: str, path: Path, data: bytes) -> types.ModuleType:
    """Execute exactly the bytes that were hashed, as a fresh module."""
    name = "nsr_user_case_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module = types.ModuleType(name)
    module.__file__ = str(path)
    sys.modules[name] = module
    code = _guarded(ref, f"compiling {path}", lambda: compile(data, str(path), "exec"))
    _guarded(ref, f"importing {path}", lambda: exec(code, module.__dict__))  # noqa: S102 - the user's case
    return module


def load(ref: str, constants: str | None = None, *, expect_sha256: str | None = None, base: Path | None = None) -> Pair:
    """Resolve a case reference to a :class:`Pair`.

    ``ref`` is a built-in name (``demo``, ``linear``, ``pendulum``, ``vehicle``, ``double-pendulum``), a
    ``package.module:attr`` or a ``path/file.py:attr``; ``attr`` is a Pair or a function defined in that
    module returning one (called with ``constants=`` when it accepts it). ``constants`` picks a constant
    set. With ``expect_sha256`` the defining file is hashed first and, if it differs, never executed
    (:class:`CaseHashMismatch`).
    """
    path = case_file(ref, base)
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if expect_sha256 is not None and digest != expect_sha256:
        raise CaseHashMismatch(ref, path, digest, expect_sha256)
    target, attr = _split(ref)
    if target.endswith(".py"):
        module = _exec_file(ref, path, data)
    else:
        module = _guarded(ref, f"importing module '{target}'", lambda: importlib.import_module(target))
    pair = _from_module(module, attr, ref, constants)
    return dataclasses.replace(pair, source_file=str(path), reference=ref)


def source_sha256(pair: Pair) -> str:
    """The sha256 of the file that defines the pair (what a manifest binds the certificate to)."""
    if not pair.source_file:
        raise CaseError(f"case '{pair.reference or pair.name}': its defining file is unknown")
    return file_sha256(Path(pair.source_file))
