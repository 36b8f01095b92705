"""Finding pairs by name: built-in cases, ``package.module:attr`` or ``path/file.py:attr``.

A certificate binds the sha256 of the file that defines its pair. ``case_file`` finds that file without
running anything (no parent package's ``__init__``, no import), so the certifier compares the hash
*before* executing anything (a file that does not match is never run). The case is then run from exactly
the bytes that were hashed, compiled fresh as a module of its own: never through the import system, so
never from a cached ``.pyc`` and never as part of its package. While case code runs (at import and in
every later call into it), importing a module whose file lies outside nsr's own packages, the standard
library and the installed packages is refused (:class:`UnhashedImport`): that code is not hashed.
Running a case is guarded: whatever its code raises, ``SystemExit`` and ``KeyboardInterrupt`` included,
becomes a :class:`CaseError`, never an exit without a verdict. The reference must name a :class:`Pair`,
or a function defined in that module that returns one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import os
import re
import site
import sys
import sysconfig
import types
import unicodedata
from pathlib import Path

from cases.system import Pair

BUILTIN = {
    "demo": "cases.demo",
    "linear": "cases.linear",
    "vehicle": "cases.vehicle",
    "double-pendulum": "cases.double_pendulum",
    "pendulum": "cases.pendulum",
}
NSR_PACKAGES = ("formats", "cases", "certifier", "trainer", "simulate")  # pyproject's [tool.setuptools] packages


class CaseError(ValueError):
    """A case reference that cannot be resolved (unknown name, missing file or attribute)."""


class CaseHashMismatch(CaseError):
    """The case file is not the one the certificate was made for (it was not executed)."""

    def __init__(self, ref: str, path: Path, actual: str, expected: str) -> None:
        self.path, self.actual, self.expected = path, actual, expected
        super().__init__(f"case '{ref}': {path} has sha256 {actual}, the manifest pins {expected}")


class UnhashedImport(ImportError):
    """Case code imported a module whose file is outside nsr, the standard library and the installed
    packages: code the certificate's hash does not cover (refused before that file is read)."""


def trusted_roots() -> tuple[str, ...]:
    """Where importable code counts as the environment rather than the case: nsr's own packages, the
    standard library and the installed packages (site-packages, the user's too)."""
    here = Path(__file__).resolve().parent.parent
    roots = [here / name for name in NSR_PACKAGES]
    paths = sysconfig.get_paths()
    roots += [Path(paths[k]) for k in ("stdlib", "platstdlib", "purelib", "platlib") if paths.get(k)]
    roots += [Path(p) for p in site.getsitepackages()] if hasattr(site, "getsitepackages") else []
    roots.append(Path(site.getusersitepackages()))
    return tuple(sorted({os.path.realpath(r) for r in roots}))


def _inside(path: str, roots: tuple[str, ...]) -> bool:
    real = os.path.realpath(path)
    return any(real == r or real.startswith(r + os.sep) for r in roots)


_CASE_FILES: set[str] = set()  # the co_filename of every case executed in this process


def _case_code_running() -> bool:
    """Is case code on this thread's stack (at import, or called from the certifier)?"""
    frame = sys._getframe(2)
    while frame is not None:
        if frame.f_code.co_filename in _CASE_FILES:
            return True
        frame = frame.f_back
    return False


class _ImportWatch:
    """A meta-path finder in front of the others: while case code runs, a module that would be loaded
    from a file outside :func:`trusted_roots` is refused (its file is located, never executed)."""

    def __init__(self) -> None:
        self.roots = trusted_roots()
        self.busy = False
        self.strict = False  # a process that does nothing but check: watch every import, case frame or not

    def find_spec(self, fullname, path=None, target=None):
        if self.busy or not (self.strict or _case_code_running()):
            return None
        self.busy = True  # the other finders may import (rarely): no recursion into this check
        try:
            spec = _spec_of(fullname, path, skip=self)
        finally:
            self.busy = False
        if spec is not None and spec.has_location and spec.origin and not _inside(spec.origin, self.roots):
            raise UnhashedImport(
                f"case code imports '{fullname}' from {spec.origin}, outside nsr, the standard library and the "
                "installed packages: that code is not covered by the certificate's hash (put it in the case file, "
                "or install it as a package)",
                name=fullname,
                path=spec.origin,
            )
        return None  # the ordinary finders load it


_WATCH: list[_ImportWatch] = []


def _watch_imports() -> None:
    """Install the import watch once per process (before any case code runs here)."""
    if not _WATCH:
        _WATCH.append(_ImportWatch())
    if _WATCH[0] not in sys.meta_path:
        sys.meta_path.insert(0, _WATCH[0])


def strict_imports() -> None:
    """From now on refuse every import of an unhashed module in this process, whatever the stack (a thread
    started by case code, code it compiled under another file name): for processes that only check a
    certificate (nsr-certify's and nsr-audit's supervised child, the local pool's workers)."""
    _watch_imports()
    _WATCH[0].strict = True


def _spec_of(fullname: str, path, skip=None):
    """The spec the import system would find for ``fullname`` in ``path``, asking the meta-path finders
    in order without loading anything (what ``importlib._bootstrap._find_spec`` does)."""
    for finder in list(sys.meta_path):
        if finder is skip or isinstance(finder, _ImportWatch):  # locating a file is not importing it
            continue
        find = getattr(finder, "find_spec", None)
        if find is None:
            continue
        spec = find(fullname, path, None)
        if spec is not None:
            return spec
    return None


def _guarded(ref: str, what: str, fn):
    """Run case code; anything it raises (SystemExit and KeyboardInterrupt too) is a CaseError."""
    try:
        return fn()
    except CaseError:
        raise
    except UnhashedImport as exc:
        raise CaseError(f"case '{ref}': {what}: {exc}") from None
    except ImportError as exc:
        if exc.name is None and "relative import" in str(exc):
            raise CaseError(
                f"case '{ref}': {what}: a case cannot use relative imports (it is run on its own from the hashed "
                "file, never as part of a package): import installed modules by absolute name"
            ) from None
        raise CaseError(f"case '{ref}': {what} raised ImportError {exc}") from None
    except BaseException as exc:  # noqa: BLE001 - a case must never end the process without a verdict
        kind = type(exc).__name__
        detail = f" {exc}" if str(exc) else ""
        raise CaseError(f"case '{ref}': {what} raised {kind}{detail}") from None


def _split(ref: str) -> tuple[str, str]:
    if ref in BUILTIN:
        return BUILTIN[ref], "make"
    if ref.endswith(".py"):  # path/file.py means path/file.py:make
        return ref, "make"
    if ":" not in ref:
        raise CaseError(
            f"unknown case '{ref}' (built-in: {', '.join(BUILTIN)}; or 'package.module:attr', "
            "'path/file.py[:attr]' with attr make by default)"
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
        try:
            found = path.is_file()
        except OSError as exc:  # a name too long, say: the name is bad input, not an internal error
            name = str(path) if len(str(path)) <= 80 else str(path)[:77] + "..."
            raise CaseError(f"case '{ref[:80]}': cannot look up {name} ({exc.strerror})") from None
        if not found:
            where = (
                f" (relative to the manifest's folder {base})"
                if base is not None and not Path(target).is_absolute()
                else ""
            )
            raise CaseError(f"case '{ref}': no file {path}{where}")
        return path.resolve()
    if ref in BUILTIN:  # nsr's own file, whatever the search path holds
        return (Path(__file__).resolve().parent / (target.rpartition(".")[2] + ".py")).resolve()
    return _module_file(ref, target)


def _module_file(ref: str, target: str) -> Path:
    """The source file of module ``target``, located level by level (directories are read, nothing runs:
    no parent package's ``__init__``, no module already imported under that name)."""
    if not all(part.isidentifier() for part in target.split(".")):
        raise CaseError(f"case '{ref}': '{target}' is not a module name")
    path, spec, name = None, None, ""
    for part in target.split("."):
        name = f"{name}.{part}" if name else part
        spec = _guarded(ref, f"finding module '{name}'", lambda n=name, p=path: _spec_of(n, p))
        if spec is None:
            raise CaseError(f"case '{ref}': no module '{name}'")
        if name != target:
            path = spec.submodule_search_locations
            if path is None:
                raise CaseError(f"case '{ref}': '{name}' is not a package")
    origin = spec.origin or ""
    if not (spec.has_location and origin.endswith(".py") and Path(origin).is_file()):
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


_CODING = re.compile(rb"^[ \t\f]*#.*?coding[:=][ \t]*([-\w.]+)")
_VISIBLE_WHITESPACE = "\t\n\r\f"


def readable_source(ref: str, path: Path, data: bytes) -> str:
    """The case file's text, only if it runs as a reviewer reads it: UTF-8 (no other coding declaration:
    UTF-7 turns '+AAo-' in a comment into a line of code), and no control or format character (bidi
    overrides, zero-width characters) but tab, newline, carriage return and form feed. The text, not the
    bytes, is compiled (a coding declaration in a str is ignored)."""
    for line in data.splitlines()[:2]:
        m = _CODING.match(line)
        if m and m.group(1).decode("ascii", "replace").lower().replace("_", "-") not in ("utf-8", "utf8"):
            raise CaseError(
                f"case '{ref}': {path} declares the coding {m.group(1).decode('ascii', 'replace')!r}: a case file "
                "must be UTF-8, so that it runs as it reads"
            )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CaseError(
            f"case '{ref}': {path} is not UTF-8 (byte {exc.start}): a case file must run as it reads"
        ) from None
    text = text[1:] if text.startswith("\ufeff") else text  # a byte-order mark is allowed at the start
    for i, ch in enumerate(text):
        if ch not in _VISIBLE_WHITESPACE and unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp"):
            line = text.count("\n", 0, i) + 1
            raise CaseError(
                f"case '{ref}': {path} line {line} holds the invisible character U+{ord(ch):04X}: a case file "
                "must read as it runs (no control, bidi or zero-width characters)"
            )
    return text


def _exec_file(ref: str, path: Path, data: bytes) -> types.ModuleType:
    """Execute exactly the bytes that were hashed, as a fresh module of no package (relative imports are
    refused), with the import watch on."""
    name = "nsr_user_case_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module = types.ModuleType(name)
    module.__file__ = str(path)
    module.__package__ = ""  # no parent package: its __init__ is not hashed and never runs
    sys.modules[name] = module
    text = readable_source(ref, path, data)
    code = _guarded(ref, f"compiling {path}", lambda: compile(text, str(path), "exec", dont_inherit=True))
    _CASE_FILES.add(code.co_filename)
    _watch_imports()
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
    _target, attr = _split(ref)
    module = _exec_file(ref, path, data)  # the hashed bytes, never the import system (no .pyc, no __init__)
    pair = _from_module(module, attr, ref, constants)
    return dataclasses.replace(pair, source_file=str(path), reference=ref)


def source_sha256(pair: Pair) -> str:
    """The sha256 of the file that defines the pair (what a manifest binds the certificate to)."""
    if not pair.source_file:
        raise CaseError(f"case '{pair.reference or pair.name}': its defining file is unknown")
    return file_sha256(Path(pair.source_file))
