"""nsr-audit: exit 1 naming the refuted constant, 0 for the sound sets, 3 for a bad case."""

import pytest
from click.testing import CliRunner

from cases.cli import main


@pytest.mark.parametrize("name", ["vehicle", "double-pendulum"])
def test_paper_constants_refuted_sound_accepted(name):
    runner = CliRunner()
    bad = runner.invoke(main, [name, "--constants", "paper", "--samples", "4000"])
    assert bad.exit_code == 1
    assert "L_x" in bad.output and "is wrong" in bad.output
    good = runner.invoke(main, [name, "--samples", "4000"])
    assert good.exit_code == 0, good.output


def test_bad_case_is_exit_3():
    res = CliRunner().invoke(main, ["no-such-case"])
    assert res.exit_code == 3
    assert "unknown case 'no-such-case'" in res.output
