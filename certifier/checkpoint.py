"""``nsr-certify --checkpoint FILE``: finished C3 blocks on disk, so an interrupted run can resume.

The file is JSON lines: a header naming what the results belong to (the sha256 of the model, the
manifest and the case file, the code fingerprint, the chunk size and the block count), then one line
per finished block, written and flushed as each block completes. A line cut short by a crash is not
valid JSON and is ignored on reading, so every block read back is one that was written whole. A file
whose header is for other inputs is refused, never mixed in. Resumed results are the same numbers (JSON
round-trips floats exactly), so the report is identical to an uninterrupted run's, apart from meta
(which says how many blocks were read back).

A resumed PASS relies on those lines, so each carries an HMAC-SHA256 under a key that only this user
on this machine can read (``~/.cache/nsr/checkpoint.key``, created on first use, mode 0600): a line
written or edited by anyone else does not verify and its block is computed again.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import platform
from pathlib import Path

from certifier.results import StepResult
from formats.errors import FormatError

FORMAT = "nsr-checkpoint"
VERSION = "1.0"


def code_fingerprint() -> str:
    """sha256 of the code that computes results (formats, cases, certifier) and the versions under it."""
    import numpy

    from formats import __version__

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for package in ("formats", "cases", "certifier"):
        for path in sorted((root / package).glob("*.py")):
            h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"nsr {__version__} numpy {numpy.__version__} python {platform.python_version()}".encode())
    return h.hexdigest()


def _secret() -> bytes:
    """This user's checkpoint key (32 random bytes), created on first use and readable only by them."""
    folder = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "nsr"
    path = folder / "checkpoint.key"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".checkpoint.key.{os.getpid()}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(os.urandom(32))
        try:
            os.link(tmp, path)  # never replaces a key another process created meanwhile
        except FileExistsError:
            pass
        tmp.unlink()
    return path.read_bytes()


class Checkpoint:
    def __init__(self, path: str | Path, key: dict) -> None:
        self.path = Path(path)
        self.key = key
        self.done: dict[int, StepResult] = {}
        self.rejected = 0  # lines whose HMAC did not verify (computed again)
        self._fh = None
        self._secret = _secret()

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
