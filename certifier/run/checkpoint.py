"""``nsr-certify --checkpoint FILE``: finished C3 blocks on disk, so an interrupted run can resume.

The file is JSON lines: a header naming what the results belong to (the sha256 of the model, the
manifest and the case file, the code fingerprint, the chunk size and the block count), then one line
per finished block, written and flushed as each block completes. A line cut short by a crash is not
valid JSON and is ignored on reading, so every block read back is one that was written whole. A file
whose header is for other inputs is refused, never mixed in. Resumed results are the same numbers (JSON
round-trips floats exactly), so the report is identical to an uninterrupted run's, apart from meta
(which says how many blocks were read back).

A resumed PASS relies on those lines, so each carries an HMAC-SHA256 under a key that only this user
on this machine can read (``$XDG_CACHE_HOME/nsr/checkpoint.key``, by default ``~/.cache/nsr/``, created
on first use, mode 0600, in a folder of mode 0700): a line written or edited by anyone else does not
verify and its block is computed again. A key that anyone else could have read or planted is refused
(exit 3), never used (see ``secret``).
"""

from __future__ import annotations

import hashlib
import hmac
import importlib.util
import json
import os
import platform
import stat
from pathlib import Path

from cases.registry import NSR_PACKAGES
from certifier.results import StepResult
from formats.errors import FormatError

FORMAT = "nsr-checkpoint"
VERSION = "1.0"


def code_roots() -> dict[str, list[Path]]:
    """The folders each nsr package is imported from in this process, as the import system finds them (an
    older copy earlier on ``sys.path`` is the one that runs, so it is the one hashed)."""
    roots = {}
    for package in NSR_PACKAGES:
        spec = importlib.util.find_spec(package)
        if spec is not None and spec.submodule_search_locations:
            roots[package] = [Path(p).resolve() for p in spec.submodule_search_locations]
    return roots


def code_files(roots: dict[str, list[Path]] | None = None) -> list[tuple[str, Path]]:
    """The files of the code that may compute results, as (name, path) in a fixed order: every file of every
    nsr package (formats/, cases/, certifier/, and trainer/ and simulate/ too, since case code may import
    them: the import watch of ``cases.registry`` trusts all of ``NSR_PACKAGES``), subpackages included, and
    not only ``*.py``: an extension module beside a source shadows it. ``__pycache__`` is left out (the
    import system checks a cached file against its source's size and modification time)."""
    out = []
    for package, folders in (code_roots() if roots is None else roots).items():
        for folder in folders:
            for path in sorted(folder.rglob("*")):
                if path.is_file() and "__pycache__" not in path.relative_to(folder).parts:
                    out.append((f"{package}/{path.relative_to(folder).as_posix()}", path))
    return out


def _version(dist: str) -> str:
    """An installed distribution's version, without importing it ("absent" where it is not installed)."""
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def code_fingerprint() -> str:
    """sha256 of the code that computes results (``code_files``, each with its path) and the versions under it."""
    import numpy

    from formats import __version__

    h = hashlib.sha256()
    for name, path in code_files():
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"nsr {__version__} numpy {numpy.__version__} python {platform.python_version()}".encode())
    h.update(f" onnx {_version('onnx')} onnxruntime {_version('onnxruntime')}".encode())
    return h.hexdigest()


KEY_NAME = "checkpoint.key"
KEY_BYTES = 32


def key_folder() -> Path:
    """Where this user's checkpoint key lives: ``$XDG_CACHE_HOME/nsr`` (an absolute one), else ``~/.cache/nsr``."""
    cache = os.environ.get("XDG_CACHE_HOME", "")
    return Path(cache if os.path.isabs(cache) else Path.home() / ".cache") / "nsr"


def _refuse(path: Path, problem: str) -> FormatError:
    return FormatError(
        str(path),
        None,
        f"{problem}: the checkpoint key must be a regular file of {KEY_BYTES} bytes, owned by you, mode 0600 (nothing "
        "for group or others), in a folder owned by you that no one else can write (delete it to have a new one made)",
    )


def _open_folder(folder: Path) -> int:
    """The key's folder, opened (created 0700 if missing) and checked: a directory owned by this user that
    neither group nor others can write, so no one else can put a key there or swap the one there."""
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:
            pass
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as exc:
        raise _refuse(folder, f"cannot be made or opened as a folder ({exc.strerror})") from None
    st = os.fstat(fd)
    problem = ""
    if st.st_uid != os.geteuid():
        problem = f"is owned by uid {st.st_uid}, not by you (uid {os.geteuid()})"
    elif st.st_mode & 0o022:
        problem = f"is writable by {'group' if st.st_mode & 0o020 else 'others'} (mode {stat.S_IMODE(st.st_mode):04o})"
    if problem:
        os.close(fd)
        raise _refuse(folder, problem)
    return fd


def _create_key(dir_fd: int) -> None:
    """Write a fresh key under a temporary name (O_EXCL, mode 0600) and link it into place: a reader never
    sees half a key, and a key another process created meanwhile is never replaced."""
    tmp = f".{KEY_NAME}.{os.getpid()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600, dir_fd=dir_fd)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(os.urandom(KEY_BYTES))
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.link(tmp, KEY_NAME, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
        except FileExistsError:
            pass
    finally:
        os.unlink(tmp, dir_fd=dir_fd)


def secret() -> bytes:
    """This user's checkpoint key (32 random bytes), created on first use and readable only by them.

    A key file anyone else could have read or written is refused, never used: with a planted or
    world-readable key, lines forged and signed with it would verify, and their blocks would count.
    Refused: a folder not owned by this user or writable by group or others, a key that is a symlink
    (opened with O_NOFOLLOW, and O_NONBLOCK so a planted FIFO cannot hang the run) or not a regular file, one owned by another user, one with any group or
    other permission bit, one of another length. The checks are on the opened descriptors (fstat), so
    nothing can be swapped between checking and reading."""
    folder = key_folder()
    path = folder / KEY_NAME
    dir_fd = _open_folder(folder)
    try:
        try:
            fd = os.open(KEY_NAME, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK, dir_fd=dir_fd)
        except FileNotFoundError:
            _create_key(dir_fd)
            fd = os.open(KEY_NAME, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK, dir_fd=dir_fd)
    except OSError as exc:
        if os.path.islink(path):
            raise _refuse(path, "is a symlink") from None
        raise _refuse(path, f"cannot be opened ({exc.strerror})") from None
    finally:
        os.close(dir_fd)
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(path, "is not a regular file")
        if st.st_uid != os.geteuid():
            raise _refuse(path, f"is owned by uid {st.st_uid}, not by you (uid {os.geteuid()})")
        if st.st_mode & 0o077:
            raise _refuse(path, f"has mode {stat.S_IMODE(st.st_mode):04o} (others than you may read or write it)")
        key = fh.read(KEY_BYTES + 1)
    if len(key) != KEY_BYTES:
        raise _refuse(path, f"holds {len(key)} bytes, not {KEY_BYTES}")
    return key


class Checkpoint:
    def __init__(self, path: str | Path, key: dict) -> None:
        self.path = Path(path)
        self.key = key
        self.done: dict[int, StepResult] = {}
        self.rejected = 0  # lines whose HMAC did not verify (computed again)
        self._fh = None
        self._secret = secret()

    def _mac(self, block: int, result: dict) -> str:
        body = json.dumps({"key": self.key, "block": block, "result": result}, sort_keys=True)
        return hmac.new(self._secret, body.encode(), hashlib.sha256).hexdigest()

    def open(self) -> dict[int, StepResult]:
        """Read what an earlier run finished (refusing another run's file); then append to it."""
        if self.path.exists():
            raw = self.path.read_text(encoding="utf-8")
            lines = raw.splitlines()
            try:
                header = json.loads(lines[0]) if lines else None
            except json.JSONDecodeError:
                header = None
            if not isinstance(header, dict) or header.get("format") != FORMAT:
                raise FormatError(self.path.name, None, "is not an nsr checkpoint")
            if header.get("key") != self.key:
                raise FormatError(
                    self.path.name,
                    "key",
                    "belongs to another run (model, manifest, case file, code or chunk size differ); "
                    "delete it or name another --checkpoint",
                )
            for line in lines[1:]:
                try:
                    entry = json.loads(line)
                    block = int(entry["block"])
                    if not hmac.compare_digest(str(entry["mac"]), self._mac(block, entry["result"])):
                        self.rejected += 1
                        continue
                    self.done[block] = StepResult.from_json(entry["result"])
                except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                    continue  # a line cut short by a crash: that block is simply computed again
            self._fh = self.path.open("a", encoding="utf-8")
            if raw and not raw.endswith("\n"):
                self._fh.write("\n")  # end the line a crash cut short before appending
        else:
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"format": FORMAT, "format_version": VERSION, "key": self.key}) + "\n")
            tmp.replace(self.path)
            self._fh = self.path.open("a", encoding="utf-8")
        return dict(self.done)

    def record(self, block: int, result: StepResult) -> None:
        res = json.loads(json.dumps(result.to_json()))  # the MAC is over what a reader will see
        self._fh.write(json.dumps({"block": block, "result": res, "mac": self._mac(block, res)}) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
