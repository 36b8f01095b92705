"""Adaptive initial cells (spec v1.5, manifest grid.min_initial_step; issue 19 item 4): C2 halves an
initial cell that fails only for its width, and the children tile it, so a claim false inside a cell
still fails, and the counts do not depend on the chunk size."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import tent_z

import cases
import certifier.checks as C
from cases.linear import reference_networks
from certifier.bounds.lipschitz import lipschitz_bounds
from certifier.cover.grids import AxisGrid
from certifier.load import load
from certifier.problem import initial_levels, plan
from formats.certificate import write_certificate
from formats.errors import FormatError
from formats.manifest import Grid, read_manifest
from formats.network import mlp

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _problem(paths, refine: bool = True):
    """The problem nsr-certify builds from the files (C2 alone is checked here: C3 would take minutes)."""
    loaded = load(*paths)
    return plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), refine)


def _c2(paths, refine: bool = True, chunk: int = 16384):
    return C.check_c2(_problem(paths, refine), chunk)


def _linear(tmp_path, initial_step: float, min_initial_step: float | None, z=None):
    pair = cases.load("linear")
    z0, k = reference_networks()
    grid = Grid(0.04, 0.04, initial_step, witness_step=0.02, min_initial_step=min_initial_step)
    return write_certificate(tmp_path, pair, z0 if z is None else z, k, epsilon=0.1, grid=grid)


def test_initial_cells_failing_for_their_width_pass_when_they_may_split(tmp_path):
    """The linear pair's reference certificate with initial cells of width 0.2: every cell fails C2 for
    its width (its centre has a related witness). With min_initial_step 0.0125 each is halved once and
    both halves pass; with splitting off (``--refine off``) or no minimum step it still fails."""
    coarse = _c2(_linear(tmp_path / "a", 0.2, None))
    assert coarse.passed is False and coarse.counts["failed"] == 5 and coarse.counts["violated"] == 0
    paths = _linear(tmp_path / "b", 0.2, 0.0125)
    assert json.loads(paths[1].read_text())["grid"]["min_initial_step"] == 0.0125
    fine = _c2(paths)
    assert fine.passed is True
    assert fine.counts | {"pairs": 0} == {
        "initial_cells": 5,
        "witnesses": 3000,
        "pairs": 0,
        "failed": 0,
        "violated": 0,
        "inconclusive": 0,
        "nonfinite": 0,
        "split": 5,
        "leaves": 10,
        "max_halvings": 4,
    }
    assert fine.counts["pairs"] == 15 * 3000  # the five cells and their ten children
    assert _c2(paths, refine=False).passed is False


@pytest.mark.parametrize("b", [-0.5 + 0.02 * 7 + 0.004, 0.1234567, -0.0003])
def test_a_claim_false_inside_an_initial_cell_fails_however_finely_it_is_split(tmp_path, b):
    """z dips below 0 for every witness on a 2e-3 interval around b, inside an initial cell and away from
    its grid points: claim 1 is false. Split down to 1/16 of the step, the children still tile their
    parent, so the child holding the dip fails (violated when its centre is in the dip)."""
    paths = _linear(tmp_path, 0.02, 0.02 / 16, z=tent_z(b))
    c2 = _c2(paths)
    assert c2.passed is False and c2.counts["failed"] >= 1 and c2.counts["max_halvings"] == 4
    worst = c2.worst["initial"]
    rows = worst.get("violated", []) + worst.get("inconclusive", [])
    assert any(abs(r["centre"][0] - b) <= r["half_width"] + 1e-12 for r in rows)


def test_children_that_do_not_tile_their_parent_are_caught(tmp_path, monkeypatch):
    """Planted: the finer grid a quarter of the width instead of half (the children then cover only the
    low half of each parent): the dip at the upper part of a cell is never looked at and C2 passes. The
    test above exists to catch exactly this."""
    b = -0.5 + 0.02 * 7 + 0.015  # in the upper half of the 8th cell
    paths = _linear(tmp_path, 0.02, 0.02 / 16, z=tent_z(b))
    assert _c2(paths).passed is False
    real = AxisGrid.finer
    monkeypatch.setattr(
        AxisGrid, "finer", lambda g, level: dataclasses.replace(real(g, level + 1), counts=real(g, level).counts)
    )
    assert _c2(paths).passed is True


def test_violated_cells_are_never_split_and_counts_do_not_depend_on_the_chunk(tmp_path):
    """A cell whose centre no witness relates is a counterexample: it is final at level 0. Every count
    and margin is the same for any chunk size."""
    paths = _linear(tmp_path, 0.02, 0.02 / 16, z=tent_z(-0.5 + 0.02 * 7 + 0.01))  # the dip on a centre
    p = _problem(paths)
    assert p.c2_levels == 4
    results = [C.check_c2(p, chunk) for chunk in (3000, 7001, 1 << 16)]
    for r in results[1:]:
        assert r.counts == results[0].counts and r.margins == results[0].margins and r.worst == results[0].worst
    viol = results[0].worst["initial"]["violated"]
    assert viol and all(r["level"] == 0 for r in viol)


def test_min_initial_step_is_validated(tmp_path):
    paths = _linear(tmp_path, 0.02, 0.01)
    doc = json.loads(paths[1].read_text())
    for bad, msg in ((0.04, "above the root step"), (-1.0, "must be > 0"), (0.02 / 2**31, "2**30")):
        doc["grid"]["min_initial_step"] = bad
        paths[1].write_text(json.dumps(doc))
        with pytest.raises(FormatError) as err:
            read_manifest(paths[1])
        assert "grid.min_initial_step" in str(err.value) and msg in str(err.value)


def test_the_levels_are_the_halvings_that_keep_the_step_at_least_the_minimum():
    g = AxisGrid(np.array([0.0, 0.0]), np.array([0.1, 0.05]), np.array([10, 20]))
    assert initial_levels(g, None) == 0
    assert initial_levels(g, 0.1) == 0
    assert initial_levels(g, 0.05) == 1
    assert initial_levels(g, 0.0125) == 3
    assert initial_levels(g, 0.0124) == 3
    f = g.finer(2)
    assert np.array_equal(f.steps, g.steps / 4) and np.array_equal(f.counts, g.counts * 4)


def _pendulum_problem(z, step: float, min_step: float):
    """The shipped pendulum certificate's problem (2-D source) with another z and initial grid."""
    loaded = load(EXAMPLES / "pendulum" / "model.onnx", EXAMPLES / "pendulum" / "manifest.json")
    p0 = plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), True)
    p = p0.with_networks(z, p0.k, lipschitz_bounds(z).used, p0.LK)
    g = AxisGrid.over(p.source.initial, step)
    return dataclasses.replace(p, s0grid=g, r0=g.radius, c2_levels=initial_levels(g, min_step))


def _bump_z(n: int, nh: int, b, w: float = 2e-3, dip: bool = True):
    """z = 0.7 - 2 relu(1 - |x_hat - b|_1 / w): below 0 for every witness on a small diamond around b."""
    W1, b1 = np.zeros((2 * nh, n + nh)), np.zeros(2 * nh)
    for d in range(nh):
        W1[2 * d, n + d], b1[2 * d] = 1.0, -b[d]
        W1[2 * d + 1, n + d], b1[2 * d + 1] = -1.0, b[d]
    W2, b2 = -np.ones((1, 2 * nh)) / w, np.array([1.0])
    W3, b3 = np.array([[-2.0 if dip else 0.0]]), np.array([0.7])
    return mlp([(W1, b1), (W2, b2), (W3, b3)], ("x", "x_hat"))


@pytest.mark.parametrize("b", [(-0.0877, 0.0371), (0.0511, -0.0499), (0.19, 0.19)])
def test_a_dip_in_two_dimensions_fails_and_without_it_the_split_cells_pass(b):
    """In 2-D (the pendulum's source): with no dip the coarse cells (0.1) fail for their width and pass
    split; a dip anywhere, away from every grid point, fails C2 at every chunk size with equal counts."""
    n, nh = 2, 2
    clean = _pendulum_problem(_bump_z(n, nh, (0.0, 0.0), dip=False), 0.1, 0.1 / 8)
    assert clean.c2_levels == 3
    r = C.check_c2(clean, 1 << 16)
    assert r.passed and r.counts["split"] > 0
    q = _pendulum_problem(_bump_z(n, nh, b), 0.1, 0.1 / 8)
    rs = [C.check_c2(q, chunk) for chunk in (400, 1 << 16)]
    assert rs[0].passed is False and rs[0].counts["failed"] >= 1
    assert rs[0].counts == rs[1].counts and rs[0].worst == rs[1].worst


def test_a_non_finite_evaluation_fails_c2_even_when_the_split_children_pass(tmp_path, monkeypatch):
    """NaN or inf at some (child centre, witness) evaluations: the children may still find a finite
    witness and pass, but the check fails on the non-finite count, as without splitting."""
    from certifier.problem import Problem

    paths = _linear(tmp_path, 0.2, 0.0125)
    p = _problem(paths)
    assert C.check_c2(p, 1 << 16).passed
    real = Problem.zval
    for bad in (np.nan, np.inf):

        def zval(self, x, xh, bad=bad):
            out = real(self, x, xh).copy()
            out[(np.abs(xh[:, 0] - 0.05) < 1e-9) & (np.arange(len(out)) % 2 == 0)] = bad  # a child's centre
            return out

        monkeypatch.setattr(Problem, "zval", zval)
        r = C.check_c2(p, 1 << 16)
        assert r.passed is False and r.counts["nonfinite"] > 0 and r.counts["split"] > 0


def test_subnormal_steps_and_widths_are_refused(tmp_path):
    """Halving a subnormal step is not exact, and the children of such a cell did not tile it (a hostile
    review found a false C2 PASS with X_hat0 of width 1e-307): steps and positive box widths below
    2**-900 are bad input."""
    paths = _linear(tmp_path, 0.02, 0.01)
    doc = json.loads(paths[1].read_text())
    for key, grid in (
        ("min_initial_step", {"initial_step": 2e-300, "min_initial_step": 1e-300}),
        ("initial_step", {"initial_step": 1e-300, "min_initial_step": None}),
    ):
        bad = json.loads(json.dumps(doc))
        bad["grid"].update(grid)
        bad["grid"] = {k: v for k, v in bad["grid"].items() if v is not None}
        paths[1].write_text(json.dumps(bad))
        with pytest.raises(FormatError) as err:
            read_manifest(paths[1])
        assert f"grid.{key}" in str(err.value) and "2**-900" in str(err.value)
    bad = json.loads(json.dumps(doc))
    bad["systems"]["source"]["initial"] = {"low": [0.0], "high": [1e-307]}
    paths[1].write_text(json.dumps(bad))
    with pytest.raises(FormatError) as err:
        read_manifest(paths[1])
    assert "systems.source.initial" in str(err.value) and "2**-900" in str(err.value)


def test_a_zero_width_dimension_is_not_split():
    """X_hat0 of width 0 along a dimension: the finer grid keeps one cell there, so no child repeats."""
    g = AxisGrid(np.array([-0.2, 0.0]), np.array([0.1, 0.0]), np.array([4, 1]))
    f = g.finer(3)
    assert np.array_equal(f.counts, [32, 1]) and np.array_equal(f.steps, [0.1 / 8, 0.0])
    assert initial_levels(g, 0.1 / 8) == 3


def test_a_zero_width_dimension_gives_two_children_not_four():
    """X_hat0 = [-0.2, 0.2] x {0} in the pendulum's 2-D source: a split cell has 2 children (the width-0
    dimension stays one cell), so every split adds one leaf; the counts agree for any chunk."""
    from cases.system import Box

    q = _pendulum_problem(_bump_z(2, 2, (0.0, 0.0), dip=False), 0.1, 0.1 / 8)
    g = AxisGrid.over(Box([-0.2, 0.0], [0.2, 0.0]), 0.1)
    q = dataclasses.replace(q, s0grid=g, r0=g.radius, c2_levels=initial_levels(g, 0.1 / 8))
    rs = [C.check_c2(q, chunk) for chunk in (len(q.witnesses), 1 << 16)]
    r = rs[0]
    assert r.counts["split"] > 0 and r.counts["leaves"] == g.size + r.counts["split"]
    assert rs[1].counts == r.counts and rs[1].worst == r.worst


def _c2_fields(r) -> tuple:
    return r.passed, r.counts, r.margins, r.worst, r.reasons


def test_c2_in_blocks_adds_up_to_c2_in_one_piece(tmp_path):
    """C2 over any split of the root initial cells into blocks, added up in any order, is C2 in one piece,
    field by field (what a pool computes: the report is the same wherever each block ran); the cells here
    are violated (the dip on a centre), split and passing."""
    import functools
    import operator

    paths = _linear(tmp_path, 0.02, 0.02 / 16, z=tent_z(-0.5 + 0.02 * 7 + 0.004))
    p = _problem(paths)
    whole = C.check_c2(p, 1 << 16)
    assert whole.counts["violated"] and whole.counts["split"] and not whole.passed
    for count in (2, 3, 7, 10**6):
        blocks = C.initial_blocks(p, count)
        assert blocks[0][0] == 0 and blocks[-1][1] == p.s0grid.size
        assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(blocks, blocks[1:]))
        assert len(blocks) == min(count, p.s0grid.size)
        parts = [C.initial_block(p, a, b, 7001) for a, b in blocks]
        merged = functools.reduce(operator.add, reversed(parts))
        assert _c2_fields(C.initial_result(p, merged)) == _c2_fields(whole)


def test_c2_blocks_tile_the_cells_exactly_past_float_precision():
    """Block edges are integer arithmetic: with float division a grid of 2^53 + 1 cells lost its last
    cell, 2^53 + 3 indexed one past the grid and 10^17 + 7 lost 7 (helper-23)."""
    from types import SimpleNamespace

    for n in (2**53 + 1, 2**53 + 3, 10**17 + 7, 5, 1):
        blocks = C.initial_blocks(SimpleNamespace(s0grid=SimpleNamespace(size=n)), 8)
        assert blocks[0][0] == 0 and blocks[-1][1] == n and len(blocks) == min(8, n)
        assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(blocks, blocks[1:]))


def test_a_long_c2_runs_on_a_pool_with_the_same_result(tmp_path, monkeypatch):
    """C2's blocks after the first, timed one, would take parallel_min_seconds or more: they run on the local
    pool (said in the report's meta) and C2's result is the in-process one field by field; below it, C2
    stays in this process."""
    import certifier.run.engine as E

    paths = _linear(tmp_path, 0.02, 0.02 / 16, z=tent_z(-0.5 + 0.02 * 7 + 0.004))  # C2 fails: C3 never runs
    alone = E.run(load(*paths), E.Options(workers=1))
    assert "c2_workers" not in alone.backend
    said: list[str] = []
    pooled = E.run(load(*paths), E.Options(workers=2, parallel_min_seconds=0.0), say=said.append)
    assert pooled.backend["c2_workers"] == 2
    assert any(s.startswith("C2: the ") and "at the first block's rate" in s for s in said), said
    (c2a,), (c2p,) = ([c for c in out.checks if c.name == "C2"] for out in (alone, pooled))
    assert not c2a.passed and _c2_fields(c2p) == _c2_fields(c2a)
    slow = E.run(load(*paths), E.Options(workers=2, parallel_min_seconds=1e9))  # the first block's rate: stays here
    (c2s,) = (c for c in slow.checks if c.name == "C2")
    assert "c2_workers" not in slow.backend and _c2_fields(c2s) == _c2_fields(c2a)
