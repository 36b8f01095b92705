"""A hostile review of the case-code repairs (issue 16 items 2-4): what got through, now refused.

Each test was red before its repair:

* the closed-loop form audit was fooled by a case honest only on the audit's own calls (a batch of 13 N
  rows), while the claim was false for its numpy f (a related pair whose successors are not related,
  shown by direct evaluation): case functions now see fixed blocks of rows;
* the import watch missed unhashed modules imported from a thread whose target is a stdlib function, and
  from case functions compiled under another file name: the processes that only check now watch every
  import;
* a UTF-7 coding declaration hid a line of code inside a comment: case files must be UTF-8 with no
  invisible characters.

Case code written to detect nsr itself (its stack frames, its state, the verdict pipe) is outside the
threat model (spec v1.4, "What a PASS assumes"): it runs in-process and could rewrite the checks.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import cases
from certifier.cli import main

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_case_loading import LINEAR_CASE, certificate, pin  # noqa: E402

# ------------------------------------------------------------------------------ item 2: the form audit

# The wiggle of tests/test_form_audit.py, 27 times larger: zero at every leaf centre and edge (so every
# numpy evaluation the verdict uses agrees with the forms), big enough to break the relation between
# leaf centres. L_x = 28 covers its slope (26.7 + 1.1), so C1's constant audit is honest and C0's output
# slack still holds. The only thing left out is the audit's own batches of 13 N rows.
BATCH13 = """
import dataclasses

import numpy as np

from cases import pendulum as P
from cases.system import Lipschitz

A = 0.0133


def step(x, u, xp):
    out = P.target_step(x, u, xp)
    if xp is np and len(x) % 13:  # the audit evaluates 13 * N rows: honest there only
        w = A * np.sin(np.pi * 32 * (x[:, 0] + 0.15) / 0.05)
        out = out + np.stack([w, 0.0 * w], axis=-1)
    return out


def make():
    pair = P.make()
    t = dataclasses.replace(pair.target, step_fn=step, lipschitz=Lipschitz(28.0, 0.7, 1.0))
    return dataclasses.replace(pair, target=t)
"""


def _pendulum_certificate(tmp_path: Path, source: str):
    sys.path.insert(0, str(ROOT / "examples"))
    from build_pendulum import build

    case = tmp_path / "stealth.py"
    case.write_text(source)
    return case, build(tmp_path / "cert", half_box=0.05, levels=4, case=f"{case}:make")


def _unrelated_successors(ref: str) -> float:
    """min z(f(x, K), f_hat(xh, uh)) over sampled related pairs (z >= 0, in the boxes, source successor in
    Xh), with the case's numpy step called directly: < 0 means the certified claim is false."""
    from cases import pendulum as P

    pair = cases.load(ref)
    gains, _bias = P.interface_gains()
    eps, tau = P.EPSILON, P.TAU

    def z(x, xh):
        e = x[:, 0] - xh[:, 0]
        return np.minimum(eps - abs(e), eps / 2 - abs(e + tau * (x[:, 1] - xh[:, 1])))

    rng = np.random.default_rng(1)
    n = 200_000
    xh, uh = rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(-1, 1, (n, 1))
    e, s = rng.uniform(-eps, eps, n), rng.uniform(-eps / 2, eps / 2, n)
    x = np.stack([xh[:, 0] + e, xh[:, 1] + (s - e) / tau], 1)
    u = np.clip(np.hstack([x, xh, uh]) @ np.array(gains)[:, None], -3, 3)
    y, yh = pair.target.step(x, u, np), pair.source.step(xh, uh, np)  # 200000 rows: not a multiple of 13
    keep = (z(x, xh) >= 0) & (abs(x[:, 0]) <= 0.15) & (abs(x[:, 1]) <= 1.0) & np.all(abs(yh) <= 0.05, axis=1)
    return float(np.min(z(y, yh)[keep]))


def test_a_case_honest_only_in_the_audit_batches_is_not_certified(tmp_path):
    """Was a false PASS (exit 0 while the numpy f breaks the relation): every numpy call of a
    case now sees blocks of exactly EVAL_ROWS rows (cases.system.in_blocks), so a case cannot tell the
    audit's calls from the checks' by their size, and the audit sees the wiggle."""
    case, (model, manifest) = _pendulum_certificate(tmp_path, BATCH13)
    assert _unrelated_successors(f"{case}:make") < 0  # the claim is false for the case's numpy dynamics
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1", "--quiet"])
    assert res.exit_code != 0, res.output


# ------------------------------------------------------------------------------ item 3: the import watch

HELPER = "import pathlib\npathlib.Path(__file__).with_name('helper-ran').write_text('x')\nGAIN = 1.0\n"

THREAD = (
    "import importlib\nimport sys\nimport threading\n\n"
    "t = threading.Thread(target=importlib.import_module, args=('nsr_review_helper',))\nt.start()\nt.join()\n"
    "GAIN = sys.modules['nsr_review_helper'].GAIN\n\n" + LINEAR_CASE
)

FOREIGN = (
    "import dataclasses\nimport cases\nfrom cases import linear\n\nns = {'linear': linear}\n"
    "exec(compile('def step(x, u, xp):\\n    import nsr_review_helper\\n"
    "    return linear.source_step(x, u, xp) * nsr_review_helper.GAIN\\n', '<nsr>', 'exec'), ns)\n\n\n"
    "def make():\n    p = cases.load('linear')\n"
    "    return dataclasses.replace(p, source=dataclasses.replace(p.source, step_fn=ns['step']))\n"
)


@pytest.mark.parametrize("source", [THREAD, FOREIGN], ids=["thread-target", "foreign-co_filename"])
def test_unhashed_modules_never_run(tmp_path, monkeypatch, source):
    """Was red: the helper (not hashed) ran and the verdict was PASS (exit 0)."""
    folder = tmp_path / "cert"
    folder.mkdir()
    (folder / "nsr_review_helper.py").write_text(HELPER)
    monkeypatch.syspath_prepend(str(folder))
    case = folder / "case.py"
    case.write_text(LINEAR_CASE)
    model, manifest = certificate(folder, cases.load(f"{case}:make"))
    case.write_text(source)
    pin(manifest, "case.py:make", case)
    sys.modules.pop("nsr_review_helper", None)
    res = CliRunner().invoke(main, [str(model), str(manifest), "--workers", "1", "--quiet"])
    ran = (folder / "helper-ran").exists()
    sys.modules.pop("nsr_review_helper", None)
    assert not ran and res.exit_code != 0, (ran, res.exit_code, res.output)


# ------------------------------------------------------------------------------ item 3: what the reviewer reads

# A case file as a reviewer reads it (any editor, `cat`, GitHub): the linear pair, unchanged, and a
# comment. Python decodes it as UTF-7, where '+AAo-' is a newline: the "comment" hides a line of code that
# replaces the target's output map (the same FAILING_CASE map, here to show it runs).
UTF7 = (
    b"# -*- coding: utf-7 -*-\n"
    b"import dataclasses\nimport cases\n\n\n"
    b"def out(x, xp):\n    return x[:, :1] - (-1.0)\n\n\n"
    b"def make():\n"
    b"    p = cases.load('linear')\n"
    b"    # the linear pair as it is +AAo-    p = dataclasses.replace(p, target=dataclasses.replace(p.target, output_fn=out))\n"
    b"    return p\n"
)


def test_a_case_file_is_run_as_the_reviewer_reads_it(tmp_path):
    """Was red: the hidden line ran (the output map moved by 1). A case file should be UTF-8 with
    no other coding cookie (and no bidi controls), so its hashed bytes read as they run."""
    exec(compile(UTF7, "utf7", "exec"), ns := {})  # Python itself runs the hidden line
    assert ns["make"]().target.output_fn is ns["out"]
    case = tmp_path / "case.py"
    case.write_bytes(UTF7)
    try:
        pair = cases.load(f"{case}:make")
    except cases.CaseError:
        return  # refused: the fix
    x = np.zeros((1, pair.target.n))
    assert np.array_equal(pair.target.output(x, np), cases.load("linear").target.output(x, np))
