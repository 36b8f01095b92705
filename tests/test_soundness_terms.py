"""Mutation tests: drop any radius term or delta from the certifier and a planted certificate that
only that term catches passes wrongly. Each certificate below FAILs with the real certifier."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import build_linear

import certifier.margins as M
from certifier.engine import Options, run
from certifier.load import load

REAL = {
    name: getattr(M, name) for name in ("step_radii", "out_radius", "successor_z_radius", "initial_z_radius", "delta")
}


def no_lx_r(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, rho - p.target.lipschitz.x * r, rhoh


def no_lu_kappa(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, p.target.lipschitz.x * r, rhoh


def no_luh_rho(p, r):
    kappa, rho, rhoh = REAL["step_radii"](p, r)
    return kappa, rho, p.source.lipschitz.x * r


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
}


def status(paths, check):
    out = run(load(*paths), Options(workers=1))
    return next(c.passed for c in out.checks if c.name == check), out.passed


@pytest.mark.parametrize("term", list(CASES))
def test_dropping_a_term_lets_a_planted_bug_through(tmp_path, monkeypatch, term):
    fn, weak, planted, check = CASES[term]
    paths = build_linear(tmp_path, **planted)
    real_check, real_verdict = status(paths, check)
    assert real_check is False and real_verdict is False, f"the planted certificate for {term} must fail {check}"
    monkeypatch.setattr(M, fn, weak)
    weak_check, _ = status(paths, check)
    assert weak_check is True, f"without {term} the certifier should (wrongly) pass {check}"
