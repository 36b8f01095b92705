"""Sampling audit of declared Lipschitz constants (check C1 of the spec, and ``nsr-audit``).

Sampling can never prove a constant right, only wrong: an observed ratio
``||f(x,u) - f(x',u')|| / ||x - x'||`` above the declared constant is a proof that the constant is
false, and the two points are the witness. The audit looks where such ratios are largest: local pairs
along sign-vector directions (where the infinity-norm Jacobian norm is attained), random far pairs,
then a hill-climbing search from the worst pairs found. Everything is seeded and the search decides by
rounding intervals, not last bits, so the audit of the same system gives the same pairs every time and,
up to rounding of the ratios, on every CPU (numpy's SIMD kernels for sin, exp, ... differ between CPUs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cases.system import Box, System

# On top of the rounding allowance below, an observed ratio must exceed the declared constant by this
# relative amount to count as a refutation.
REFUTE_RTOL = 1e-9


def _refutes(observed: float, declared: float) -> bool:
    """An observed ratio (or a non-finite value) that proves the declared constant false."""
    return not np.isfinite(observed) or observed > declared * (1.0 + REFUTE_RTOL) + 1e-12


@dataclass(frozen=True)
class ConstantAudit:
    """What the audit saw for one declared constant."""

    system: str
    name: str  # "L_x", "L_u" or "L_h"
    declared: float
    observed: float  # a lower bound on the true ratio at the two points (rounding accounted for)
    point_a: dict
    point_b: dict

    @property
    def nonfinite(self) -> bool:
        """The function gave NaN or an infinity at a sampled point: no finite constant can hold."""
        return not np.isfinite(self.observed)

    @property
    def refuted(self) -> bool:
        return _refutes(self.observed, self.declared)

    def finding(self) -> str:
        """One line saying what refutes the constant."""
        if self.nonfinite:
            what = "h" if self.name == "L_h" else "f"
            return (
                f"declared {self.name} = {self.declared!r} cannot hold: {what} is not finite (NaN or infinite) at "
                f"{self.point_a} or {self.point_b}"
            )
        return (
            f"declared {self.name} = {self.declared!r} is wrong: the ratio at {self.point_a} and {self.point_b} "
            f"is {self.observed:.6g}"
        )

    def to_json(self) -> dict:
        return {
            "system": self.system,
            "constant": self.name,
            "declared": self.declared,
            "observed": self.observed if np.isfinite(self.observed) else None,
            "refuted": self.refuted,
            "nonfinite": self.nonfinite,
            "point_a": self.point_a,
            "point_b": self.point_b,
        }


def _norm(v: np.ndarray) -> np.ndarray:
    return np.max(np.abs(v), axis=-1)


# Rounding of one evaluation of f or h is taken to be at most this many ulps of its magnitude. A
# difference quotient is only as good as its numerator, so the audit uses a lower bound on the true
# ratio: (||fa - fb|| - 2 ULPS eps max(||fa||, ||fb||)) / ||a - b||. Without it, two points a few
# 1e-10 apart produce ratios above the true constant by float noise alone, and a correct constant
# would be "refuted".
ULPS = 64


def _ratios(kind: str, sys: System, a: np.ndarray, b: np.ndarray, u: np.ndarray, ub: np.ndarray):
    """Lower bounds on the difference quotients for a batch of pairs (a, u) vs (b, ub)."""
    return _ratios_and_allowance(kind, sys, a, b, u, ub)[0]


def _ratios_and_allowance(kind: str, sys: System, a: np.ndarray, b: np.ndarray, u: np.ndarray, ub: np.ndarray):
    """The lower bounds ``r`` of ``_ratios`` and, per pair, the rounding allowance ``s`` subtracted from
    each (as a ratio): the true quotient lies in [r, r + 2 s]. Two CPUs (numpy's SIMD kernels for sin,
    exp, ... differ by a few ulps, far less than ULPS) compute quotients well inside these intervals."""
    if kind == "L_x":
        fa, fb = sys.step(a, u, np), sys.step(b, u, np)
        den = _norm(a - b)
    elif kind == "L_u":
        fa, fb = sys.step(a, u, np), sys.step(a, ub, np)
        den = _norm(u - ub)
    else:
        fa, fb = sys.output(a, np), sys.output(b, np)
        den = _norm(a - b)
    eps = np.finfo(np.float64).eps
    with np.errstate(all="ignore"):
        allowance = 2 * ULPS * eps * np.maximum(_norm(fa), _norm(fb))
        num = _norm(fa - fb) - allowance
        den = den * (1 + 4 * eps)
        r = np.where(den > 0, np.maximum(num, 0.0) / den, 0.0)
        slack = np.where(den > 0, allowance / den, 0.0)
    # A non-finite value of f or h is a finding (no finite constant holds there), never a ratio of 0.
    finite = np.all(np.isfinite(fa), axis=-1) & np.all(np.isfinite(fb), axis=-1)
    return np.where(finite, r, np.inf), np.where(finite & np.isfinite(slack), slack, 0.0)


def _corner_biased(box: Box, rng, count: int) -> np.ndarray:
    """Uniform points, half of them with each coordinate snapped to a face with probability 1/2."""
    pts = box.sample(rng, count)
    snap = (rng.random(pts.shape) < 0.5) & (np.arange(count) % 2 == 0)[:, None]
    face = np.where(rng.random(pts.shape) < 0.5, box.low, box.high)
    return np.where(snap, face, pts)


def _pairs(box: Box, rng, count: int, step: np.ndarray):
    """Base points and partners: a sign-vector step of relative size ``step`` (clipped into box)."""
    a = _corner_biased(box, rng, count)
    signs = rng.choice([-1.0, 1.0], size=a.shape)
    scale = step[:, None] * np.maximum(box.width, 1e-12)[None, :]
    b = np.clip(a + signs * scale, box.low, box.high)
    return a, b


def audit_boxes(sys: System, kind: str) -> tuple[Box, Box]:
    """The boxes the audit of ``kind`` samples states and inputs from. Output constants are relied on
    slightly outside the box (successor points): their states are sampled from a wider box."""
    xbox = sys.states.enlarged(0.25 * float(np.max(sys.states.width))) if kind == "L_h" else sys.states
    return xbox, sys.inputs


def witness_ratio(sys: System, kind: str, point_a: dict, point_b: dict) -> float:
    """The audit's ratio (its rounding-aware lower bound) at one reported pair of points, recomputed."""
    a, b = np.array([point_a["x"]], dtype=np.float64), np.array([point_b["x"]], dtype=np.float64)
    u, ub = np.array([point_a["u"]], dtype=np.float64), np.array([point_b["u"]], dtype=np.float64)
    return float(_ratios(kind, sys, a, b, u, ub)[0])


def _log_uniform_steps(rng, count: int) -> np.ndarray:
    """Relative step sizes spread over [2**-14, 1) about evenly per octave: a uniform mantissa in [1, 2)
    times 2**-k. Only exact operations (no ``10.0 ** x``, whose last bits differ between numpy's SIMD
    kernels), so the audit samples the same pairs on every CPU."""
    return np.ldexp(rng.uniform(1.0, 2.0, count), -rng.integers(1, 15, count))


def _ranked(r: np.ndarray, slack: np.ndarray) -> np.ndarray:
    """Indices by decreasing computed quotient r + s rounded to float32, then increasing allowance s
    rounded to float32, then position: orders that last-bit differences between CPUs do not change
    (float32 keeps 24 of 53 bits)."""
    with np.errstate(over="ignore", invalid="ignore"):
        quotient, allowance = (r + slack).astype(np.float32), slack.astype(np.float32)
    return np.lexsort((np.arange(len(r)), allowance, -quotient))


def audit_constant(sys: System, kind: str, *, samples: int = 4000, rounds: int = 60, seed: int = 0) -> ConstantAudit:
    """Largest observed ratio for one constant of one system (``kind`` in L_x, L_u, L_h).

    Every point the audit tries is made by exact operations from its seed; only the ratios depend on
    the CPU (the case's sin, exp, ... come from numpy's SIMD kernels). Each ratio is known to within its
    rounding allowance, and the search decides by those intervals, never by last bits: the hill climb
    keeps a move only when the move's interval lies wholly above the current one, ranking and the final
    choice treat quotients equal up to rounding as ties broken by position. Moves that gain no more than
    rounding could fake are not followed; the largest ratio found is what refutes a constant."""
    rng = np.random.default_rng(seed)
    declared = {"L_x": sys.lipschitz.x, "L_u": sys.lipschitz.u, "L_h": sys.lipschitz.h}[kind]
    xbox, ubox = audit_boxes(sys, kind)
    vary = ubox if kind == "L_u" else xbox
    rel = np.concatenate([np.full(samples // 2, 1e-5), _log_uniform_steps(rng, samples - samples // 2)])
    x = _corner_biased(xbox, rng, samples)
    u = _corner_biased(ubox, rng, samples)
    if kind == "L_u":
        a, b = x, x
        u, ub = _pairs(vary, rng, samples, rel)
    else:
        a, b = _pairs(vary, rng, samples, rel)
        ub = u
    r, slack = _ratios_and_allowance(kind, sys, a, b, u, ub)
    # Hill climbing from the best pairs: move both points together, keep what surely raises the ratio.
    # Ranked by the computed quotient (r + s) rounded to float32, then by the smaller allowance, then by
    # sample index: pairs whose quotients agree up to rounding (a linear f, a projection h: thousands of
    # them) are taken tightest first, not in the order last-bit noise would give them.
    top = _ranked(r, slack)[: min(32, samples)]
    a, b, u, ub, r, slack = a[top], b[top], u[top], ub[top], r[top], slack[top]
    scale = 0.1
    for _ in range(rounds):
        da = rng.normal(size=a.shape) * scale * xbox.width
        du = rng.normal(size=u.shape) * scale * ubox.width
        scale *= 0.85  # a product, not 0.85**k: the same numbers whatever the platform's pow
        na = np.clip(a + da, xbox.low, xbox.high)
        nu = np.clip(u + du, ubox.low, ubox.high)
        if kind == "L_u":
            nb = na
            nub = np.clip(ub + du, ubox.low, ubox.high)
        else:
            nb = np.clip(b + da, xbox.low, xbox.high)
            nub = nu
        nr, ns = _ratios_and_allowance(kind, sys, na, nb, nu, nub)
        with np.errstate(invalid="ignore"):
            better = nr > r + 2 * slack  # the move's interval lies above the current one
        a[better], b[better], u[better], ub[better], r[better], slack[better] = (
            na[better],
            nb[better],
            nu[better],
            nub[better],
            nr[better],
            ns[better],
        )
    # Of the pairs whose intervals overlap the best one's (rounding cannot tell them apart), the one with
    # the smallest allowance, then the first, is reported (the same pair on every CPU), unless only the
    # best one refutes the constant.
    best = int(np.argmax(r))
    with np.errstate(invalid="ignore"):
        tied = np.flatnonzero(r + 2 * slack >= r[best])
    i = int(tied[_ranked(np.zeros(len(tied)), slack[tied])[0]])
    if _refutes(float(r[best]), declared) and not _refutes(float(r[i]), declared):
        i = best
    return ConstantAudit(
        system=sys.name,
        name=kind,
        declared=float(declared),
        observed=float(r[i]),
        point_a={"x": a[i].tolist(), "u": u[i].tolist()},
        point_b={"x": b[i].tolist(), "u": ub[i].tolist()},
    )


def audit_system(sys: System, *, samples: int = 4000, rounds: int = 60, seed: int = 0) -> list[ConstantAudit]:
    """Audit L_x, L_u and L_h of one system."""
    return [
        audit_constant(sys, kind, samples=samples, rounds=rounds, seed=seed + i)
        for i, kind in enumerate(("L_x", "L_u", "L_h"))
    ]


def audit_pair(pair, *, samples: int = 4000, rounds: int = 60, seed: int = 0) -> list[ConstantAudit]:
    """Audit all six declared constants of a pair (target first)."""
    return audit_system(pair.target, samples=samples, rounds=rounds, seed=seed) + audit_system(
        pair.source, samples=samples, rounds=rounds, seed=seed + 10
    )
