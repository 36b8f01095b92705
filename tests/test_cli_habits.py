"""Command-line habits every nsr command keeps (issue 17 item 4): help on every option with its default,
exit codes at the end of --help, --version, the current spec version, a clear word for swapped
arguments, one exit code for an unknown case, and ``file.py`` meaning ``file.py:make``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from cases.cli import main as audit_main
from certifier.cli import main as certify_main
from simulate.cli import main as simulate_main
from trainer.cli import main as train_main

UNSET = getattr(click.core, "UNSET", None)  # click >= 8.3: "no default" is a sentinel, not None
COMMANDS = {
    "nsr-certify": certify_main,
    "nsr-audit": audit_main,
    "nsr-train": train_main,
    "nsr-simulate": simulate_main,
}
ROOT = Path(__file__).resolve().parents[1]


def _help(cmd) -> str:
    return CliRunner().invoke(cmd, ["--help"]).output


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_has_help_and_shows_its_default(name):
    cmd = COMMANDS[name]
    for param in cmd.params:
        if not isinstance(param, click.Option) or param.name in ("help", "version"):
            continue
        where = f"{name} {param.opts[0]}"
        assert param.help and len(param.help) > 10, f"{where} has no help text"
        if param.required:
            assert "[required]" in _help(COMMANDS[name]), where
        elif param.is_flag:
            assert "default" in param.help.lower(), f"{where}: the flag's help does not say what happens without it"
        elif param.default is not None and param.default is not UNSET:
            assert param.show_default, f"{where} does not show its default {param.default!r}"
        else:
            assert "default" in param.help.lower(), f"{where}: no default shown and none said in its help"


@pytest.mark.parametrize("name", COMMANDS)
def test_help_ends_with_the_exit_codes_and_version_works(name):
    res = CliRunner().invoke(COMMANDS[name], ["--help"])
    assert res.exit_code == 0
    last = res.output.strip().split("\n\n")[-1]
    assert re.sub(r"\s+", " ", last).strip().startswith("Exit codes: 0 "), last
    for code in ("1 ", "2 usage", "3 bad input", "4 internal error"):
        assert code in re.sub(r"\s+", " ", last)
    ver = CliRunner().invoke(COMMANDS[name], ["--version"])
    assert ver.exit_code == 0 and re.search(r"version \d+\.\d+", ver.output), ver.output


def test_the_spec_version_in_help_is_the_current_one():
    heading = (ROOT / "docs" / "certificate-spec.md").read_text().split("# The certificate nsr checks (spec v")[1]
    current = heading.split(")")[0]
    res = CliRunner().invoke(certify_main, ["--help"])
    assert f"spec v{current}" in re.sub(r"\s+", " ", res.output), res.output


@pytest.mark.parametrize("name", ["nsr-audit", "nsr-train"])
def test_constants_lists_its_choices(name):
    opt = next(p for p in COMMANDS[name].params if p.name == "constants")
    assert "sound" in opt.help and "paper" in opt.help


def test_swapped_arguments_are_named(linear_cert):
    model, manifest = linear_cert
    res = CliRunner().invoke(certify_main, [str(manifest), str(model)])
    assert res.exit_code == 2, res.output
    assert "swap them" in res.output and len(res.output.strip().splitlines()) == 1


def test_an_unknown_case_is_bad_input_in_every_command(linear_cert, tmp_path):
    assert CliRunner().invoke(audit_main, ["no-such-case"]).exit_code == 3
    res = CliRunner().invoke(train_main, ["no-such-case", "--out", str(tmp_path / "t")])
    assert res.exit_code == 3 and "unknown case 'no-such-case'" in res.output, res.output
    model, manifest = linear_cert
    data = json.loads(Path(manifest).read_text())
    data["pair"]["case"] = "no-such-case"
    bad = tmp_path / "manifest.json"
    bad.write_text(json.dumps(data))
    (tmp_path / "model.onnx").write_bytes(Path(model).read_bytes())
    for main in (certify_main, simulate_main):
        args = [str(tmp_path / "model.onnx"), str(bad)] + (
            ["--out", str(tmp_path / "s")] if main is simulate_main else []
        )
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 3 and "no-such-case" in res.output, res.output


def test_a_case_file_without_an_attribute_means_make(tmp_path):
    import cases

    path = tmp_path / "mine.py"
    path.write_text("from cases.linear import make as _make\n\n\ndef make():\n    return _make()\n")
    pair = cases.load(str(path))
    assert pair.name == cases.load("linear").name and pair.reference == str(path)
    from formats.certificate import manifest_reference

    out = tmp_path / "cert"
    out.mkdir()
    assert manifest_reference(pair, out) == "../mine.py:make"  # resolved from the manifest's folder
