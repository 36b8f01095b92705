"""Results that must not depend on the CPU: the constant audit under last-bit noise, and the golden
report's comparison (what it compares exactly, what by meaning)."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

import cases
from cases.audit import audit_constant
from tests.test_golden_report import GOLDEN, audited_systems, compare


def _ulp_noise(values: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Each row moved by -2..2 ulps, a fixed function of its input's bits: what another CPU's SIMD
    kernels may give for the same call."""
    bits = np.ascontiguousarray(inputs).view(np.uint64).sum(axis=-1, dtype=np.uint64)
    k = ((bits * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(61)).astype(np.int64) % 5 - 2
    out = np.array(values, dtype=np.float64)
    for _ in range(2):
        up, down = np.nextafter(out, np.inf), np.nextafter(out, -np.inf)
        out = np.where(k[:, None] > 0, up, np.where(k[:, None] < 0, down, out))
        k = k - np.sign(k)
    return out


def _other_cpu(sys):
    """The same system as another CPU computes it (its f and h off by a few ulps)."""
    step, output = sys.step_fn, sys.output_fn

    def noisy_step(x, u, xp):
        return _ulp_noise(step(x, u, xp), np.concatenate([x, u], axis=1))

    def noisy_output(x, xp):
        return _ulp_noise(output(x, xp), x)

    return dataclasses.replace(sys, step_fn=noisy_step, output_fn=noisy_output)


@pytest.mark.parametrize(
    "name, side, kind, seed",
    [
        ("linear", "target", "L_x", 0),  # the golden report's audit: a linear f, ratios equal up to rounding
        ("linear", "source", "L_u", 0),
        ("linear", "target", "L_h", 0),  # a projection
        ("linear", "source", "L_x", 1),  # several climbs end on ratios equal up to rounding
        ("demo", "target", "L_h", 0),
        ("vehicle", "target", "L_x", 0),  # sin and cos
        ("double-pendulum", "target", "L_u", 0),
    ],
)
def test_the_audit_reports_the_same_pair_when_rounding_differs(name, side, kind, seed):
    """The audit's search decides by rounding intervals: a few ulps of difference in f and h (another
    CPU) change neither the pair it reports nor, beyond rounding, the ratio."""
    sys = getattr(cases.load(name), side)
    here = audit_constant(sys, kind, samples=2000, rounds=40, seed=seed)
    there = audit_constant(_other_cpu(sys), kind, samples=2000, rounds=40, seed=seed)
    assert (here.point_a, here.point_b) == (there.point_a, there.point_b)
    assert there.observed == pytest.approx(here.observed, rel=1e-9)


def _stored() -> dict:
    return json.loads(GOLDEN.read_text())


@pytest.fixture(scope="module")
def systems():
    return audited_systems()


def _audit(report: dict, constant: str, system: str = "linear-2d") -> dict:
    return next(
        a for a in report["checks"][1]["details"]["audit"] if a["constant"] == constant and a["system"] == system
    )


def _shift(audit: dict, by: float) -> None:
    """Both points moved by ``by`` in the first state coordinate."""
    for p in (audit["point_a"], audit["point_b"]):
        p["x"][0] += by


def _valid(audit: dict, by: float) -> None:
    """Point a moved by ``by`` in the second state coordinate, the ratio recomputed there."""
    from cases.audit import witness_ratio

    audit["point_a"]["x"][1] += by
    audit["observed"] = witness_ratio(audited_systems()["linear-2d"], "L_x", audit["point_a"], audit["point_b"])


def test_the_stored_report_matches_itself(systems):
    assert compare(_stored(), _stored(), "", systems) == []


@pytest.mark.parametrize(
    "change",
    [
        lambda r: r.update(verdict="FAIL"),
        lambda r: r["checks"][3]["counts"].update(pairs=r["checks"][3]["counts"]["pairs"] + 1),
        lambda r: r["checks"][3].update(status="fail"),
        lambda r: r["checks"][0]["margins"].update(
            output_slack=np.nextafter(r["checks"][0]["margins"]["output_slack"], 1)
        ),
        lambda r: r["settings"]["boxes"]["target"]["states"]["low"].__setitem__(0, -1.2000000000000002),
        lambda r: r["checks"][3]["margins"].update(d_relation=r["checks"][3]["margins"]["d_relation"] * (1 + 1e-9)),
        lambda r: r["bounds"]["L_K"].update(used=r["bounds"]["L_K"]["used"] * (1 + 1e-9)),
        lambda r: r["checks"][3]["worst"]["c_output"]["tightest"][0]["x"].__setitem__(0, -0.85),
        lambda r: _audit(r, "L_x").update(refuted=True),
        lambda r: _audit(r, "L_x").update(observed=_audit(r, "L_x")["observed"] * 0.99),
        lambda r: _audit(r, "L_x").update(observed=_audit(r, "L_x")["observed"] * (1 - 1e-6)),  # not the points' ratio
        lambda r: _shift(_audit(r, "L_x"), -0.5),  # the same ratio (f is linear), outside X
        lambda r: _valid(_audit(r, "L_x"), -0.01),  # a valid witness, 1 % below the stored ratio
        lambda r: _audit(r, "L_u")["point_b"]["x"].__setitem__(1, 0.0),  # an L_u pair differs in x
        lambda r: _audit(r, "L_h")["point_b"].update(u=[0.0]),  # an L_h pair differs in u
    ],
    ids=[
        "verdict",
        "count",
        "status",
        "exact margin by one ulp",
        "box by one ulp",
        "kernel margin by 1e-9",
        "kernel bound by 1e-9",
        "tightest cell",
        "audit finding",
        "audit ratio off by 1 %",
        "audit ratio not the witness's",
        "witness outside the box",
        "audit ratio far from the stored one",
        "L_u witness moves x",
        "L_h witness moves u",
    ],
)
def test_the_comparison_sees_every_change_of_meaning(systems, change):
    got = _stored()
    change(got)
    assert compare(_stored(), json.loads(json.dumps(got)), "", systems)


def test_the_comparison_allows_what_another_cpu_changes(systems):
    """Kernel floats moved by a few ulps, tied tightest rows swapped, the audit landing elsewhere on
    its plateau with a valid witness: the same report."""
    from cases.audit import witness_ratio

    got = _stored()
    c3 = got["checks"][3]
    c3["margins"]["d_relation"] = float(np.nextafter(c3["margins"]["d_relation"], 1))
    got["bounds"]["L_K"]["c_spectral_sqrt_n"] *= 1 + 4e-16
    rows = c3["worst"]["b_domain"]["tightest"]
    assert rows[0]["margin"] == rows[1]["margin"]
    rows[0], rows[1] = rows[1], rows[0]
    lx = _audit(got, "L_x")
    lx["point_a"], lx["point_b"] = copy.deepcopy(lx["point_b"]), copy.deepcopy(lx["point_a"])  # the same pair, swapped
    lx["point_a"]["x"][1] -= 1e-4  # another pair, its ratio 2e-4 further from 1.4
    lx["observed"] = witness_ratio(systems["linear-2d"], "L_x", lx["point_a"], lx["point_b"])
    assert lx["observed"] != _audit(_stored(), "L_x")["observed"]
    assert compare(_stored(), json.loads(json.dumps(got)), "", systems) == []


def test_a_tie_broken_by_position_never_gives_up_a_refutation():
    """The pendulum's source L_x = 1.098 is attained; declared 2e-9 lower it is false. The best pair
    refutes it while an earlier pair of equal ratio up to rounding does not: the best one is reported."""
    src = cases.load("double-pendulum").source
    low = dataclasses.replace(src, lipschitz=dataclasses.replace(src.lipschitz, x=src.lipschitz.x * (1 - 2e-9)))
    res = audit_constant(low, "L_x", samples=2000, rounds=40)
    assert res.refuted and res.observed > low.lipschitz.x
