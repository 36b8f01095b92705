"""nsr-train's box losses (issue 18 item 3): failing leaves are kept as boxes with their sizes, and the
losses bound each margin over a box as the closed-loop level does, to first order. On pair A (linear
systems, an affine K) the estimate of the successors and of the output error is exact: it equals the
range over the box's corners. A box the certifier fails on (c) has a positive loss whose gradient
reaches the networks; a box well inside the relation has none."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cases  # noqa: E402
import trainer.train as T  # noqa: E402
from cases.system import closed_loop_step  # noqa: E402
from trainer.config import load_config  # noqa: E402

PAIR_A = str(Path(__file__).resolve().parents[1] / "examples" / "pair_a.py")


@pytest.fixture(scope="module")
def tr() -> T.Trainer:
    cfg = load_config(PAIR_A, None, "default", {})
    return T.Trainer(cfg, cases.load(cfg.case, cfg.constants))


def _corners(c: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.array([c + np.array(s) * h for s in itertools.product((-1.0, 1.0), repeat=len(c))])


def test_an_affine_closed_loop_is_bounded_exactly(tr, monkeypatch):
    """The spread of y, yh and the output error over a box is the exact range over its corners."""
    rng = np.random.default_rng(1)
    n, nh, m = tr.t.n, tr.s.n, tr.s.m
    c = np.r_[rng.uniform(-0.1, 0.1, n + nh), rng.uniform(-0.5, 0.5, m)]
    h = rng.uniform(0.002, 0.02, n + nh + m)
    seen = {}
    real = T.closed_loop_step

    def spy(t, s, k, x, xh, uh, xp):
        out = real(t, s, k, x, xh, uh, xp)
        seen["y"], seen["yh"] = out[1].detach().numpy(), out[2].detach().numpy()
        return out

    monkeypatch.setattr(T, "closed_loop_step", spy)
    tr.box_estimate(tr._t(c[None]), tr._t(h[None]))
    d = len(c)
    y = seen["y"].reshape(1 + 2 * d, n)[:, :]
    est_c, est_r = y[0], (np.abs(y[1 : 1 + d] - y[1 + d :]) / 2).sum(0)
    V = _corners(c, h)
    with torch.no_grad():
        _, yc, yhc = closed_loop_step(
            tr.t,
            tr.s,
            lambda a, b, u: tr.k(torch.cat([a, b, u], 1)),
            *map(tr._t, (V[:, :n], V[:, n : n + nh], V[:, n + nh :])),
            torch,
        )
    yc = yc.numpy()
    assert np.allclose(est_c - est_r, yc.min(0), atol=1e-12) and np.allclose(est_c + est_r, yc.max(0), atol=1e-12)


def test_a_box_outside_the_output_margin_has_a_loss_that_reaches_the_networks(tr):
    """A box whose output error passes epsilon (e = 0.09, the relation's face at 0.1, and a wide input
    cell) fails (c); its loss is positive and moves the networks (z, by taking the leaf out of R: the
    output is one integrator away from K). A small box at the relation's centre passes."""
    n, nh, m = tr.t.n, tr.s.n, tr.s.m
    inside = np.r_[np.zeros(n + nh), 0.0]
    small = np.full(n + nh + m, 0.003)
    L = tr.box_losses(tr._t(inside[None]), tr._t(small[None]))
    assert all(float(v.detach()) == 0.0 for v in L.values()), L
    edge = np.r_[[0.09, 0.0], [0.0, 0.0], 0.0]
    wide = np.r_[np.full(n + nh, 0.02), 0.5]
    L = tr.box_losses(tr._t(edge[None]), tr._t(wide[None]))
    assert L["box_c"].item() > 0 and L["box"].item() > 0
    tr.k.zero_grad()
    tr.z.zero_grad()
    L["box"].backward()
    grads = [p.grad for p in [*tr.k.parameters(), *tr.z.parameters()] if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)


@pytest.mark.parametrize("adaptive", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["uniform", "adaptive"])
def test_counterexamples_are_boxes_with_their_sizes(adaptive):
    """The failing cells a round collects carry their half-widths: the grid's on the uniform grid, the
    leaf's own with adaptive cells (at most the root cell's, widened by a few ulps, at least the finest leaf's), and
    each box lies in the cell grid it came from."""
    quick = {"state_step": 0.05, "input_step": 0.05, "initial_step": 0.05, "chunk_size": 2000, "init": "random"}
    if adaptive:  # leaves as boxes of (x, x_hat) (in relation coordinates: tests/test_trainer_coordinates.py)
        quick |= {"min_state_step": 0.0125, "min_input_step": 0.0125, "coordinates": "none"}
    cfg = load_config("demo", None, "default", quick)
    tr = T.Trainer(cfg, cases.load(cfg.case, cfg.constants))
    tr.round_blocks = tr.round_blocks[:2]
    rr = tr.certify_round()
    d = tr.t.n + tr.s.n + tr.s.m
    F = rr.failures
    assert len(F) and F.shape[1] == 2 * d and tr.ce.shape[1] == 2 * d
    half = np.r_[tr.tcover.grid.steps, tr.ugrid.steps] / 2
    hw = F[:, d:]
    if not adaptive:
        assert np.array_equal(hw, np.broadcast_to(half, hw.shape))
    else:
        assert np.all(hw <= half * (1 + 1e-9)) and np.all(hw >= half / 4) and np.any(hw < half / 1.5)
    # a box's lower corner sits on its grid: a whole number of its own widths from the box's low end
    low = np.r_[tr.t.states.low, tr.s.states.low, tr.s.inputs.low]
    k = (F[:, :d] - hw - low) / (2 * hw)
    assert np.allclose(k, np.round(k), atol=1e-6)


def test_the_guessed_target_box_holds_the_relation_from_the_source_box():
    """With no target box set, nsr-train takes the target states the guess's relation reaches from the
    source box, plus room (pair A without its target_box: the hand-chosen [-0.4, 0.4] x [-0.85, 0.85]
    lies inside, the case's X outside), and says where it came from. Every sampled related (x, x_hat)
    with x_hat in the source box has x in the reach."""
    cfg = load_config(PAIR_A, None, "default", {})
    cfg.target_box = None
    pair = cases.load(cfg.case, cfg.constants)
    tr = T.Trainer(cfg, pair)
    assert cfg.sources["target_box"] == "trainer"
    lo, hi = tr.t.states.low, tr.t.states.high
    assert np.all(lo <= [-0.4, -0.85]) and np.all(hi >= [0.4, 0.85])
    assert np.all(lo > pair.target.states.low) and np.all(hi < pair.target.states.high)
    g = tr.guess
    rlo, rhi = g.target_reach((tr.s.states.low, tr.s.states.high))
    rng = np.random.default_rng(0)
    xh = rng.uniform(tr.s.states.low, tr.s.states.high, (200_000, 2))
    x = rng.uniform(pair.target.states.low, pair.target.states.high, (200_000, 2))
    z = (g.bounds - np.abs(np.concatenate([x, xh], 1) @ g.faces.T)).min(axis=1)
    related = x[z >= 0]
    assert len(related) > 100
    assert np.all(related >= rlo - 1e-12) and np.all(related <= rhi + 1e-12)
    assert np.all(rlo >= lo) and np.all(rhi <= hi)
