"""C3's bound levels (issue 19 item 2, ``certifier.cover.levels``): the levels' shared bounds are the
standalone ones bit for bit and computed once per row, the order is data, a level only ever tightens,
and rows that fail genuinely or already pass never reach a further level."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import build_linear

import certifier.bounds.relaxation as X
from certifier.bounds.relaxation import BoxBounds, interval_bounds, linear_lower, linear_range
from certifier.cover import levels as L
from certifier.load import load
from certifier.run.engine import Options, run
from formats.network import Network, mlp

GRID = dict(state_step=0.06, input_step=0.06, min_state_step=0.015, min_input_step=0.015)


def _net(rng, d=5, h=13, o=2, clamp=False, affine=False) -> Network:
    W = [(rng.normal(size=(h, d)), rng.normal(size=h)), (rng.normal(size=(h, h)), rng.normal(size=h))]
    W = (
        [*W, (rng.normal(size=(o, h)), rng.normal(size=o))]
        if not affine
        else [(rng.normal(size=(o, d)), rng.normal(size=o))]
    )
    bounds = (np.full(o, -0.5), np.full(o, 0.5)) if clamp else None
    return mlp(W, ("v",), clamp=bounds)


@pytest.mark.parametrize(
    "clamp, affine", [(False, False), (True, False), (True, True)], ids=["mlp", "clamped", "affine"]
)
def test_box_bounds_are_the_standalone_bounds_bit_for_bit(clamp, affine):
    """Deep networks store their layers' IBP inputs; one affine layer (the pendulum's K) reads its box."""
    rng = np.random.default_rng(3)
    net = _net(rng, clamp=clamp, affine=affine)
    N = 2500  # more than one fixed block
    c, hw = rng.normal(size=(N, 5)), rng.uniform(0, 0.4, (N, 5))
    lo, hi = c - hw, c + hw
    bb = BoxBounds(net, lo, hi)
    first = np.sort(rng.choice(N, 1500, replace=False))
    sub = rng.permutation(rng.choice(first, 700, replace=False))  # unsorted, all computed already
    more = rng.choice(N, 900, replace=False)  # some computed, some new
    for a, b in zip(bb.interval(first), interval_bounds(net, lo[first], hi[first])):
        assert np.array_equal(a, b)
    for a, b in zip(bb.linear_range(sub), linear_range(net, lo[sub], hi[sub])):
        assert np.array_equal(a, b)
    assert np.array_equal(bb.linear_lower(more, -1.0, 1), linear_lower(net, lo[more], hi[more], -1.0, 1))
    empty = bb.interval(np.zeros(0, dtype=np.int64))
    assert empty[0].shape == (0, 2) and empty[1].shape == (0, 2)


def test_ibp_runs_once_per_row(monkeypatch):
    rng = np.random.default_rng(4)
    net = _net(rng)
    c, hw = rng.normal(size=(600, 5)), rng.uniform(0, 0.4, (600, 5))
    seen = []
    real = X._inputs
    monkeypatch.setattr(X, "_inputs", lambda net, a, b: seen.append(len(a)) or real(net, a, b))
    bb = BoxBounds(net, c - hw, c + hw)
    bb.interval(np.arange(400))
    bb.linear_range(np.arange(100, 300))  # all have their IBP: no pass
    calls = len(seen)
    bb.linear_lower(np.arange(350, 500))  # 100 new rows: one more pass (of one fixed block)
    assert calls == 1 and len(seen) == 2


def test_the_levels_follow_the_bounds_setting():
    class Ref:
        def __init__(self, linear, closed):
            self.linear, self.closed_loop = linear, closed

    assert L.levels_of(Ref(False, False)) == (L.INTERVAL,)
    assert L.levels_of(Ref(True, False)) == (L.INTERVAL, L.LINEAR)
    assert L.levels_of(Ref(True, True)) == (L.INTERVAL, L.LINEAR, L.CLOSED_LOOP)
    assert [lv.name for lv in L.levels_of(Ref(True, True))] == ["interval", "linear", "closed_loop"]


class Spy(L.Level):
    """A level that bounds nothing usefully: kappa and margins looser than any, z's lower bound -inf; it
    records the rows it is given and what they looked like then."""

    name, gives = "closed_loop", ("kappa", "z", "margins")
    code = 2  # a level that gives kappa needs a report field for its wins: "linear" (it never wins)

    def __init__(self):
        self.rows, self.bad = 0, []

    def _see(self, r, rows):
        self.rows += len(rows)
        if np.any(r.settled[rows]) or np.any(r.passing()[rows]):
            self.bad.append(rows)

    def kappa(self, r, rows):
        self._see(r, rows)
        return np.full(len(rows), np.inf)

    def z_lower(self, r, z, rows):
        return np.full(len(rows), -np.inf)

    def margins(self, r, rows):
        self._see(r, rows)
        from certifier.bounds.successors import Audit

        nan = np.full(len(rows), -np.inf)
        return nan, nan, nan, Audit.none(len(rows), r.cx.shape[1])


def test_a_level_that_never_tightens_changes_nothing_and_sees_only_open_rows(tmp_path, monkeypatch):
    """A spy level inserted between the interval and the linear level, and after the closed loop: the
    report is the same, and it was only given rows that still fail and are not genuine counterexamples."""
    paths = build_linear(tmp_path, grid=GRID)
    base = run(load(*paths), Options(workers=1)).checks[-1]
    spies = [Spy(), Spy()]
    real = L.levels_of
    monkeypatch.setattr(L, "levels_of", lambda ref: (real(ref)[0], spies[0], *real(ref)[1:], spies[1]))
    spied = run(load(*paths), Options(workers=1)).checks[-1]
    assert spied.counts == base.counts and spied.margins == base.margins and spied.worst == base.worst
    assert spies[0].rows > 0 and spies[1].rows > 0  # the spies were reached
    assert not spies[0].bad and not spies[1].bad


def test_a_level_that_lies_is_believed_where_it_is_asked(tmp_path, monkeypatch):
    """The levels decide: a planted closed-loop level that calls every open row passing turns a FAIL into
    a PASS (so the tests above would see a level that is skipped or misordered)."""
    paths = build_linear(tmp_path, grid=dict(state_step=0.06, input_step=0.06))  # fails (c) without splits
    assert not run(load(*paths), Options(workers=1)).passed

    class Liar(Spy):
        def margins(self, r, rows):
            from certifier.bounds.successors import Audit

            one = np.ones(len(rows))
            return one, one, one, Audit.none(len(rows), r.cx.shape[1])

    real = L.levels_of
    monkeypatch.setattr(L, "levels_of", lambda ref: (*real(ref), Liar()))
    assert run(load(*paths), Options(workers=1)).passed


def test_the_closed_loop_runs_first_and_the_cheaper_levels_only_on_what_it_leaves_open(tmp_path, monkeypatch):
    """The margins levels are asked before kappa and z (issue 19 item 2, "the order that decides"): no
    row the closed loop passed reaches the interval or linear level, and the closed loop is asked about
    rows those levels never saw (with the old order every row it was asked about had been through them)."""
    paths = build_linear(tmp_path, grid=GRID)
    seen = {"closed": [], "cheap": []}
    ids = lambda r, rows: [tuple(v) for v in np.c_[r.cx[rows], r.hx[rows]].round(12)]  # noqa: E731
    real_margins, real_kappa = L.ClosedLoop.margins, L.Interval.kappa

    def margins(self, r, rows):
        got = real_margins(self, r, rows)
        cb, cc, cd, _ = got
        passed = (cb >= 0) & (cc >= 0) & (cd > 0)
        seen["closed"] += ids(r, rows[passed])
        return got

    def kappa(self, r, rows):
        seen["cheap"] += ids(r, rows)
        return real_kappa(self, r, rows)

    monkeypatch.setattr(L.ClosedLoop, "margins", margins)
    monkeypatch.setattr(L.Interval, "kappa", kappa)
    report = run(load(*paths), Options(workers=1)).checks[-1]
    assert report.passed
    assert seen["closed"] and seen["cheap"]  # both were asked
    assert not set(seen["closed"]) & set(seen["cheap"])
