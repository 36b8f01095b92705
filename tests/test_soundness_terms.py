"""Mutation tests: drop any radius, margin or rounding term (or delta) from certifier/margins.py and a
planted certificate that only that term catches passes wrongly. Each certificate below FAILs with the
real certifier. Every public term of certifier.margins is listed (a test checks the list is complete).

``CASES`` test the uniform grid's terms (``--refine off``); ``ADAPTIVE`` the per-leaf terms and the
interval path of ``--refine on`` (spec v1.2): there, several of the uniform planted certificates pass,
rightly (they are true, only unprovable with Lipschitz radii on that grid; the interval bounds prove
them), so coarser grids are planted."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import COARSE, build_linear

import certifier.margins as M
from certifier.load import load
from certifier.run.engine import Options, run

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
        lambda t, s, r, rho, r_hat=None: 0.0,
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


def status(paths, check, refine: bool = False, bounds: str = "linear"):
    """(the check passed, the verdict) for --refine on/off; with refinement at the ``bounds`` level: the
    leaf terms below belong to the Lipschitz, interval and linear bounds, so they are tested at the
    linear level (the closed loop proves several of these planted certificates true: see
    ``test_uniform_planted_bugs_still_fail_with_refinement_unless_true``)."""
    out = run(load(*paths), Options(workers=1, refine=refine, bounds=bounds))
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


LEAF = {name: getattr(M, name) for name in ("leaf_successor_radii",)}


def leaf_without(which: str):
    def weak(p, rx, rxh, ru, kappa):
        rho, rhoh = LEAF["leaf_successor_radii"](p, rx, rxh, ru, kappa)
        if which == "L_x r_x":
            return rho - p.target.lipschitz.x * rx, rhoh
        if which == "L_u kappa":
            return p.target.lipschitz.x * rx, rhoh
        return rho, p.source.lipschitz.x * rxh  # without L_uh rho_u

    return weak


def _point_box(v, rho, rhoh, y_round, yh_round, n):
    return v, v


D_ONLY = dict(grid=dict(state_step=0.05, input_step=0.05), epsilon=0.3)  # fails (d) and nothing else

ADAPTIVE = {
    "L_x r_x": ("leaf_successor_radii", leaf_without("L_x r_x"), dict(grid=dict(state_step=0.05, input_step=0.02))),
    "L_u kappa": ("leaf_successor_radii", leaf_without("L_u kappa"), dict(grid=dict(state_step=0.05, input_step=0.2))),
    "L_uh rho_u": ("leaf_successor_radii", leaf_without("L_uh rho_u"), dict(epsilon=0.0485)),
    "out test L_z max(r_x, r_xh)": (
        "leaf_out_radius",
        lambda p, rx, rxh: 0.0 * rx,
        dict(slab=0.0, grid=dict(initial_step=0.004), witness_points=SLAB_WITNESSES_FINE),
    ),
    "(d) Lipschitz radius": ("leaf_successor_z_radius", lambda p, a, b: 0.0 * a, D_ONLY),
    "(d) interval box B(y, rho + c(y)) x B(yh, rho_hat + c(yh))": ("successor_box", _point_box, D_ONLY),
    # These three fail and pass alike on the coarse grid (COARSE: a quarter of the pairs).
    "delta": ("delta", lambda p: 0.0, dict(delta=0.04, grid=COARSE)),
    "K's float32 deployment bound": ("k_rounding", lambda p: 0.0, dict(k_offset=2.0**20, grid=COARSE)),
    "K's float32 bound on its interval range": (
        "leaf_kappa_interval",
        lambda p, k, lo, hi: np.max(np.maximum(hi - k, k - lo), axis=1),
        dict(k_offset=2.0**20, grid=COARSE),
    ),
    "z's float64 evaluation bound": ("z_rounding", lambda p: 0.0, dict(z_offset=2.0**44)),
    # Children whose centre is outside eps but which meet T: the real window keeps them (and they fail
    # at the minimum size); a window without the radii drops them. (This certificate samples true, max
    # error 0.025, but is unprovable at this size: dropping leaves that meet T is unsound in general.)
    "a leaf's T window L_h r_x + L_hh r_xh": (
        "leaf_keep_window",
        lambda p, rx, rxh: p.eps + 0.0 * rx,
        dict(
            epsilon=0.07,
            clamp_to=2.4,
            grid=dict(state_step=0.04, input_step=0.02, min_state_step=0.02, min_input_step=0.02),
        ),
    ),
}


SLOW_TERMS = {"z's float64 evaluation bound", "L_uh rho_u", "a leaf's T window L_h r_x + L_hh r_xh"}


@pytest.mark.parametrize("term", [pytest.param(t, marks=pytest.mark.slow) if t in SLOW_TERMS else t for t in ADAPTIVE])
def test_dropping_a_leaf_term_lets_a_planted_bug_through(tmp_path, monkeypatch, term):
    """The same, with --refine on: the per-leaf radii and the interval path."""
    fn, weak, planted = ADAPTIVE[term]
    paths = build_linear(tmp_path, **planted)
    assert status(paths, "C3", refine=True) == (False, False), f"the planted certificate for {term} must fail"
    monkeypatch.setattr(M, fn, weak)
    assert status(paths, "C3", refine=True)[0] is True, f"without {term} the certifier should (wrongly) pass C3"


# Proven with the default (closed-loop) level: the planted certificates that are true. The interval and
# linear levels prove the first five; the closed loop also the two output-radius ones (e' = 0 exactly: the
# interface cancels). Each is checked true by dense sampling in ``test_true_planted...``.
PROVEN = {"L_x r", "L_u kappa", "L_z max(rho, rho_hat) (d)", "delta", "T-cover keep window (L_h + L_hh) r"}
PROVEN |= {"L_uh rho", "C3 (c) L_h rho + L_hh rho_hat"}


def test_the_proven_planted_certificates_are_planted_ones():
    assert PROVEN < set(CASES)


# Planted certificates that are false on the coarse grid too: run there (a quarter of the pairs).
QUICKER_WITH_REFINEMENT = {"K's float32 deployment bound": COARSE}


@pytest.mark.slow
@pytest.mark.parametrize("term", list(CASES))
def test_uniform_planted_bugs_still_fail_with_refinement_unless_true(tmp_path, term):
    """Every uniform planted certificate is run with --refine on too: those that are false somewhere
    (the slab, the float32 K, the float64 z, the exemption radius, C0, C2) still fail; the ones the
    interval, linear and closed-loop bounds prove (``PROVEN``) are true (dense sampling in
    ``test_true_planted...``). Slow tier: the full default level on every planted certificate."""
    _fn, _weak, planted, check = CASES[term]
    if term in QUICKER_WITH_REFINEMENT:
        planted = {**planted, "grid": QUICKER_WITH_REFINEMENT[term]}
    paths = build_linear(tmp_path, **(_narrow_boxes() if planted == "narrow" else planted))
    assert status(paths, check, refine=True, bounds="closed-loop")[1] is (term in PROVEN)


def test_true_planted_certificates_hold_on_dense_samples():
    """The planted certificates that --refine on proves hold on 2 million sampled related pairs and
    inputs: the exact relation is invariant and the outputs stay close (max error ~1e-15)."""
    import cases
    from cases.linear import reference_networks
    from cases.system import closed_loop_step

    pair = cases.load("linear")
    t, s = pair.target, pair.source
    for eps, bugs in ((0.061, dict(clamp_to=2.54)), (0.1, {}), (0.0485, {}), (0.04, {})):
        z, k = reference_networks(**bugs)
        rng = np.random.default_rng(0)
        n = 2_000_000
        xh = rng.uniform(-1, 1, (n, 1))
        x = np.c_[xh[:, 0] + rng.uniform(-eps, eps, n), rng.uniform(-1, 1, n)]
        ok = (np.abs(x[:, 0]) <= 1.2) & (z.forward(np.c_[x, xh])[:, 0] >= 0)
        x, xh = x[ok], xh[ok]
        uh = rng.uniform(-0.5, 0.5, (len(x), 1))
        _, y, yh = closed_loop_step(t, s, lambda a, b, c, k=k: k.forward(np.c_[a, b, c]), x, xh, uh)
        live = np.all(np.abs(yh) <= 1, axis=1)
        assert np.max(np.abs(y[live, 0] - yh[live, 0])) <= eps
        assert np.min(z.forward(np.c_[y, yh])[live, 0]) >= 0
        assert np.all((y[live] >= t.states.low) & (y[live] <= t.states.high))


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_dropping_the_case_rounding_lets_huge_outputs_through(tmp_path, monkeypatch):
    """Outputs of magnitude 1e11 round in steps of 1.5e-5 in float64: with only 1.5e-3 of (c) margin
    left, the allowance for the case's own float64 rounding (64 ulps of 1e11, twice) fails it."""
    import dataclasses

    import cases
    from cases.linear import reference_networks
    from formats.certificate import system_spec, write_certificate
    from formats.manifest import Grid

    f = tmp_path / "offset_case.py"
    f.write_text(OFFSET_CASE)
    pair = cases.load(f"{f}:make")
    z, k = reference_networks()
    # The source box is its initial box, [-0.1, 0.1] (a small T-cover, so a quick run): the margins
    # depend on the steps, not the box.
    box = cases.Box([-0.1], [0.1])
    small = dataclasses.replace(system_spec(pair.source), states=box, initial=box)
    paths = write_certificate(
        tmp_path / "c", pair, z, k, epsilon=0.0505, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02), source=small
    )
    for refine in (False, True):
        assert status(paths, "C3", refine) == (False, False)
    # The certificate is true in exact arithmetic (e' = 0): the closed loop, which bounds the exact
    # functions with its own rounding analysis, proves it; the float64 path cannot.
    assert status(paths, "C3", True, "closed-loop")[0] is True
    monkeypatch.setattr(M, "case_rounding", lambda *a: np.zeros(len(a[0])))
    assert status(paths, "C3")[0] is True
    assert status(paths, "C3", True)[0] is True


def test_every_margin_term_has_a_mutation_test():
    """Each public function of certifier.margins that a check calls is removed by some test above."""
    import inspect

    covered = {fn for fn, *_ in CASES.values()} | {fn for fn, *_ in ADAPTIVE.values()}
    # arithmetic: unit level below; case_rounding: above; leaf_kappa_lipschitz: test_refine's spike
    # replaces it to show the interval range alone decides there (no planted certificate found that
    # only its Lipschitz form catches: the interval range is never looser on these linear networks).
    covered |= {"case_rounding", "arithmetic", "leaf_kappa_lipschitz"}
    # The margins' term builders and their sum: tests/test_messages.py cuts each to its centre term and
    # sees a planted failure pass. The summands of rho, rho_hat and kappa are covered through the sums
    # above (step_radii, leaf_successor_radii, leaf_kappa_lipschitz); radius_breakdown and breakdown only
    # describe a worst row in the report (no check calls them).
    covered |= {
        "total",
        "domain_terms",
        "output_terms",
        "relation_terms",
        "initial_z_terms",
        "initial_output_terms",
        "successor_radius_parts",
        "kappa_lipschitz_parts",
        "radius_breakdown",
        "breakdown",
    }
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
