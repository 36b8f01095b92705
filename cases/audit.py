"""Sampling audit of declared Lipschitz constants (check C1 of the spec, and ``nsr-audit``).

Sampling can never prove a constant right, only wrong: an observed ratio
``||f(x,u) - f(x',u')|| / ||x - x'||`` above the declared constant is a proof that the constant is
false, and the two points are the witness. The audit looks where such ratios are largest: local pairs
along sign-vector directions (where the infinity-norm Jacobian norm is attained), random far pairs,
then a hill-climbing search from the worst pairs found. Everything is seeded, so the audit of the same
system gives the same numbers every time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cases.system import Box, System

# On top of the rounding allowance below, an observed ratio must exceed the declared constant by this
# relative amount to count as a refutation.
REFUTE_RTOL = 1e-9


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
        return self.nonfinite or self.observed > self.declared * (1.0 + REFUTE_RTOL) + 1e-12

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
        num = _norm(fa - fb) - 2 * ULPS * eps * np.maximum(_norm(fa), _norm(fb))
        den = den * (1 + 4 * eps)
        r = np.where(den > 0, np.maximum(num, 0.0) / den, 0.0)
    # A non-finite value of f or h is a finding (no finite constant holds there), never a ratio of 0.
    finite = np.all(np.isfinite(fa), axis=-1) & np.all(np.isfinite(fb), axis=-1)
    return np.where(finite, r, np.inf)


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


def audit_constant(sys: System, kind: str, *, samples: int = 4000, rounds: int = 60, seed: int = 0) -> ConstantAudit:
    """Largest observed ratio for one constant of one system (``kind`` in L_x, L_u, L_h)."""
    rng = np.random.default_rng(seed)
    declared = {"L_x": sys.lipschitz.x, "L_u": sys.lipschitz.u, "L_h": sys.lipschitz.h}[kind]
    # Output constants are relied on slightly outside the box (successor points): sample wider.
    xbox = sys.states.enlarged(0.25 * float(np.max(sys.states.width))) if kind == "L_h" else sys.states
    vary = sys.inputs if kind == "L_u" else xbox
    rel = np.concatenate([np.full(samples // 2, 1e-5), 10.0 ** rng.uniform(-4, 0, samples - samples // 2)])
    x = _corner_biased(xbox, rng, samples)
    u = _corner_biased(sys.inputs, rng, samples)
    if kind == "L_u":
        a, b = x, x
        u, ub = _pairs(vary, rng, samples, rel)
    else:
        a, b = _pairs(vary, rng, samples, rel)
        ub = u
    r = _ratios(kind, sys, a, b, u, ub)
    # Hill climbing from the best pairs: move both points together, keep what raises the ratio.
    top = np.argsort(-r, kind="stable")[: min(32, samples)]
    a, b, u, ub, r = a[top], b[top], u[top], ub[top], r[top]
    for k in range(rounds):
        scale = 0.1 * (0.85**k)
        da = rng.normal(size=a.shape) * scale * xbox.width
        du = rng.normal(size=u.shape) * scale * sys.inputs.width
        na = np.clip(a + da, xbox.low, xbox.high)
        nu = np.clip(u + du, sys.inputs.low, sys.inputs.high)
        if kind == "L_u":
            nb = na
            nub = np.clip(ub + du, sys.inputs.low, sys.inputs.high)
        else:
            nb = np.clip(b + da, xbox.low, xbox.high)
            nub = nu
        nr = _ratios(kind, sys, na, nb, nu, nub)
        better = nr > r
        a[better], b[better], u[better], ub[better], r[better] = (
            na[better],
            nb[better],
            nu[better],
            nub[better],
            nr[better],
        )
    i = int(np.argmax(r))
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
