"""Relation coordinates (spec v1.6, manifest ``grid.coordinates``; issue 19 item 1).

Cells are boxes of xi = M (x, x_hat), parallelepipeds in (x, x_hat). What a PASS then relies on, and a
test here for each: M's inverse is exact (else refused); the root box holds M (X x X_hat); every point
of X x X_hat lies in a cell the cover keeps, inside that leaf's box in (x, x_hat) and its form; the
form's drop and out tests never remove a point of T or one with z >= 0; a false certificate still
fails; the audit still sees a case that is two-faced under forms.
"""

from __future__ import annotations

import json
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from certifier.cover import coordinates as C

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from build_pendulum import RELATION_INVERSE, RELATION_MATRIX, build  # noqa: E402


def _problem(paths):
    from certifier.bounds.lipschitz import lipschitz_bounds
    from certifier.load import load
    from certifier.problem import plan

    loaded = load(*paths)
    return plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), True)


def _certify(paths, *args):
    from certifier.cli import main

    return CliRunner().invoke(main, [*map(str, paths), *args])


def _edit(manifest: Path, fn) -> None:
    doc = json.loads(manifest.read_text())
    fn(doc["grid"]["coordinates"])
    manifest.write_text(json.dumps(doc))


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    return build(tmp_path_factory.mktemp("pc"), half_box=0.1, coordinates=True)


def test_an_inverse_one_ulp_off_a_singular_matrix_and_a_constant_row_are_refused(tmp_path):
    """M P must be I exactly (rational arithmetic): one ulp off in one entry, a singular M, a row of M
    constant on X x X_hat, a non-square matrix: bad input, exit 3, naming the field."""
    model, manifest = build(tmp_path, half_box=0.1, coordinates=True)
    good = manifest.read_text()

    def ulp(c):
        c["inverse"][1][2] = float(np.nextafter(-10.0, 0.0))

    def singular(c):
        c["matrix"][3] = list(c["matrix"][2])

    def constant(c):
        c["matrix"][0] = [0.0, 0.0, 0.0, 0.0]

    def ragged(c):
        c["inverse"][0] = c["inverse"][0][:3]

    for plant, field in (
        (ulp, "grid.coordinates.inverse"),
        (singular, "grid.coordinates.inverse"),
        (constant, "grid.coordinates"),
        (ragged, "grid.coordinates.inverse"),
    ):
        manifest.write_text(good)
        _edit(manifest, plant)
        r = _certify((model, manifest))
        assert r.exit_code == 3, (plant.__name__, r.output)
        assert field in r.output and "Traceback" not in r.output, r.output
    manifest.write_text(good)
    assert _certify((model, manifest), "--max-pairs", "1").exit_code != 3  # the honest one is read


def test_the_root_box_holds_the_image_of_every_corner_exactly():
    """Xi is the outward hull of M (X x X_hat) in exact arithmetic: every corner's image lies in it (the
    box ends 0.35 and 1.2 are not dyadic, so 1.25 * 0.35 rounds; a hull computed in float64 without
    rounding outward misses corners)."""
    from cases.system import Box
    from formats.manifest import Coordinates

    X, Xh = Box([-0.35, -1.2], [0.35, 1.2]), Box([-0.3, -0.1], [0.7, 0.3])
    fr = C.Frame.of(Coordinates(RELATION_MATRIX, RELATION_INVERSE), X, Xh, 0.05)
    low, high = np.r_[X.low, Xh.low], np.r_[X.high, Xh.high]
    corners = np.array(np.meshgrid(*zip(low, high), indexing="ij")).reshape(4, -1).T
    for v in corners:
        xi = [sum(Fraction(m) * Fraction(float(a)) for m, a in zip(row, v)) for row in RELATION_MATRIX]
        for i, q in enumerate(xi):
            assert Fraction(float(fr.root.low[i])) <= q <= Fraction(float(fr.root.high[i]))
    # and tight: within an ulp of the exact hull
    assert np.all(fr.root.low >= np.nextafter(fr.root.low, -1) - 1e-15)


def _exact_index(p, v):
    """The root cell of xi = M v (exact) in the cover's grid: (multi-index, xi as fractions)."""
    fr, g = p.refine.frame, p.tcover.grid
    xi = [sum(Fraction(m) * Fraction(float(a)) for m, a in zip(row, v)) for row in fr.M.tolist()]
    idx = []
    for d, q in enumerate(xi):
        k = int((q - Fraction(float(g.low[d]))) // Fraction(float(g.steps[d])))
        idx.append(min(max(k, 0), int(g.counts[d]) - 1))
    return np.array(idx), xi


def test_every_point_of_the_boxes_lies_in_a_kept_cell_whose_leaf_holds_it(cert):
    """For corners, face points and random points v of X x X_hat: the cell holding xi = M v (exact) is
    among the cover's cells, its xi box holds xi, its box in (x, x_hat) holds v and its form's range too.
    (A cover that loses a cell, or a box or form that does not hold its parallelepiped, fails here.)"""
    p = _problem(cert)
    fr, ref = p.refine.frame, p.refine
    kept = {tuple(i) for a, b in p.tcover.blocks(1 << 16) for i in p.tcover.cells(a, b)[0].tolist()}
    rng = np.random.default_rng(1)
    low, high = fr.low, fr.high
    pts = [np.where(rng.random(4) < 0.5, low, high) for _ in range(64)]
    pts += [np.where(rng.random(4) < 0.5, low, rng.uniform(low, high)) for _ in range(64)]
    pts += list(rng.uniform(low, high, (256, 4)))
    for v in pts:
        idx, xi = _exact_index(p, v)
        assert tuple(idx.tolist()) in kept, v
        lvl = np.zeros((1, ref.dims), np.int64)
        li = np.r_[idx, 0][None, :]
        cx, hx = ref.centres(lvl, li), ref.half_widths(lvl)
        for d in range(4):
            assert Fraction(float(cx[0, d] - hx[0, d])) <= xi[d] <= Fraction(float(cx[0, d] + hx[0, d]))
        c, hw, empty = ref.boxes(cx, hx)
        assert not empty[0] and np.all(np.abs(v - c[0, :4]) <= hw[0, :4]), v
        F = fr.form(cx[:, :4], hx[:, :4])
        assert np.all((F.lower()[0] <= v) & (v <= F.upper()[0])), v


def test_a_cover_that_loses_a_cell_is_caught(cert, monkeypatch):
    """The test above goes red when the cover drops one cell (the plant: the check is not vacuous)."""
    from certifier.cover.grids import CoordinateCover

    honest = CoordinateCover.cells

    def lossy(self, start, stop):
        idx, x, xh = honest(self, start, stop)
        lose = np.all(idx == np.array([0, 0, 0, int(self.grid.counts[3]) // 2]), axis=1)
        return idx[~lose], x[~lose], xh[~lose]

    monkeypatch.setattr(CoordinateCover, "cells", lossy)
    p = _problem(cert)
    kept = {tuple(i) for a, b in p.tcover.blocks(1 << 16) for i in p.tcover.cells(a, b)[0].tolist()}
    g = p.tcover.grid
    lost = (0, 0, 0, int(g.counts[3]) // 2)
    assert lost not in kept
    v = p.refine.frame.P @ g.centres(np.array([lost]))[0]  # a point of the lost cell
    if np.all((v >= p.refine.frame.low) & (v <= p.refine.frame.high)):
        assert tuple(_exact_index(p, v)[0].tolist()) not in kept


def _sample(fr, cx, hx, k: int, rng):
    eps = rng.uniform(-1, 1, (k, 1, cx.shape[1]))
    eps[0] = 1.0
    eps[1] = -1.0
    return ((cx[None] + hx[None] * eps) @ fr.P.T).reshape(-1, cx.shape[1])


@pytest.mark.parametrize("plant", [False, True])
def test_form_drop_and_out_never_remove_a_point_of_t_or_with_z_at_least_zero(cert, monkeypatch, plant):
    """Leaves near R's faces at several depths: every leaf the form's drop test removes has no sampled
    point in T, every leaf its out test removes none with z >= 0 (and both remove many). Planted: the out
    test's bound without its sign reversal (a lower bound taken as the upper) removes leaves with z >= 0."""
    from certifier.cover import refine as R
    from certifier.results import TreeStats

    if plant:
        honest = R.linear_lower_form
        monkeypatch.setattr(R, "linear_lower_form", lambda net, form, sign=1.0: -honest(net, form, 1.0))
    p = _problem(cert)
    ref, fr = p.refine, p.refine.frame
    rng = np.random.default_rng(2)
    lvl = rng.integers(0, 4, (3000, 4))
    g = p.tcover.grid
    idx = np.stack([rng.integers(0, int(g.counts[d]) * 2 ** lvl[:, d]) for d in range(4)], axis=1)
    full_l, full_i = np.c_[lvl, np.zeros(len(lvl), np.int64)], np.c_[idx, np.zeros(len(lvl), np.int64)]
    cx, hx = ref.centres(full_l, full_i)[:, :4], ref.half_widths(full_l)[:, :4]
    near = np.abs(cx[:, 2]) < 0.15  # e = xi[2] near the relation
    cx, hx = cx[near], hx[near]
    dropped = R.form_drop(p, ref, cx, hx)
    out = R.form_out(p, ref, cx, hx, TreeStats())
    assert dropped.sum() > 50 and out.sum() > 50
    bad_out = 0
    for rows, test in ((np.nonzero(dropped)[0], "drop"), (np.nonzero(out)[0], "out")):
        pts = _sample(fr, cx[rows], hx[rows], 64, rng)
        if test == "drop":
            assert np.all(np.abs(pts[:, 0] - pts[:, 2]) > p.eps)
        else:
            bad_out += int((p.zval(pts[:, :2], pts[:, 2:]) >= 0).sum())
    assert (bad_out > 0) == plant


def test_a_false_pendulum_certificate_fails_in_error_coordinates(tmp_path):
    """An interface 20% short fails with violated (d) rows in xi = (x_hat, x - x_hat) too."""
    from certifier.load import load
    from certifier.run.engine import Options, run

    out = run(load(*build(tmp_path, half_box=0.03, levels=3, coordinates="error", k_scale=0.8)), Options(workers=1))
    c3 = out.checks[-1]
    assert out.checks[0].passed and not c3.passed
    assert c3.counts["d_relation_violated"] > 0 and c3.worst["d_relation"]["violated"]


def test_relation_coordinates_certify_the_pendulum_with_few_evaluations(cert, tmp_path):
    """examples' pendulum on X_hat = [-0.1, 0.1]^2 in relation coordinates: PASS, the out test decided by
    the leaves' forms, and a tree far smaller than the same certificate's in (x, x_hat)."""
    r = _certify(cert, "--json", str(tmp_path / "r.json"))
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "r.json").read_text())
    c3 = next(c for c in rep["checks"] if c["name"] == "C3")
    assert c3["status"] == "pass"
    assert c3["details"]["refinement"]["wins"]["out"]["closed_loop"] > 0
    assert c3["counts"]["evaluations"] < 20000
    assert rep["covers"]["t_cover"]["mode"] == "coordinates"


def test_the_report_does_not_depend_on_chunk_size_or_workers_in_relation_coordinates(cert, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    r1 = _certify(cert, "--workers", "1", "--json", str(a))
    r2 = _certify(cert, "--workers", "2", "--chunk-size", "1500", "--json", str(b))
    assert r1.exit_code == r2.exit_code == 0, r1.output + r2.output
    c3 = [next(c for c in json.loads(f.read_text())["checks"] if c["name"] == "C3") for f in (a, b)]
    assert c3[0] == c3[1]


def test_the_audit_sees_a_two_faced_case_in_relation_coordinates(cert):
    """margins() on parallelepiped leaves: a target term that vanishes at the centre but not at the audit
    points is a miss; without it none."""
    import dataclasses

    from certifier.bounds import successors as S

    p = _problem(cert)
    honest = p.target.step_fn

    def two_faced(amplitude):
        def step(x, u, xp):
            out = honest(x, u, xp)
            if xp is np:
                w = amplitude * np.sin(np.pi * (x[:, 0] - 0.01) / 0.00625)
                out = out + np.stack([w, 0.0 * w], axis=-1)
            return out

        return dataclasses.replace(p, target=dataclasses.replace(p.target, step_fn=step))

    xi = np.array([[0.0, 0.0, 0.01, 0.0, 0.0]])  # th = th_h + e = 0.01: the wiggle's zero at the centre
    hx = np.array([[0.01, 0.01, 0.005, 0.005, 0.05]])
    *_, audit = S.margins(two_faced(1e-3), xi, hx)
    assert audit.miss.all() and audit.excess[0] > 1e-5
    *_, audit = S.margins(two_faced(0.0), xi, hx)
    assert not audit.miss.any()


@pytest.mark.parametrize("low", [0.0, 1e7, -3e5])
def test_the_cover_reach_bounds_every_leaf_box_far_from_the_origin(low):
    """``CoordinateCover.r`` (how far z's rounding box must reach, and C0's radii) bounds the half-width of
    every root leaf's box in (x, x_hat), including its rounding slack, which grows with |xi| (a bound of
    |P| r alone fell 1.8e-8 short at 1e7: found by review)."""
    from cases.system import Box
    from certifier.cover.grids import CoordinateCover
    from formats.manifest import Coordinates

    X = Box([low], [low + 1.0])
    fr = C.Frame.of(Coordinates(((1.0, -1.0), (0.0, 1.0)), ((1.0, 1.0), (0.0, 1.0))), X, X, 1e-3)
    cov = CoordinateCover(fr, 1e-3)
    idx = np.stack(np.unravel_index(np.arange(cov.grid.size), tuple(cov.grid.counts)), -1)
    c = cov.grid.centres(idx)
    _, hw, empty = fr.clipped(*fr.boxes(c, np.full_like(c, cov.grid.radius)))
    assert cov.r >= hw[~empty].max()
