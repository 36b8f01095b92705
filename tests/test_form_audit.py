"""The closed-loop forms are audited where they are used (spec v1.4, issue 16 item 2).

A case whose code computes one function under numpy and another on affine forms (a term left out, or a
numpy-only branch) would have its successors bounded for a function that is not the system. The audit
evaluates nsr's float64 f, f_hat and h - h_hat at fixed off-centre points of every leaf whose closed-loop
bounds are computed; a point outside the form's enclosure withholds the bound and fails C1.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from certifier.bounds import successors as S

ROOT = Path(__file__).resolve().parents[1]

# A pendulum whose numpy step adds a wiggle of the grid's period to the angle: zero at every leaf centre
# and edge down to four halvings of the 0.05 root cells (X's angle starts at -0.15 for half box 0.05), so
# nsr's numpy f agrees with the forms at every centre; L_x = 3 covers the wiggle's slope (about 1.0), so
# the constant audit does not refute it and only the closed loop decides.
TWO_FACED = """
import dataclasses

import numpy as np

from cases import pendulum as P
from cases.system import Lipschitz

A = {amplitude!r}


def step(x, u, xp):
    out = P.target_step(x, u, xp)
    if xp is np:  # the term the forms never see
        wiggle = A * np.sin(np.pi * 32 * (x[:, 0] + 0.15) / 0.05)
        out = out + np.stack([wiggle, 0.0 * wiggle], axis=-1)
    return out


def make():
    pair = P.make()
    t = dataclasses.replace(pair.target, step_fn=step, lipschitz=Lipschitz(3.0, 0.7, 1.0))
    return dataclasses.replace(pair, target=t)
"""


def _certificate(tmp_path, amplitude: float):
    sys.path.insert(0, str(ROOT / "examples"))
    from build_pendulum import build

    case = tmp_path / "two_faced.py"
    case.write_text(TWO_FACED.format(amplitude=amplitude))
    return build(tmp_path / "cert", half_box=0.05, levels=4, case=f"{case}:make")


def _run(paths):
    from certifier.load import load
    from certifier.run.engine import Options, run

    return run(load(*paths), Options(workers=1))


def test_audit_points_are_fixed_inside_the_leaf_and_off_every_dyadic_grid():
    for d in (1, 5, 9):
        pts = S.audit_noise(d)
        assert pts.shape == (13, d) and np.array_equal(pts, S.audit_noise(d))
        assert np.all(pts[0] == 0) and np.all(np.abs(pts) < 1)
        halton = pts[5:]
        # No Halton coordinate is a dyadic fraction of the leaf at 20 halvings: a term of the grid's period
        # that vanishes on every sub-leaf's centre and edge still shows there.
        scaled = (halton + 1) / 2 * 2**20
        assert np.all(scaled != np.round(scaled))


def test_a_case_that_differs_under_forms_off_the_centres_fails_c1(tmp_path):
    """The wiggle is invisible at every centre, so only the off-centre audit sees that the forms bound
    another function: C1 fails naming f and a point where the wiggle is (without the audit: PASS, checked
    by hand; the rows that miss are final, so the FAIL comes in seconds)."""
    out = _run(_certificate(tmp_path, 5e-4))
    c1, c3 = out.checks[1], out.checks[-1]
    assert not out.passed and c1.passed is False, [c.reasons for c in out.checks]
    assert any("the case's f evaluated with numpy" in r for r in c1.reasons), c1.reasons
    worst = c1.details["closed_loop_audit"]["worst"]
    assert worst["function"] == "f" and worst["excess"] > 0
    th = worst["point"][0]
    assert abs(np.sin(np.pi * 32 * (th + 0.15) / 0.05)) > 1e-3  # a point where the wiggle is, not a centre
    assert c3.details["refinement"]["closed_loop_mismatch"] > 0


@pytest.mark.slow
def test_the_same_case_without_the_wiggle_passes(tmp_path):
    """The planted certificate is one wiggle away from passing: the audit, not anything else, fails it
    (about 40 s; without the audit the wiggled one passes too, with the same counts)."""
    out = _run(_certificate(tmp_path, 0.0))
    assert out.passed, [c.reasons for c in out.checks]
    c3 = out.checks[-1]
    assert c3.details["refinement"]["closed_loop_mismatch"] == 0
    assert c3.details["refinement"]["wins"]["d"]["closed_loop"] > 0


def _pendulum_problem():
    from test_closed_loop import _problem

    return _problem("pendulum")


def _wiggled(p, which: str, amplitude: float, nan: bool = False):
    """``p`` with a numpy-only term in the target's or the source's step that vanishes at the leaf centre
    (0.1, 0.2, 0.1, 0.2, 0) used below (the wiggle's zeros are the multiples of 0.0125 from 0.1)."""
    import dataclasses

    sys_ = getattr(p, which)
    honest = sys_.step_fn

    def step(x, u, xp):
        out = honest(x, u, xp)
        if xp is np:
            w = amplitude * np.sin(np.pi * (x[:, 0] - 0.1) / 0.0125)
            if nan:
                w = np.where(np.abs(x[:, 0] - 0.1) > 1e-9, np.nan, w)
            out = out + np.stack([w, 0.0 * w], axis=-1)
        return out

    return dataclasses.replace(p, **{which: dataclasses.replace(sys_, step_fn=step)})


def test_the_audit_sees_a_term_that_vanishes_at_the_centre():
    """margins(): a target term zero at the centre but not at the Halton points is a miss of f there;
    the row gets no closed-loop bound; without the term (or below the form's remainder) no miss."""
    p = _pendulum_problem()
    c = np.array([[0.1, 0.2, 0.1, 0.2, 0.0]])
    hw = np.full_like(c, 0.01)
    mb, mc, md, audit = S.margins(_wiggled(p, "target", 1e-3), c, hw)
    assert audit.miss.all() and np.isnan(md).all() and S.FUNCTIONS[audit.function[0]] in ("f", "h - h_hat")
    assert audit.excess[0] > 1e-4 and np.any(audit.point[0] != c[0])
    mb, mc, md, audit = S.margins(_wiggled(p, "target", 0.0), c, hw)
    assert not audit.miss.any() and np.isfinite(md).all()
    # NaN off the centre, finite at it: a miss (never a pass because NaN compares false).
    _, _, md, audit = S.margins(_wiggled(p, "target", 0.0, nan=True), c, hw)
    assert audit.miss.all() and audit.excess[0] == np.inf and np.isnan(md).all()


def test_the_exemption_audits_the_source_form():
    """source_exempt(): a source whose numpy step differs off the centre is not exempt by its forms."""
    p = _pendulum_problem()
    n = p.target.n
    # A leaf whose source successors all leave X_hat (th_h near the box's edge, moving out).
    c = np.array([[0.45, 0.45, 0.48, 0.45, 1.0]])
    hw = np.full_like(c, 0.005)
    ex, audit = S.source_exempt(p, c, hw)
    assert ex.all() and not audit.miss.any()
    wig = _wiggled(p, "source", 1e-3)
    # The wiggle's zeros must include this centre's th_h: shift the leaf onto one.
    c2 = c.copy()
    c2[0, n] = 0.1 + 0.0125 * 30
    ex, audit = S.source_exempt(wig, c2, hw)
    assert audit.miss.all() and not ex.any() and S.FUNCTIONS[audit.function[0]] == "f_hat"


def test_a_gap_that_is_nan_is_a_miss_not_hidden():
    """Audit.of: argmax stops at the first NaN, whose excess then compares false; a NaN gap (a form or a
    value that could not be compared) on an audited row is a miss, and hides no other miss."""
    pts = np.zeros((2, 3))
    audit = S.Audit.of([np.array([[np.nan], [0.0]]), np.array([[5.0], [5.0]])], pts, np.array([True]))
    assert audit.miss.all() and audit.excess[0] == np.inf
    audit = S.Audit.of([np.array([[np.nan], [-1.0]]), np.array([[-2.0], [-3.0]])], pts, np.array([False]))
    assert not audit.miss.any()  # rows not audited stay out, NaN or not
