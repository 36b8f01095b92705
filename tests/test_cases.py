"""The case library: the paper's equations, numpy vs torch, the constants and their audit."""

from __future__ import annotations

import numpy as np
import pytest

import cases
from cases.audit import audit_pair

torch = pytest.importorskip("torch")


@pytest.mark.parametrize("name", sorted(cases.BUILTIN))
def test_numpy_and_torch_agree(name):
    pair = cases.load(name)
    rng = np.random.default_rng(1)
    for sys_ in (pair.target, pair.source):
        x = sys_.states.sample(rng, 64)
        u = sys_.inputs.sample(rng, 64)
        a = sys_.step(x, u, np)
        b = sys_.step(torch.tensor(x), torch.tensor(u), torch).numpy()
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sys_.output(x, np), sys_.output(torch.tensor(x), torch).numpy())
        assert a.shape == (64, sys_.n) and sys_.output(x, np).shape == (64, sys_.l)
    xs = pair.source.states.sample(rng, 16)
    np.testing.assert_allclose(pair.source_controller(xs, np), pair.source_controller(torch.tensor(xs), torch).numpy())


def test_vehicle_reproduces_the_appendix():
    pair = cases.load("vehicle")
    t, s = pair.target, pair.source
    assert t.states == cases.Box([-2, 0, -1, -1, -1], [3, 8, 1, 1, 1])
    assert t.initial == cases.Box([-2, 0, -1, -1, -1], [-1, 2, 1, 1, 1])
    assert t.inputs == cases.Box([-1, -1], [1, 1])
    assert s.states == cases.Box([-2, 0, -1], [3, 8, 1]) and s.initial == cases.Box([-2, 0, -1], [-1, 2, 1])
    assert s.inputs == cases.Box([-0.5], [0.5])
    x = np.array([[0.3, 1.2, 0.4, 0.7, -0.2]])
    u = np.array([[0.5, -0.25]])
    x1, x2, de, v, psi = x[0]
    want = [x1 + 0.1 * v * np.sin(psi), x2 + 0.1 * v * np.cos(psi), de + 0.05, v - 0.025, psi + 0.1 * v * np.tan(de)]
    np.testing.assert_allclose(t.step(x, u, np)[0], want)
    xh = np.array([[0.3, 1.2, 0.4]])
    np.testing.assert_allclose(
        s.step(xh, np.array([[0.2]]), np)[0], [0.3 + 0.1 * np.sin(0.4), 1.2 + 0.1 * np.cos(0.4), 0.42]
    )
    np.testing.assert_allclose(t.output(x, np), [[0.3, 1.2]])


def test_double_pendulum_reproduces_the_appendix():
    pair = cases.load("double-pendulum")
    t, s = pair.target, pair.source
    assert t.states == cases.Box([-0.5] * 4, [0.5] * 4) and t.initial == t.states
    assert s.states == cases.Box([-0.5] * 2, [0.5] * 2) and s.inputs == cases.Box([-1], [1])
    th1, w1, th2, w2 = 0.1, -0.2, 0.3, 0.4
    u1, u2 = 0.5, -0.7
    tau, g = 0.01, 9.8
    sd = np.sin(th1 - th2)
    want = [
        th1 + tau * w1,
        w1 + tau * (g * np.sin(th1) - sd * w1**2) + tau * 30 * u1,
        th2 + tau * w2,
        w2 + tau * (g * np.sin(th2) + sd * w2**2) + tau * 39 * u2,
    ]
    np.testing.assert_allclose(t.step(np.array([[th1, w1, th2, w2]]), np.array([[u1, u2]]), np)[0], want)
    np.testing.assert_allclose(
        s.step(np.array([[0.1, -0.2]]), np.array([[0.3]]), np)[0],
        [0.1 - 0.002, -0.2 + tau * g * np.sin(0.1) + tau * 9.1 * 0.3],
    )


@pytest.mark.parametrize("name", ["vehicle", "double-pendulum"])
def test_audit_refutes_the_published_target_lx_and_accepts_the_sound_set(name):
    paper = audit_pair(cases.load(name, "paper"))
    refuted = [(a.system, a.name) for a in paper if a.refuted]
    assert refuted == [(cases.load(name).target.name, "L_x")]
    assert not any(a.refuted for a in audit_pair(cases.load(name)))


def test_audit_refutes_a_constant_set_too_low():
    import dataclasses

    pair = cases.load("demo")
    low = dataclasses.replace(pair.target, lipschitz=cases.Lipschitz(0.9, 0.5, 1.0))
    res = audit_pair(dataclasses.replace(pair, target=low))
    assert [(a.name, a.refuted) for a in res[:3]] == [("L_x", True), ("L_u", False), ("L_h", False)]


def test_double_pendulum_sound_lx_on_a_dense_grid():
    """The largest absolute Jacobian row sum on the box stays below the declared 1.1032."""
    g, tau = 9.8, 0.01
    th1, w1, th2 = np.meshgrid(np.linspace(-0.5, 0.5, 81), np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 81))
    d = th1 - th2
    row = (
        tau * np.abs(g * np.cos(th1) - np.cos(d) * w1**2)
        + tau * np.abs(np.cos(d)) * w1**2
        + np.abs(1 - 2 * tau * np.sin(d) * w1)
    )
    assert 1.1031 < row.max() <= 1.1032
    assert cases.load("double-pendulum").target.lipschitz.x == 1.1032


def test_vehicle_sound_lx_is_the_heading_row():
    assert 1.0 + 0.1 * (np.tan(1.0) + 1 / np.cos(1.0) ** 2) <= cases.load("vehicle").target.lipschitz.x < 1.4984


def test_load_by_module_and_by_file(tmp_path):
    assert cases.load("cases.linear:make").name == "linear"
    f = tmp_path / "mycase.py"
    f.write_text("import cases\n\ndef make():\n    return cases.load('linear')\n")
    assert cases.load(f"{f}:make").name == "linear"
    with pytest.raises(cases.CaseError, match="unknown case 'nope'"):
        cases.load("nope")
    with pytest.raises(cases.CaseError, match="no attribute"):
        cases.load("cases.linear:nothing")
    with pytest.raises(cases.CaseError, match="unknown constant set"):
        cases.load("demo", "paper")


def test_demo_reference_interface_certifies_on_the_default_grid():
    """A valid relation exists for the demo (R = T with the cancellation interface), with margin:
    C3 holds on the default grid even with L_K three times the interface's true constant."""
    from cases import demo
    from certifier.bounds.rounding import NetworkRounding, Rounding
    from certifier.checks import c3_result, merge_blocks, step_block
    from certifier.cover.grids import AxisGrid, TCover, witnesses
    from certifier.problem import Problem

    pair = cases.load("demo")
    t, s = pair.target, pair.source
    d = pair.defaults

    class Fn:
        def __init__(self, f):
            self.forward = f

    k = Fn(lambda v: demo.interface(v[:, :2], v[:, 2:3], v[:, 3:4], np))
    z = Fn(lambda v: np.ones((len(v), 1)))
    # Infinity-norm Lipschitz constant of the interface on the boxes: sum of its largest partials.
    lk = (
        demo.A1 / (2 * np.sqrt(0.25))
        + demo.K12
        + 1 / demo.TAU
        + demo.K12
        + demo.A_HAT / (2 * np.sqrt(0.4))
        + 1 / demo.TAU
        + 1
    ) / demo.B
    ug = AxisGrid.over(s.inputs, d["input_step"])
    s0 = AxisGrid.over(s.initial, d["initial_step"])
    p = Problem(
        t,
        s,
        z,
        k,
        0.0,
        3 * lk,
        d["epsilon"],
        1e-6,
        TCover(t, s, d["state_step"], d["epsilon"]),
        ug,
        ug.all_centres(),
        ug.radius,
        s0,
        s0.radius,
        witnesses(t.initial, d["initial_step"], None),
        # the interface here is a float64 reference function, not a network: no deployment rounding
        Rounding(
            NetworkRounding("z", t.states, np.zeros(1), np.zeros(1), 0.0),
            NetworkRounding("K", t.states, np.zeros(1), np.zeros(1), 0.0),
        ),
    )
    res = c3_result(merge_blocks([step_block(p, a, b, 16384) for a, b in p.tcover.blocks(16384)]))
    assert res.passed, res.reasons
    assert res.counts["pairs"] > 1_000_000


def test_audit_never_refutes_a_tight_constant_by_rounding():
    """The demo source's L_x = 0.975 is attained exactly at hh = 1. Pairs a hair apart there give
    float quotients above 0.975; the audit's rounding allowance keeps them from 'refuting' it."""
    from cases.audit import _ratios, audit_constant

    src = cases.load("demo").source
    a = np.array([[1.0]])
    b = np.array([[0.9999999998562592]])  # the pair an earlier audit "refuted" the constant with
    u = np.array([[0.8697624635470735]])
    naive = np.max(np.abs(src.step(a, u, np) - src.step(b, u, np))) / np.max(np.abs(a - b))
    assert naive > 0.975 * (1 + 1e-7)  # what plain float arithmetic says
    assert _ratios("L_x", src, a, b, u, u)[0] <= 0.975
    res = audit_constant(src, "L_x", samples=20000, rounds=120)
    assert not res.refuted and res.observed == pytest.approx(0.975, rel=1e-6)
