"""Mutation tests: drop any radius, margin or rounding term (or delta) from certifier/margins.py and a
planted certificate that only that term catches passes wrongly. Each certificate below FAILs with the
real certifier. Every public term of certifier.margins is listed (a test checks the list is complete)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import build_linear

import certifier.margins as M
from certifier.engine import Options, run
from certifier.load import load

REAL = {name: getattr(M, name) for name in ("step_radii",)}


def no_lx_r(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, rho - p.target.lipschitz.x * r, rhoh


def no_lu_kappa(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, p.target.lipschitz.x * r, rhoh


def no_luh_rho(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, rho, p.source.lipschitz.x * r


def _narrow_boxes():
    """Xh = [-0.6, 0.6] (inside the case's) and X just wide enough in p for successors inside Xh: the
    source successors just outside Xh, whose boxes still meet it, are the only ones that leave X."""
    import dataclasses

    import cases
    from formats.certificate import system_spec

    pair = cases.load("linear")
    t = dataclasses.replace(system_spec(pair.target), states=cases.Box([-0.6405, -1.0], [0.6405, 1.0]))
    s = dataclasses.replace(system_spec(pair.source), states=cases.Box([-0.6], [0.6]))
    return dict(target=t, source=s)


SLAB_WITNESSES_FINE = [[c, 0.0] for c in np.linspace(-0.498, 0.498, 250).tolist()]
SLAB_WITNESSES = [[c, 0.0] for c in np.linspace(-0.49, 0.49, 50).tolist()]

CASES = {
    # term removed: (function, weakened version, planted certificate, the check that must fail)
    "L_x r": ("step_radii", no_lx_r, dict(grid=dict(state_step=0.03, input_step=0.02)), "C3"),
    "L_u kappa": ("step_radii", no_lu_kappa, dict(grid=dict(input_step=0.2)), "C3"),
    "L_uh rho": ("step_radii", no_luh_rho, dict(epsilon=0.0485), "C3"),
    "L_z r (out test)": (
        "out_radius",
        lambda p, r: 0.0,
        dict(slab=0.0, grid=dict(initial_step=0.004), witness_points=SLAB_WITNESSES_FINE),
        "C3",
    ),
    "L_z max(rho, rho_hat) (d)": (
        "successor_z_radius",
        lambda p, a, b: 0.0,
        dict(grid=dict(state_step=0.03, input_step=0.02)),
        "C3",
    ),
    "L_z r' (C2)": ("initial_z_radius", lambda p: 0.0, dict(slab=0.0, witness_points=SLAB_WITNESSES), "C2"),
    "delta": ("delta", lambda p: 0.0, dict(delta=0.02), "C3"),
    "C0 output slack": (
        "output_slack",
        lambda t, s, r, rho: 0.0,
        dict(grid=dict(state_step=0.2, input_step=0.2)),
        "C0",
    ),
    "C2 L_hh r' (output)": ("initial_output_radius", lambda p: 0.0, dict(grid=dict(initial_step=0.3)), "C2"),
    "C3 (c) L_h rho + L_hh rho_hat": ("successor_output_radius", lambda p, a, b: 0.0, dict(epsilon=0.04), "C3"),
    "exemption radius rho_hat": ("exemption_radius", lambda p, rhoh: M.delta(p), "narrow", "C3"),
    # Cells whose centre is outside T but which meet T: K's clamp (inside U) bites only there.
    "T-cover keep window (L_h + L_hh) r": (
        "keep_window",
        lambda eps, t, s, r: eps,
        dict(epsilon=0.061, clamp_to=2.54),
        "C3",
    ),
    # K computed as relu(G v + M) - M with M = 2**20: float32 loses ~0.06 there; float64 does not.
    "K's float32 deployment bound": ("k_rounding", lambda p: 0.0, dict(k_offset=2.0**20), "C3"),
    # z computed through relu(q + M) - M with M = 2**44: nsr's own float64 z is off by ~1e-3.
    "z's float64 evaluation bound": ("z_rounding", lambda p: 0.0, dict(z_offset=2.0**44), "C3"),
}


def status(paths, check):
    out = run(load(*paths), Options(workers=1))
    return next(c.passed for c in out.checks if c.name == check), out.passed


@pytest.mark.parametrize("term", list(CASES))
def test_dropping_a_term_lets_a_planted_bug_through(tmp_path, monkeypatch, term):
    fn, weak, planted, check = CASES[term]
    paths = build_linear(tmp_path, **(_narrow_boxes() if planted == "narrow" else planted))
    real_check, real_verdict = status(paths, check)
    assert real_check is False and real_verdict is False, f"the planted certificate for {term} must fail {check}"
    monkeypatch.setattr(M, fn, weak)
    weak_check, _ = status(paths, check)
    assert weak_check is True, f"without {term} the certifier should (wrongly) pass {check}"


OFFSET_CASE = """
import dataclasses
import cases


def out(x, xp):
    return x[:, :1] + 1e11


def make():
    p = cases.load("linear")
    return dataclasses.replace(
        p,
        target=dataclasses.replace(p.target, output_fn=out),
        source=dataclasses.replace(p.source, output_fn=out),
    )
"""


def test_dropping_the_case_rounding_lets_huge_outputs_through(tmp_path, monkeypatch):
    """Outputs of magnitude 1e11 round in steps of 1.5e-5 in float64: with only 1.5e-3 of (c) margin
    left, the allowance for the case's own float64 rounding (64 ulps of 1e11, twice) fails it."""
    import cases
    from cases.linear import reference_networks
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    f = tmp_path / "offset_case.py"
    f.write_text(OFFSET_CASE)
    pair = cases.load(f"{f}:make")
    z, k = reference_networks()
    paths = write_certificate(
        tmp_path / "c", pair, z, k, epsilon=0.0505, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02)
    )
    assert status(paths, "C3") == (False, False)
    monkeypatch.setattr(M, "case_rounding", lambda *a: np.zeros(len(a[0])))
    assert status(paths, "C3")[0] is True


def test_every_margin_term_has_a_mutation_test():
    """Each public function of certifier.margins that a check calls is removed by some test above."""
    import inspect

    covered = {fn for fn, *_ in CASES.values()} | {"case_rounding", "arithmetic"}
    terms = {
        n for n, f in inspect.getmembers(M, inspect.isfunction) if f.__module__ == M.__name__ and not n.startswith("_")
    }
    assert terms <= covered, f"terms without a planted certificate: {sorted(terms - covered)}"


def test_the_arithmetic_allowance_scales_with_the_operands():
    """The certifier's own rounding: 16 ulps of the operands' magnitudes, never zero for nonzero ones."""
    small = M.arithmetic(0.1, 1e-6, 0.05)
    big = M.arithmetic(1e11, 1e-6, 0.05)
    assert 0 < small < 1e-15 and big > 1e-4
    rows = M.arithmetic(np.array([1.0, 1e11]), 0.1)
    assert rows[1] > 1e5 * rows[0]
