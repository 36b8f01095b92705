"""The covers: exact tiling, every cell that meets T kept, the projection window equal to filtering."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cases
from certifier.cover.grids import AxisGrid, TCover


def kept(tc: TCover, chunk: int = 4096) -> np.ndarray:
    idx = np.concatenate([tc.cells(a, b)[0] for a, b in tc.blocks(chunk)])
    order = np.lexsort(idx.T[::-1])
    return idx[order]


def test_grid_shrinks_the_step_to_tile_the_box():
    g = AxisGrid.over(cases.Box([0.0, -1.0], [1.0, 0.3]), 0.3)
    assert g.counts.tolist() == [4, 5]
    np.testing.assert_allclose(g.steps * g.counts, [1.0, 1.3])
    assert np.all(g.steps <= 0.3) and g.radius == pytest.approx(0.13)
    c = g.all_centres()
    assert c.min(0).tolist() == pytest.approx([0.125, -0.87]) and c.max(0).tolist() == pytest.approx([0.875, 0.17])


@pytest.mark.parametrize("name, step", [("linear", 0.05), ("demo", 0.02), ("double-pendulum", 0.1)])
def test_projection_window_keeps_exactly_what_filtering_keeps(name, step):
    pair = cases.load(name)
    proj = TCover(pair.target, pair.source, step, pair.defaults["epsilon"])
    # the same projections written as plain functions: the certifier must filter the full grid for them
    t = dataclasses.replace(pair.target, output_fn=lambda x, xp, c=pair.target.output_fn.coords: x[:, list(c)])
    s = dataclasses.replace(pair.source, output_fn=lambda x, xp, c=pair.source.output_fn.coords: x[:, list(c)])
    filt = TCover(t, s, step, pair.defaults["epsilon"])
    assert proj.mode == "projection" and filt.mode == "filter"
    assert proj.candidates < filt.candidates
    np.testing.assert_array_equal(kept(proj), kept(filt))


@pytest.mark.parametrize("name, step", [("linear", 0.05), ("demo", 0.02)])
def test_every_cell_that_meets_t_is_kept_including_centres_outside_t(name, step):
    pair = cases.load(name)
    eps = pair.defaults["epsilon"]
    tc = TCover(pair.target, pair.source, step, eps)
    cells = {tuple(r) for r in kept(tc)}
    rng = np.random.default_rng(0)
    # Points of T: sample, keep those within epsilon (many near the boundary of T).
    x = pair.target.states.sample(rng, 200000)
    xh = pair.source.states.sample(rng, 200000)
    near = np.max(np.abs(pair.target.output(x, np) - pair.source.output(xh, np)), axis=1) <= eps
    pts = np.concatenate([x[near], xh[near]], 1)
    idx = np.clip(np.floor((pts - tc.grid.low) / tc.grid.steps).astype(int), 0, tc.grid.counts - 1)
    missing = [tuple(r) for r in idx if tuple(r) not in cells]
    assert not missing, f"{len(missing)} points of T fall in cells the cover dropped"
    # Some kept cells have their centre outside T: a centre-in-T grid would miss them.
    c = tc.grid.centres(kept(tc))
    d = np.max(
        np.abs(pair.target.output(c[:, : pair.target.n], np) - pair.source.output(c[:, pair.target.n :], np)), axis=1
    )
    assert np.mean(d > eps) > 0.05
