"""The checkpoint key (issue 16, item 5): a key anyone else could have read or planted is refused.

A resumed PASS relies on the checkpoint's lines, and a line is believed when its HMAC verifies under
this user's key. A key file from a shared or restored cache folder (world-readable, a symlink, in a
folder others can write, owned by someone else) is refused with one line (exit 3): lines forged and
re-signed with such a key must never turn a FAIL into a PASS.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import build_linear

from certifier.cli import main
from certifier.run.checkpoint import KEY_NAME, key_folder, secret
from formats.errors import FormatError


@pytest.fixture()
def cache(tmp_path, monkeypatch) -> Path:
    """A cache folder of this test's own (``$XDG_CACHE_HOME``): the key lives in ``cache/nsr``."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("XDG_CACHE_HOME", str(folder))
    return folder


def sign(secret_bytes: bytes, key: dict, block: int, result: dict) -> str:
    """What a forger with the key computes (the checkpoint's MAC: docs/formats.md)."""
    body = json.dumps({"key": key, "block": block, "result": result}, sort_keys=True)
    return hmac.new(secret_bytes, body.encode(), hashlib.sha256).hexdigest()


def one_line(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


@pytest.fixture()
def failing_run(tmp_path, cache):
    """A FAIL certificate (the interface gain is off) run once with a checkpoint: (args, checkpoint)."""
    model, manifest = build_linear(tmp_path, k_gain=0.6, grid=dict(state_step=0.04, input_step=0.04, initial_step=0.04))
    ckpt = tmp_path / "run.ckpt"
    args = [str(model), str(manifest), "--workers", "1", "--all-checks", "--checkpoint", str(ckpt)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "verdict: FAIL" in res.output, res.output
    return args, ckpt


def forge(ckpt: Path, with_key: bytes) -> int:
    """Clear every failure in the checkpoint's lines and re-sign them with ``with_key``; lines changed."""
    lines = ckpt.read_text().splitlines()
    header = json.loads(lines[0])
    out, changed = [lines[0]], 0
    for line in lines[1:]:
        entry = json.loads(line)
        before = json.dumps(entry["result"], sort_keys=True)
        for name in ("b_domain", "c_output", "d_relation"):
            entry["result"][name].update(failed=0, violated=0, worst={})
        changed += json.dumps(entry["result"], sort_keys=True) != before
        entry["mac"] = sign(with_key, header["key"], entry["block"], entry["result"])
        out.append(json.dumps(entry))
    ckpt.write_text("\n".join(out) + "\n")
    return changed


def test_a_planted_world_readable_key_cannot_turn_a_fail_into_a_pass(failing_run, cache):
    """A restored cache folder brings a key others know (mode 0644): lines forged and signed with it
    verify under it, so the key itself must be refused."""
    args, ckpt = failing_run
    lines = ckpt.read_text().splitlines()
    header, entry = json.loads(lines[0]), json.loads(lines[1])
    # the forging is the real thing: re-signing an honest line with the honest key reproduces it
    assert entry["mac"] == sign(secret(), header["key"], entry["block"], entry["result"])
    planted = b"k" * 32
    key = cache / "nsr" / KEY_NAME
    key.unlink()
    key.write_bytes(planted)
    key.chmod(0o644)
    assert forge(ckpt, planted) > 0
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output
    line = one_line(res)
    assert str(key) in line and "mode 0644" in line and "verdict" not in res.output


@pytest.fixture()
def args(linear_cert, tmp_path, cache):
    """A command with a checkpoint, after a first use made the key (refused keys stop it before any work)."""
    secret()
    return [*map(str, linear_cert), "--workers", "1", "--checkpoint", str(tmp_path / "run.ckpt")]


def test_a_key_with_a_group_bit_is_refused(args, cache):
    key = cache / "nsr" / KEY_NAME
    key.chmod(0o640)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3 and "mode 0640" in one_line(res)


def test_a_symlinked_key_is_refused(args, cache, tmp_path):
    """Even a symlink to a file of the right owner and mode: the link could be pointed anywhere."""
    key = cache / "nsr" / KEY_NAME
    elsewhere = tmp_path / "elsewhere.key"
    key.rename(elsewhere)
    assert stat.S_IMODE(elsewhere.stat().st_mode) == 0o600
    key.symlink_to(elsewhere)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3 and "is a symlink" in one_line(res) and str(key) in one_line(res)


@pytest.mark.parametrize("mode, who", [(0o770, "group"), (0o757, "others")])
def test_a_key_in_a_folder_others_can_write_is_refused(args, cache, mode, who):
    """Whoever can write the folder can swap the key between runs."""
    folder = cache / "nsr"
    folder.chmod(mode)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output
    line = one_line(res)
    assert str(folder) in line and f"writable by {who}" in line


def test_a_key_of_the_wrong_length_is_refused(cache):
    """An empty key is a key everyone knows."""
    secret()
    key = cache / "nsr" / KEY_NAME
    key.write_bytes(b"")
    with pytest.raises(FormatError, match="holds 0 bytes"):
        secret()


def test_a_fifo_as_key_is_refused_without_hanging(cache):
    (cache / "nsr").mkdir(parents=True, mode=0o700)
    os.mkfifo(cache / "nsr" / KEY_NAME, 0o600)
    with pytest.raises(FormatError, match="not a regular file"):
        secret()


@pytest.mark.skipif(os.geteuid() != 0, reason="changing a file's owner needs root")
def test_a_key_or_folder_owned_by_someone_else_is_refused(cache):
    secret()
    key = cache / "nsr" / KEY_NAME
    os.chown(key, 65534, -1)
    with pytest.raises(FormatError, match="owned by uid 65534"):
        secret()
    os.chown(key, os.geteuid(), -1)
    secret()
    os.chown(cache / "nsr", 65534, -1)
    with pytest.raises(FormatError, match="owned by uid 65534"):
        secret()


def test_the_key_is_made_private_and_a_normal_run_resumes(failing_run, cache):
    """First use made the folder 0700 and the key 0600 (32 random bytes); the same command run again
    reads every block back and gives the same verdict."""
    assert key_folder() == cache / "nsr"
    args, ckpt = failing_run
    folder, key = cache / "nsr", cache / "nsr" / KEY_NAME
    assert stat.S_IMODE(folder.stat().st_mode) & 0o077 == 0
    assert stat.S_IMODE(key.lstat().st_mode) == 0o600 and len(key.read_bytes()) == 32
    assert not [p for p in folder.iterdir() if p.name != KEY_NAME]  # no temporary file left behind
    blocks = len(ckpt.read_text().splitlines()) - 1
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and f"resuming from {ckpt}: {blocks:,} of {blocks:,}" in again.output, again.output
    assert "did not verify" not in again.output and "verdict: FAIL" in again.output
