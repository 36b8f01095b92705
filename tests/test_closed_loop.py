"""Affine arithmetic and closed-loop successor bounds (certifier.bounds.affine, certifier.bounds.successors).

Every bound is checked against dense samples of the exact quantity it encloses: forms of random
expressions, the linear bounds of K, z's relaxation over a form, and the closed-loop successors of
random leaves of the demo and pendulum pairs (with the deployed K's rounding). A planted pendulum
certificate that is false fails with the closed loop on."""

from __future__ import annotations

import numpy as np
import pytest

import cases
from certifier.bounds import affine
from certifier.bounds import successors as S
from certifier.bounds.affine import Form, Unsupported
from certifier.bounds.relaxation import linear_bounds_form, linear_lower_form
from formats.network import Clamp, Network, mlp


def _sample(c, hw, rng, count):
    """Points of the boxes c +- hw (rows), as (count, N, D), corners included."""
    eps = rng.uniform(-1, 1, size=(count, *c.shape))
    eps[:4] = np.sign(eps[:4])
    return c + hw * eps, eps


def _holds(form: Form, values: np.ndarray) -> bool:
    return bool(np.all(values >= form.lower()) and np.all(values <= form.upper()))


EXPRESSIONS = {
    "poly": lambda v, xp: v[:, 0] * v[:, 1] - 3.0 * v[:, 1] ** 2 + v[:, 0] / 7.0,
    "sin": lambda v, xp: xp.sin(2.0 * v[:, 0] + v[:, 1]) * v[:, 1] + xp.cos(v[:, 0]),
    "sqrt": lambda v, xp: xp.sqrt(v[:, 0] * v[:, 0] + 1.0) - 0.5 * v[:, 1],
    "clip_abs": lambda v, xp: xp.clip(v[:, 0] - v[:, 1], -0.3, 0.2) + xp.abs(v[:, 1] - 0.1),
    "stack": lambda v, xp: xp.stack([v[:, 0] + v[:, 1], xp.sin(v[:, 1])], axis=-1)[:, 1:2][:, 0],
    "cancel": lambda v, xp: (v[:, 0] + v[:, 1]) - v[:, 1] - v[:, 0],
    "matmul": lambda v, xp: (v @ np.array([[1.0, -2.0], [0.5, 3.0]]))[:, 1],
}


@pytest.mark.parametrize("name", list(EXPRESSIONS))
def test_forms_enclose_their_expression_on_dense_samples(name):
    """The form of an expression over a batch of boxes holds the expression at every sampled point
    (boxes from 1e-6 to 1 wide, centres up to 3)."""
    fn = EXPRESSIONS[name]
    rng = np.random.default_rng(11)
    c = rng.uniform(-3, 3, size=(40, 2))
    hw = rng.uniform(0, 1, size=(40, 2)) * 10.0 ** rng.integers(-6, 1, size=(40, 1))
    f = fn(Form.box(c, hw), affine.xp)
    pts, _ = _sample(c, hw, rng, 400)
    values = np.stack([fn(p, np) for p in pts])
    assert _holds(f, values)
    if name == "cancel":  # correlations kept: x - x is (almost) 0, not an interval twice as wide
        assert np.all(f.radius() < 1e-12)


def test_a_form_without_its_remainder_no_longer_encloses():
    """The Taylor remainder and rounding terms are load-bearing: with the remainder dropped, sin's form
    over wide boxes misses sampled values (the enclosure test above would go red)."""
    rng = np.random.default_rng(2)
    c = rng.uniform(-1, 1, size=(30, 1))
    hw = np.full((30, 1), 0.4)
    f = Form.box(c, hw)[:, 0].sin()
    pts, _ = _sample(c, hw, rng, 200)
    values = np.sin(pts[..., 0])
    assert _holds(f, values)
    assert not _holds(Form(f.c, f.g, np.zeros_like(f.e)), values)


@pytest.mark.parametrize("k", [5, 36, 100, 1000, "F"])
def test_a_forms_radius_holds_the_exact_sum_whatever_order_numpy_adds_in(k):
    """One large generator and k - 1 just below half an ulp of it: numpy's pairwise sum rounds down at
    every addition into the large one (15 units of roundoff lost at k = 100), and a Fortran-ordered
    array is summed sequentially (k - 1 units at k = 12, case "F"), so a fixed allowance of 8 units (what
    radius had) was not an upper bound; the exact sum (fractions) must never exceed the bound."""
    from fractions import Fraction

    from certifier.bounds.affine import Form, U

    order, k = ("F", 12) if k == "F" else ("C", k)
    small = U * (1 - 2.0**-20)
    g = np.full((3, 2, k), small, order=order)  # Fortran order: the generator axis is strided
    g[:, :, 0] = 1.0
    f = Form(np.zeros((3, 2)), g, np.full((3, 2), small))
    exact = 1 + k * Fraction(small)  # k - 1 small generators and the remainder
    for bound in (f.radius(), f.upper(), -f.lower(), f._mag()):
        assert all(Fraction(float(v)) >= exact for v in bound.ravel())


def test_unsupported_code_is_refused_not_guessed():
    """What the module does not model raises: numpy's ufuncs on forms, branching on a value, unknown
    xp functions, division by a form, float conversion."""
    f = Form.box(np.zeros((2, 2)), np.full((2, 2), 0.1))
    with pytest.raises(TypeError):
        np.sin(f)
    with pytest.raises(Unsupported):
        bool(f[:, 0])
    with pytest.raises(Unsupported):
        affine.xp.tanh(f)
    with pytest.raises(Unsupported):
        1.0 / f
    with pytest.raises(Unsupported):
        f / f
    with pytest.raises(Unsupported):
        float(f[0, 0])
    for compare in (lambda a: a == 0, lambda a: a != a, lambda a: a < 1, lambda a: 0 >= a):
        with pytest.raises(Unsupported):  # not an identity test the case could branch on
            compare(f[:, 0])


@pytest.mark.parametrize("axis", [0, 1, -1, -2])
def test_stack_and_concatenate_read_axes_as_numpy_does(axis):
    """Negative axes count from the end of the values' shape, never into the generators: on (N, 2)
    forms, concatenate(axis=-1) joins columns as numpy does (it once joined rows)."""
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(3, 2)), rng.normal(size=(3, 2))
    fa, fb = Form.box(a, np.full((3, 2), 0.1)), Form.box(b, np.full((3, 2), 0.1))
    for ours, theirs in ((affine.concatenate, np.concatenate), (affine.stack, np.stack)):
        got, want = ours([fa, fb], axis=axis), theirs([a, b], axis=axis)
        assert got.shape == want.shape and np.array_equal(got.c, want)
        assert got.g.shape == (*want.shape, fa.k) and got.e.shape == want.shape
    for bad in (2, -3):
        with pytest.raises(Unsupported):
            affine.concatenate([fa, fb], axis=bad)
    for bad in (3, -4):
        with pytest.raises(Unsupported):
            affine.stack([fa, fb], axis=bad)


def test_sqrt_of_a_range_reaching_zero_is_not_a_bound():
    f = Form.box(np.array([[0.01]]), np.array([[0.02]]))[:, 0].sqrt()
    assert np.isnan(f.c).all() and np.isinf(f.e).all()


def _net(rng, n_in, n_out, clamp=None):
    sizes = [n_in, *rng.integers(2, 10, size=2).tolist(), n_out]
    net = mlp([(rng.normal(size=(o, i)), rng.normal(size=o)) for i, o in zip(sizes[:-1], sizes[1:])], ("v",))
    if clamp is None:
        return net
    return Network(net.inputs, net.layers + (Clamp(-np.full(n_out, clamp), np.full(n_out, clamp)),))


def test_linear_bounds_of_a_network_hold_on_samples():
    """lam_lo . v + off_lo <= body(v) <= lam_hi . v + off_hi on every sampled v of each box."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        net = _net(rng, 3, 2)
        c = rng.normal(size=(8, 3))
        hw = rng.uniform(0.001, 0.5, size=(8, 3))
        for j in range(2):
            ll, ol, lh, oh = linear_bounds_form(net, c - hw, c + hw, j)
            pts, _ = _sample(c, hw, rng, 300)
            val = np.stack([net.forward(p)[:, j] for p in pts])
            assert np.all(val >= np.sum(ll * pts, axis=2) + ol - 1e-12)
            assert np.all(val <= np.sum(lh * pts, axis=2) + oh + 1e-12)


def test_relaxation_over_a_form_bounds_the_network_on_the_form():
    """z's lower bound over a form (a correlated set, not a box) holds at sampled points of the set."""
    rng = np.random.default_rng(6)
    for _ in range(20):
        net = _net(rng, 3, 1, clamp=None)
        c = rng.normal(size=(8, 2))
        hw = rng.uniform(0.001, 0.3, size=(8, 2))
        fn = lambda v, xp: xp.stack([v[:, 0] + v[:, 1], xp.sin(v[:, 0]), v[:, 0] - v[:, 1]], axis=-1)  # noqa: E731
        form = fn(Form.box(c, hw), affine.xp)
        lo = linear_lower_form(net, form)
        pts, _ = _sample(c, hw, rng, 300)
        vals = np.stack([net.forward(fn(p, np))[:, 0] for p in pts])
        assert np.all(vals >= lo)


def _problem(case: str, **net_kw):
    """A Problem for a case with its hand-written networks (pendulum) or the shipped demo networks."""
    from certifier.bounds.lipschitz import lipschitz_bounds
    from certifier.problem import Problem

    pair = cases.load(case)
    if case == "pendulum":
        from cases.pendulum import reference_networks

        z, k = reference_networks(**net_kw)
    else:
        from pathlib import Path

        from certifier.load import load

        root = Path(__file__).resolve().parents[1] / "examples" / "demo"
        loaded = load(root / "model.onnx", root / "manifest.json")
        z, k = loaded.z, loaded.k
    d = pair.defaults
    return Problem.over(
        pair.target,
        pair.source,
        z,
        k,
        lipschitz_bounds(z).used,
        lipschitz_bounds(k).used,
        d["epsilon"],
        1e-6,
        d["state_step"],
        d["input_step"],
        d["initial_step"],
        d["initial_step"],
        min_state_step=d["state_step"] / 4,
        min_input_step=d["input_step"] / 4,
    )


@pytest.mark.parametrize("case", ["pendulum", "demo"])
def test_closed_loop_successors_hold_every_sampled_successor(case):
    """Over random leaves, the forms of u, y and y_hat hold the deployed K (float64 K moved by up to
    its float32 bound e_K), f and f_hat at every sampled point; z's bound holds below z there."""
    p = _problem(case)
    assert p.refine.closed_loop, p.refine.closed_loop_note
    t, s = p.target, p.source
    n, nh = t.n, s.n
    rng = np.random.default_rng(8)
    lo = np.r_[t.states.low, s.states.low, s.inputs.low]
    hi = np.r_[t.states.high, s.states.high, s.inputs.high]
    c = rng.uniform(lo, hi, size=(64, lo.size))
    hw = rng.uniform(0.0005, 0.03, size=(64, lo.size))
    u, y, yh = S._forms(p, c, hw)
    zlo = linear_lower_form(p.z, affine.concatenate([y, yh], axis=1))
    pts, _ = _sample(c, hw, rng, 300)
    for pt in pts:
        x, xh, uh = pt[:, :n], pt[:, n : n + nh], pt[:, n + nh :]
        k = p.k.forward(np.concatenate([x, xh, uh], axis=1))
        for kk in (k, k + p.k_error * rng.uniform(-1, 1, size=k.shape)):  # any deployed float32 K
            kk = np.clip(kk, t.inputs.low, t.inputs.high)
            assert np.all(kk >= u.lower()) and np.all(kk <= u.upper())
            yy, yyh = t.step(x, kk, np), s.step(xh, uh, np)
            assert np.all(yy >= y.lower()) and np.all(yy <= y.upper())
            assert np.all(yyh >= yh.lower()) and np.all(yyh <= yh.upper())
            finite = np.isfinite(zlo)
            assert np.all(p.z.forward(np.concatenate([yy, yyh], axis=1))[finite, 0] >= zlo[finite])


def test_a_case_whose_code_branches_is_not_bounded():
    """A step that takes another branch for other array modules is caught by the audit (at the centre
    already): its rows get no closed-loop bound and the worst miss names the function, never a bound of
    a different function."""
    import dataclasses

    p = _problem("pendulum")
    honest = p.target.step_fn

    def two_faced(x, u, xp):
        out = honest(x, u, xp)
        return out if xp is np else out * 0.5

    t = dataclasses.replace(p.target, step_fn=two_faced)
    p2 = dataclasses.replace(p, target=t)
    c = np.array([[0.1, 0.2, 0.1, 0.2, 0.0]])
    hw = np.full_like(c, 0.01)
    mb, mc, md, audit = S.margins(p2, c, hw)
    assert audit.miss.all() and np.isnan(md).all() and S.FUNCTIONS[audit.function[0]] == "f"
    mb, mc, md, audit = S.margins(p, c, hw)
    assert not audit.miss.any() and np.isfinite(md).all()
    # The same for an output map that answers differently on forms.
    out = p.target.output_fn
    t2 = dataclasses.replace(p.target, output_fn=lambda v, xp: out(v, xp) if xp is np else out(v, xp) + 0.01)
    mb, mc, md, audit = S.margins(dataclasses.replace(p, target=t2), c, hw)
    assert audit.miss.all() and np.isnan(mc).all() and S.FUNCTIONS[audit.function[0]] == "h - h_hat"


def _build_pendulum(tmp_path, **kw):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from build_pendulum import build

    return build(tmp_path, **kw)


def test_pendulum_certifies_with_closed_loop_successors(tmp_path):
    """The sim-to-real pendulum on a small source box ([-0.03, 0.03]^2, the case's grid) passes, and the
    closed loop decided (d) and (c) on leaves no other bound could (the full box: examples/pendulum)."""
    from certifier.load import load
    from certifier.run.engine import Options, run

    out = run(load(*_build_pendulum(tmp_path, half_box=0.03)), Options(workers=1))
    assert [c.passed for c in out.checks] == [True] * 4, [c.reasons for c in out.checks]
    wins = out.checks[-1].details["refinement"]["wins"]
    assert wins["d"]["closed_loop"] > 0 and wins["c"]["closed_loop"] > 0
    assert out.checks[-1].details["refinement"]["closed_loop_mismatch"] == 0


def test_closed_loop_decides_pendulum_leaves_the_other_bounds_cannot():
    """On the same pendulum leaves, the linear level leaves most of them failing (c) or (d), the
    closed-loop level passes most of them: the cancellation kept is what certifies the pair."""
    import dataclasses

    from certifier.cover.refine import _check_leaves
    from certifier.results import StepResult, TreeStats

    base = _problem("pendulum")
    passed = {}
    for bounds in ("linear", "closed-loop"):
        ref = dataclasses.replace(base.refine, bounds=bounds)
        p = dataclasses.replace(base, refine=ref)
        # Leaves at level 2 in every state dimension, near the diagonal th = th_h, om = om_h.
        rng = np.random.default_rng(0)
        idx = np.concatenate([p.tcover.cells(a, b)[0] for a, b in p.tcover.blocks(100000)])
        idx = idx[np.linspace(0, len(idx) - 1, 2000).astype(int)]
        li = np.concatenate([idx * 4, rng.integers(0, 20, (len(idx), 1))], 1)
        off = rng.integers(0, 4, size=(len(idx), 2))
        li[:, :4] += np.concatenate([off, off], axis=1)  # the same quarter of th and th_h, of om and om_h
        lvl = np.zeros_like(li)
        lvl[:, :4] = 2
        st = StepResult(tree=TreeStats())
        probe = np.full(len(li), np.inf)
        _check_leaves(p, ref, lvl, li, np.zeros(len(li), bool), st, 0, probe)
        checked = np.isfinite(probe)
        passed[bounds] = int(((probe > 0) & checked).sum()), int(checked.sum())
    lin, cl = passed["linear"], passed["closed-loop"]
    assert lin[1] > 50 and abs(cl[1] - lin[1]) <= lin[1] // 10  # a few more are exempt by the closed loop
    assert cl[0] > 2 * lin[0] + 20, passed


def test_a_false_pendulum_certificate_fails_with_a_counterexample(tmp_path):
    """An interface whose gains are 20% short does not cancel the mismatch: FAIL, with violated (d)
    rows (genuine counterexamples at leaf centres), whatever the closed loop bounds."""
    from certifier.load import load
    from certifier.run.engine import Options, run

    out = run(load(*_build_pendulum(tmp_path, half_box=0.03, levels=2, k_scale=0.8)), Options(workers=1))
    c3 = out.checks[-1]
    assert not c3.passed
    assert c3.counts["d_relation_violated"] > 0 and c3.worst["d_relation"]["violated"]


@pytest.mark.parametrize("args", [["--chunk-size", "1500", "--workers", "2"]])
def test_closed_loop_report_is_the_same_for_every_chunk_size_and_worker_count(tmp_path, args):
    """The closed-loop bounds are computed in fixed blocks of rows: C3's report (counts, margins, worst
    leaves, the tree and which bound decided) does not depend on the chunk size or the worker count."""
    import json

    from click.testing import CliRunner

    from certifier.cli import main

    paths = _build_pendulum(tmp_path, half_box=0.015)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    r1 = CliRunner().invoke(main, [*map(str, paths), "--workers", "1", "--json", str(a)])
    r2 = CliRunner().invoke(main, [*map(str, paths), *args, "--json", str(b)])
    assert r1.exit_code == r2.exit_code == 0, r1.output + r2.output
    c3 = [next(c for c in json.loads(p.read_text())["checks"] if c["name"] == "C3") for p in (a, b)]
    assert c3[0] == c3[1]
    assert c3[0]["details"]["refinement"]["wins"]["d"]["closed_loop"] > 0


def test_closed_loop_exemption_only_when_every_source_successor_leaves():
    """A leaf is exempt by the closed loop only if every sampled source successor misses X_hat; and the
    pendulum's edge leaves do get exempt this way (the test is not vacuous)."""
    p = _problem("pendulum")
    s = p.source
    n, nh = p.target.n, s.n
    rng = np.random.default_rng(12)
    lo = np.r_[p.target.states.low, s.states.low, s.inputs.low]
    hi = np.r_[p.target.states.high, s.states.high, s.inputs.high]
    c = rng.uniform(lo, hi, size=(4000, lo.size))
    c[:, n : n + nh] = rng.uniform(0.35, 0.5, size=(4000, nh)) * rng.choice([-1, 1], size=(4000, 1))
    hw = rng.uniform(0.001, 0.03, size=(4000, lo.size))
    ex, audit = S.source_exempt(p, c, hw)
    assert not audit.miss.any() and ex.sum() > 100
    pts, _ = _sample(c[ex], hw[ex], rng, 200)
    for pt in pts:
        succ = s.step(pt[:, n : n + nh], pt[:, n + nh :], np)
        outside = np.any((succ < s.states.low) | (succ > s.states.high), axis=1)
        assert outside.all()


def test_closed_loop_margins_hold_at_every_sampled_successor():
    """Where the closed-loop (b), (c) or (d) margin passes, every sampled successor of the leaf (with
    any deployed K) is in X, epsilon-close, and related; leaves near the diagonal, so many pass."""
    p = _problem("pendulum")
    t, s = p.target, p.source
    rng = np.random.default_rng(13)
    N = 600
    xh = rng.uniform(-0.4, 0.4, size=(N, 2))
    x = xh + rng.uniform(-1, 1, size=(N, 2)) * [0.03, 0.2]
    c = np.concatenate([x, xh, rng.uniform(-1, 1, size=(N, 1))], axis=1)
    hw = rng.uniform(0.0005, 0.01, size=c.shape)
    mb, mc, md, audit = S.margins(p, c, hw)
    assert not audit.miss.any() and (mb >= 0).sum() > 100 and (mc >= 0).sum() > 100 and (md > 0).sum() > 100
    pts, _ = _sample(c, hw, rng, 100)
    for pt in pts:
        kk = np.clip(p.k.forward(pt) + p.k_error * rng.uniform(-1, 1, size=(N, 1)), -3, 3)
        yy, yyh = t.step(pt[:, :2], kk, np), s.step(pt[:, 2:4], pt[:, 4:], np)
        room = np.min(np.minimum(yy - t.states.low, t.states.high - yy), axis=1)
        assert np.all(room[mb >= 0] >= p.delta)
        err = np.abs(yy[:, 0] - yyh[:, 0])
        assert np.all(err[mc >= 0] <= p.eps - p.delta)
        zz = p.z.forward(np.concatenate([yy, yyh], axis=1))[:, 0]
        assert np.all(zz[md > 0] > p.delta)


def test_a_clip_with_inverted_bounds_is_refused():
    """numpy's clip with low > high returns high everywhere; a hull of [low, high] would be an inverted
    range with a negative remainder that excludes the true value: refused, the leaf keeps its other bounds."""
    f = Form.box(np.array([[1.5]]), np.array([[1.5]]))[:, 0]
    with pytest.raises(Unsupported):
        affine.xp.clip(f, 2.0, 1.0)
    g = affine.xp.clip(f, 1.0, 2.0)
    assert np.all(g.lower() <= 1.0) and np.all(g.upper() >= 2.0) and np.all(g.e >= 0)
