"""Finding pairs by name: built-in cases, ``package.module:attr`` or ``path/file.py:attr``."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import sys
from pathlib import Path

from cases.system import Pair

BUILTIN = {
    "demo": "cases.demo",
    "linear": "cases.linear",
    "vehicle": "cases.vehicle",
    "double-pendulum": "cases.double_pendulum",
}


class CaseError(ValueError):
    """A case reference that cannot be resolved (unknown name, missing file or attribute)."""


def _from_module(module, attr: str, ref: str, constants: str | None) -> Pair:
    if not hasattr(module, attr):
        raise CaseError(f"case '{ref}': module has no attribute '{attr}'")
    obj = getattr(module, attr)
    if isinstance(obj, Pair):
        if constants not in (None, obj.constants):
            raise CaseError(f"case '{ref}': constant set '{constants}' is not available")
        return obj
    if callable(obj):
        params = inspect.signature(obj).parameters
        if "constants" in params:
            sets = getattr(module, "CONSTANTS", None)
            if constants is not None and sets is not None and constants not in sets:
                raise CaseError(f"case '{ref}': unknown constant set '{constants}' (available: {', '.join(sets)})")
            pair = obj(constants=constants) if constants is not None else obj()
        else:
            pair = obj()
            if isinstance(pair, Pair) and constants not in (None, pair.constants):
                raise CaseError(f"case '{ref}': constant set '{constants}' is not available")
        if isinstance(pair, Pair):
            return pair
    raise CaseError(f"case '{ref}': '{attr}' is neither a Pair nor a function returning one")


def load(ref: str, constants: str | None = None) -> Pair:
    """Resolve a case reference to a :class:`Pair`.

    ``ref`` is a built-in name (``demo``, ``linear``, ``vehicle``, ``double-pendulum``), a
    ``package.module:attr`` or a ``path/file.py:attr``; ``attr`` is a Pair or a function returning
    one (called with ``constants=`` when it accepts it). ``constants`` picks a constant set
    (``sound`` by default for the built-in cases, ``paper`` for the published constants).
    """
    if ref in BUILTIN:
        module = importlib.import_module(BUILTIN[ref])
        pair = _from_module(module, "make", ref, constants)
        return _with_reference(pair, ref)
    if ":" not in ref:
        raise CaseError(
            f"unknown case '{ref}' (built-in: {', '.join(BUILTIN)}; or 'package.module:attr', 'path/file.py:attr')"
        )
    target, attr = ref.rsplit(":", 1)
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise CaseError(f"case '{ref}': no file {path}")
        name = "nsr_user_case_" + hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise CaseError(f"case '{ref}': cannot import {path}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # a user's file failing to import is bad input, said in one line
            raise CaseError(f"case '{ref}': importing {path} failed: {exc}") from exc
        pair = _from_module(module, attr, ref, constants)
        if not pair.source_file:
            pair = _replace(pair, source_file=str(path.resolve()))
        return _with_reference(pair, ref)
    try:
        module = importlib.import_module(target)
    except ImportError as exc:
        raise CaseError(f"case '{ref}': cannot import module '{target}': {exc}") from exc
    pair = _from_module(module, attr, ref, constants)
    if not pair.source_file:
        pair = _replace(pair, source_file=getattr(module, "__file__", "") or "")
    return _with_reference(pair, ref)


def _replace(pair: Pair, **changes) -> Pair:
    import dataclasses

    return dataclasses.replace(pair, **changes)


def _with_reference(pair: Pair, ref: str) -> Pair:
    return _replace(pair, reference=ref)


def source_sha256(pair: Pair) -> str:
    """The sha256 of the file that defines the pair (what a manifest binds the certificate to)."""
    if not pair.source_file:
        raise CaseError(f"case '{pair.reference or pair.name}': its defining file is unknown")
    return hashlib.sha256(Path(pair.source_file).read_bytes()).hexdigest()
