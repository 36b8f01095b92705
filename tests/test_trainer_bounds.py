"""nsr-train's box losses bound each margin the way the certifier does (issue 18 item 3): trainer/bounds.py
computes, in torch and differentiably, the closed-loop level's margins of a leaf box (K's linear
relaxation as an affine form, the case's step on forms, z's relaxation over the successor form) and z's
linear upper bound on the box. On every shipped kind of pair (the demo, the pendulum with its sine, pair
A, the mass-spring pair) they equal the certifier's NumPy margins up to its rounding, and they enclose
the exact closed loop at sampled points of each box (sound in real arithmetic)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cases  # noqa: E402
import trainer.train as T  # noqa: E402
from cases.system import closed_loop_step  # noqa: E402
from certifier.bounds import successors  # noqa: E402
from certifier.bounds.lipschitz import lipschitz_bounds  # noqa: E402
from certifier.bounds.relaxation import linear_lower  # noqa: E402
from trainer.bounds import leaf_bounds  # noqa: E402
from trainer.config import load_config  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
QUICK = {
    "state_step": 0.05,
    "input_step": 0.05,
    "initial_step": 0.05,
    "min_state_step": 0.0125,
    "min_input_step": 0.0125,
}
CASES = ["demo", "pendulum", str(EXAMPLES / "pair_a.py"), str(EXAMPLES / "pair_msd.py")]


@pytest.fixture(scope="module", params=CASES, ids=["demo", "pendulum", "pair_a", "pair_msd"])
def setup(request):
    """A trainer on the case with its networks moved off the guess (so every ReLU relaxation and K's
    gap matter), the certifier's problem with the same networks in float64, and leaf boxes of every
    size down to a tenth of a root cell around cells of the cover."""
    adaptive = {"min_state_step": 0.0025, "min_input_step": 0.0025} if request.param == "demo" else {}
    # leaves as boxes of (x, x_hat), the bounds compared here (relation coordinates: tests/test_trainer_coordinates.py)
    cfg = load_config(request.param, None, "default", adaptive | {"coordinates": "none"})
    tr = T.Trainer(cfg, cases.load(cfg.case, cfg.constants))
    torch.manual_seed(0)
    with torch.no_grad():
        for p in [*tr.k.parameters(), *tr.z.parameters()]:
            p.add_(0.05 * torch.randn_like(p))
    z, k = tr.z.export(), tr.k.export()
    p = tr.problem.with_networks(z, k, lipschitz_bounds(z).used, lipschitz_bounds(k).used)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(tr.cx), 128), rng.integers(0, len(tr.uc), 128)
    c = np.c_[tr.cx[i], tr.cxh[i], tr.uc[j]]
    hw = np.r_[tr.tcover.grid.steps, tr.ugrid.steps] / 2 * rng.uniform(0.1, 1.0, (128, 1))
    return tr, p, c, hw


def test_the_box_bounds_are_the_certifiers_closed_loop_margins(setup):
    tr, p, c, hw = setup
    cfg = tr.cfg
    assert tr.box_bound == "bound"
    mb, mc, md, _ = successors.margins(p, c, hw)
    lb = leaf_bounds(tr.z, tr.k, tr.t, tr.s, tr._t(c), tr._t(hw), cfg.epsilon, cfg.delta, p.k_error)
    for ours, theirs in ((lb.mb, mb), (lb.mc, mc), (lb.md, md)):
        assert np.all(np.isfinite(theirs))
        assert np.allclose(ours.detach().numpy(), theirs, rtol=0, atol=1e-9)
    ns = tr.t.n + tr.s.n
    up = -linear_lower(p.z, c[:, :ns] - hw[:, :ns], c[:, :ns] + hw[:, :ns], -1.0)
    assert np.allclose(lb.z_up.detach().numpy(), up, rtol=0, atol=1e-9)


def test_the_box_bounds_enclose_the_closed_loop_at_points_of_each_box(setup):
    """At 64 random points of every box, the exact closed loop (K, f, f_hat, z in float64) meets each
    margin at least as well as the bound says (the float32 error of K, in the bound, is not in the
    points: the inequalities hold with room to spare)."""
    tr, p, c, hw = setup
    cfg, t, s = tr.cfg, tr.t, tr.s
    n, nh = t.n, s.n
    lb = leaf_bounds(tr.z, tr.k, t, s, tr._t(c), tr._t(hw), cfg.epsilon, cfg.delta, p.k_error)
    rng = np.random.default_rng(1)
    pts = c[None] + rng.uniform(-1, 1, (64, *c.shape)) * hw[None]
    V = tr._t(pts.reshape(-1, c.shape[1]))
    with torch.no_grad():
        _, y, yh = closed_loop_step(
            t, s, lambda a, b, u: tr.k(torch.cat([a, b, u], 1)), V[:, :n], V[:, n : n + nh], V[:, n + nh :], torch
        )
        room = torch.minimum(y - tr._t(t.states.low), tr._t(t.states.high) - y).min(1).values - cfg.delta
        err = (t.output(y, torch) - s.output(yh, torch)).abs().max(1).values
        zs = tr.z(torch.cat([y, yh], 1))[:, 0] - cfg.delta
        zx = tr.z(V[:, : n + nh])[:, 0]
    shape = (64, len(c))
    tol = 1e-12
    assert np.all(room.numpy().reshape(shape) >= lb.mb.detach().numpy() - tol)
    assert np.all(cfg.epsilon - cfg.delta - err.numpy().reshape(shape) >= lb.mc.detach().numpy() - tol)
    assert np.all(zs.numpy().reshape(shape) >= lb.md.detach().numpy() - tol)
    assert np.all(zx.numpy().reshape(shape) <= lb.z_up.detach().numpy() + tol)


def test_a_case_whose_code_affine_arithmetic_does_not_model_trains_on_the_estimate(monkeypatch):
    """A target step using a function forms do not have (here ``xp.tanh``) gets the first-order estimate,
    said at the start with the reason; the trainer still runs its box losses."""
    cfg = load_config("demo", None, "default", QUICK)
    pair = cases.load(cfg.case, cfg.constants)
    step = pair.target.step_fn

    def saturating(x, u, xp):
        return step(x, xp.tanh(u), xp)

    pair = dataclasses.replace(pair, target=dataclasses.replace(pair.target, step_fn=saturating))
    tr = T.Trainer(cfg, pair)
    assert (
        tr.box_bound == "estimate" and tr.box_bound_why == "Unsupported: xp.tanh is not supported by affine arithmetic"
    )
    L = tr.box_losses(tr._t(_mid(tr)), tr._t(np.full((1, _mid(tr).shape[1]), 0.01)))
    assert set(L) == {"box", "box_b", "box_c", "box_d"} and all(torch.isfinite(v) for v in L.values())


def _mid(tr) -> np.ndarray:
    t, s = tr.t, tr.s
    return np.r_[
        (t.states.low + t.states.high) / 2, (s.states.low + s.states.high) / 2, (s.inputs.low + s.inputs.high) / 2
    ][None]


def test_a_box_the_case_has_no_enclosure_on_trains_without_it():
    """The demo's tanks take square roots: a box reaching x <= 0 has no enclosure (infinite remainder).
    Its loss is left out; the other boxes' losses stay finite and so do their gradients."""
    cfg = load_config("demo", None, "default", QUICK)
    tr = T.Trainer(cfg, cases.load(cfg.case, cfg.constants))
    assert tr.box_bound == "bound"
    c = np.r_[_mid(tr), np.zeros_like(_mid(tr))]
    h = np.full_like(c, 0.01)
    L = tr.box_losses(tr._t(c), tr._t(h))
    assert all(torch.isfinite(v) for v in L.values())
    L["box"].backward()
    assert all(torch.isfinite(p.grad).all() for p in [*tr.k.parameters(), *tr.z.parameters()] if p.grad is not None)
    alone = tr.box_losses(tr._t(c[:1]), tr._t(h[:1]))
    assert torch.allclose(L["box"], alone["box"])


def test_on_the_uniform_grid_there_are_no_box_losses():
    """Without minimum steps nsr-certify checks the uniform grid with the Lipschitz radii alone: the
    closed-loop bounds decide nothing there, so the trainer does not spend steps on them (it says so)."""
    cfg = load_config("demo", None, "default", {"state_step": 0.05, "input_step": 0.05, "initial_step": 0.05})
    tr = T.Trainer(cfg, cases.load(cfg.case, cfg.constants))
    assert tr.problem.refine is None and tr.box_bound == "off"
    L = tr.box_losses(tr._t(_mid(tr)), tr._t(np.full((1, _mid(tr).shape[1]), 0.01)))
    assert all(float(v) == 0.0 for v in L.values())


@pytest.mark.parametrize("axis", [0, 1, -1, -2])
def test_the_trainers_forms_read_axes_and_refuse_comparisons_as_the_certifiers(axis):
    """The trainer's torch forms follow certifier.bounds.affine.Form: concatenate and stack read axes as
    torch does (negative from the end of the values), and comparing a form raises instead of giving a
    bool the case could branch on."""
    from certifier.bounds.affine import Unsupported
    from trainer.bounds import TForm, txp

    a, b = torch.randn(3, 2, dtype=torch.float64), torch.randn(3, 2, dtype=torch.float64)
    fa, fb = TForm.box(a, torch.full((3, 2), 0.1)), TForm.box(b, torch.full((3, 2), 0.1))
    for ours, theirs in ((txp.concatenate, torch.cat), (txp.stack, torch.stack)):
        got, want = ours([fa, fb], axis=axis), theirs([a, b], dim=axis)
        assert got.c.shape == want.shape and torch.equal(got.c, want)
    for compare in (lambda f: f == 0, lambda f: f != f, lambda f: f < 1, lambda f: 0 >= f):
        with pytest.raises(Unsupported):
            compare(fa[:, 0])
