"""Every radius and margin term of the spec, one function each (the checks use nothing else).

Each term is what a cell, an input cell or rounding adds on top of the centre's values; dropping any one
of them makes the certifier unsound, and the test suite plants a certificate for each that only that
term catches (tests/test_soundness_terms.py). ``p`` is a ``certifier.problem.Problem``.

Rounding (spec repairs 12 and 13): the networks' evaluation errors come from ``certifier.bounds.rounding``
(derived a priori from the weights); the case's dynamics and outputs, evaluated in float64, are taken
to be accurate to ``CASE_ULPS`` units in the last place of the largest magnitude that enters or leaves
them (the assumption the constant audit makes too); the certifier's own few additions and subtractions
per comparison are covered by ``ARITH_ULPS`` ulps of the sum of the magnitudes of their operands.
delta, at least ``DELTA_FLOOR``, is kept on top of all of it.
"""

from __future__ import annotations

import numpy as np

from certifier.bounds.rows import row_max, row_max_abs
from formats.manifest import DELTA_FLOOR  # noqa: F401 - the floor lives with the manifest's validation
from formats.network import up, widen

EPS = float(np.finfo(np.float64).eps)  # 2**-52, one ulp of 1.0
CASE_ULPS = 64
ARITH_ULPS = 16


# ----------------------------------------------------------------------------- network and cell radii


def k_rounding(p) -> float:
    """How far the deployed float32 K (inputs rounded to float32) may be from nsr's float64 K."""
    return p.k_error


def z_rounding(p) -> float:
    """How far nsr's float64 z may be from the exact z (z is never deployed)."""
    return p.z_error


def step_radii(p, r: float) -> tuple[float, float, float]:
    """kappa = L_K max(r, rho_j) + K's rounding; rho = L_x r + L_u kappa; rho_hat = L_xh r + L_uh rho_j."""
    kappa = leaf_kappa_lipschitz(p, r, r, p.rho)
    rho, rhoh = leaf_successor_radii(p, r, r, p.rho, kappa)
    return kappa, rho, rhoh


# ----------------------------------------------------------------------------- adaptive leaves
# A leaf has half-widths per dimension; r_x is the largest over the target's, r_xh over the source's,
# rho_u over the input's (each system's constants bound its own coordinates' distances).


def kappa_lipschitz_parts(p, rx, rxh, ru):
    """kappa's two summands by K's Lipschitz bound: (L_K max(r_x, r_xh, rho_u), K's rounding)."""
    return p.LK * np.maximum(np.maximum(rx, rxh), ru), k_rounding(p)


def leaf_kappa_lipschitz(p, rx, rxh, ru):
    """kappa from K's Lipschitz bound: L_K max(r_x, r_xh, rho_u) + K's rounding."""
    lip, rounding = kappa_lipschitz_parts(p, rx, rxh, ru)
    return lip + rounding


def leaf_kappa_interval(p, k: np.ndarray, klo: np.ndarray, khi: np.ndarray) -> np.ndarray:
    """kappa from K's interval range [klo, khi] over the leaf (exact K enclosed): the largest distance
    from the centre's float64 K to it, rounded up, plus K's rounding (the deployed K's distance to the
    exact one)."""
    with np.errstate(invalid="ignore"):
        reach = row_max(np.maximum(khi - k, k - klo))
    return np.nextafter(reach * (1 + 4 * EPS), np.inf) + k_rounding(p)


def successor_radius_parts(p, rx, rxh, ru, kappa):
    """The summands of rho and rho_hat: ((L_x r_x, L_u kappa), (L_xh r_xh, L_uh rho_u))."""
    t, s = p.target.lipschitz, p.source.lipschitz
    return (t.x * rx, t.u * kappa), (s.x * rxh, s.u * ru)


def leaf_successor_radii(p, rx, rxh, ru, kappa):
    """rho = L_x r_x + L_u kappa (target successor); rho_hat = L_xh r_xh + L_uh rho_u (source successor)."""
    (x_part, u_part), (xh_part, uh_part) = successor_radius_parts(p, rx, rxh, ru, kappa)
    return x_part + u_part, xh_part + uh_part


def leaf_out_radius(p, rx, rxh):
    """The out test's Lipschitz radius: L_z max(r_x, r_xh) + z's rounding."""
    return p.Lz * np.maximum(rx, rxh) + z_rounding(p)


def leaf_keep_window(p, rx, rxh):
    """A leaf may meet T only if ||h(x) - hh(xh)|| <= eps + L_h r_x + L_hh r_xh."""
    return p.eps + p.target.lipschitz.h * rx + p.source.lipschitz.h * rxh


def leaf_successor_z_radius(p, rho, rhoh):
    """(d) by Lipschitz: z(y, yh) - L_z max(rho, rho_hat) (- z's rounding) > delta."""
    return p.Lz * np.maximum(rho, rhoh) + z_rounding(p)


def successor_box(v: np.ndarray, rho, rhoh, y_round, yh_round, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The box (d) bounds z over by intervals: B(y, rho + c(y)) x B(yh, rho_hat + c(yh)), rounded outward
    (``v`` holds the rows (y, yh); the first ``n`` columns are y)."""
    rad = np.empty_like(v)
    rad[:, :n] = (rho + y_round)[:, None]
    rad[:, n:] = (rhoh + yh_round)[:, None]
    return widen(v, up(rad))


def out_radius(p, r: float) -> float:
    """A cell is out when z(centre) + L_z r (+ z's rounding) < -delta."""
    return p.Lz * r + z_rounding(p)


def successor_z_radius(p, rho: float, rhoh: float) -> float:
    """(d): z(y, yh) - L_z max(rho, rho_hat) (- z's rounding) > delta."""
    return p.Lz * max(rho, rhoh) + z_rounding(p)


def initial_z_radius(p) -> float:
    """C2: z(x0, c_k) - L_z r'_k (- z's rounding) > delta."""
    return p.Lz * p.r0 + z_rounding(p)


def initial_output_radius(p) -> float:
    """C2: ||h(x0) - hh(c_k)|| + L_hh r'_k <= eps - delta."""
    return p.source.lipschitz.h * p.r0


def successor_output_radius(p, rho: float, rhoh: float) -> float:
    """C3 (c): ||h(y) - hh(yh)|| + L_h rho + L_hh rho_hat <= eps - delta."""
    return p.target.lipschitz.h * rho + p.source.lipschitz.h * rhoh


def exemption_radius(p, rhoh: float) -> float:
    """A source successor is exempt only when the whole box B(yh, rho_hat) misses Xh by more than delta."""
    return rhoh + delta(p)


def output_slack(target_lip, source_lip, r: float, rho: float, r_hat: float | None = None) -> float:
    """C0: the smallest cells leave output slack when L_h L_x r + L_hh (L_xh r_hat + L_uh rho) < eps
    (r_hat = r on a uniform grid)."""
    rh = r if r_hat is None else r_hat
    return target_lip.h * target_lip.x * r + source_lip.h * (source_lip.x * rh + source_lip.u * rho)


def keep_window(eps: float, target_lip, source_lip, r: float) -> float:
    """T-cover: keep cell i if ||h(x_i) - hh(xh_i)|| <= eps + (L_h + L_hh) r_i (a cell that may meet T)."""
    return eps + (target_lip.h + source_lip.h) * r


def delta(p) -> float:
    """The numerical safety margin kept on every comparison."""
    return p.delta


# ----------------------------------------------------------------------------- margins as signed terms
# Each margin is built as an ordered dict of signed terms and added left to right by ``total``: a - b is
# a + (-b) exactly in IEEE arithmetic, so the report's breakdown of a margin is the margin bit for bit.


def total(terms: dict):
    """A margin from its signed terms, added left to right (exactly the chain of subtractions)."""
    values = iter(terms.values())
    out = next(values)
    for v in values:
        out = out + v
    return out


def domain_terms(room, rho, dl, y_round, y_mag, X_mag) -> dict:
    """C3 (b): the target successor's room to X's faces - rho - delta - y's case rounding - arithmetic."""
    return {
        "room": room,
        "successor_radius": -rho,
        "delta": -dl,
        "case_rounding": -y_round,
        "arithmetic": -arithmetic(room, rho, dl, y_mag, X_mag),
    }


def output_terms(eps, dl, err, orad, out_round, hy_mag, hyh_mag) -> dict:
    """C3 (c): epsilon - delta - ||h(y) - hh(yh)|| - (L_h rho + L_hh rho_hat) - the outputs' case rounding
    - arithmetic."""
    return {
        "epsilon": eps,
        "delta": -dl,
        "output_error": -err,
        "output_radius": -orad,
        "case_rounding": -out_round,
        "arithmetic": -arithmetic(eps, dl, err, orad, hy_mag, hyh_mag),
    }


def relation_terms(zy, zrad, dl, y_round, yh_round, Lz) -> dict:
    """C3 (d) by Lipschitz: z(y, yh) - (L_z max(rho, rho_hat) + z's rounding) - delta - L_z times the
    successors' case rounding - arithmetic."""
    return {
        "z_successor": zy,
        "z_radius": -zrad,
        "delta": -dl,
        "case_rounding": -(Lz * np.maximum(y_round, yh_round)),
        "arithmetic": -arithmetic(zy, zrad, dl),
    }


def initial_z_terms(z, zr, dl) -> dict:
    """C2's z part: z(x0, c_k) - (L_z r'_k + z's rounding) - delta - arithmetic."""
    return {"z_centre": z, "z_radius": -zr, "delta": -dl, "arithmetic": -arithmetic(z, zr, dl)}


def initial_output_terms(eps, dl, err, hr, rounding) -> dict:
    """C2's output part: epsilon - delta - ||h(x0) - hh(c_k)|| - L_hh r'_k - the case rounding - arithmetic."""
    return {
        "epsilon": eps,
        "delta": -dl,
        "output_error": -err,
        "output_radius": -hr,
        "case_rounding": -rounding,
        "arithmetic": -arithmetic(eps, dl, err, hr),
    }


RADIUS_TERM = {"b_domain": "successor_radius", "c_output": "output_radius", "d_relation": "z_radius"}


def radius_breakdown(p, check: str, rx: float, rxh: float, ru: float, kappa: float) -> dict:
    """What C3's radius term (``RADIUS_TERM[check]``) is made of for one row, by where it comes from, each
    >= 0 in the margin's units (they add up to the term up to rounding): the cell's state half-widths
    (L_x r_x, L_xh r_xh), its input half-width (L_uh rho_u), kappa's variation of K over the cell (L_u
    (kappa - K's rounding)) and the networks' rounding. rho and rho_hat enter (b) with weight 1, (c) as
    ``successor_output_radius`` and (d) as ``leaf_successor_z_radius`` (only the larger of the two)."""
    (x_part, u_part), (xh_part, uh_part) = successor_radius_parts(p, rx, rxh, ru, kappa)
    rho, rhoh = x_part + u_part, xh_part + uh_part
    kr = k_rounding(p)
    k_var = u_part * (kappa - kr) / kappa if kappa > 0 else 0.0  # L_u times K's variation
    extra = 0.0
    if check == "b_domain":
        w, wh = 1.0, 0.0
    elif check == "c_output":
        w, wh = successor_output_radius(p, 1.0, 0.0), successor_output_radius(p, 0.0, 1.0)
    else:
        w, wh = (p.Lz, 0.0) if rho >= rhoh else (0.0, p.Lz)
        extra = z_rounding(p)
    return {
        "state_half_widths": w * x_part + wh * xh_part,
        "input_half_width": wh * uh_part,
        "kappa": w * k_var,
        "network_rounding": w * (u_part - k_var) + extra,
    }


def breakdown(p, check: str, terms: dict, i: int, rx, rxh, ru, kappa, kappa_bound: str, margin: float) -> dict:
    """A worst row's margin as the check computed it: its signed terms (``terms`` at row ``i``; they add up
    to the margin with ``total``), what the radius term is made of, and how kappa was bounded. When the
    reported ``margin`` came from a tighter bound than these terms (refinement), ``decided_by`` says so."""
    signed = {k: float(v[i]) if np.ndim(v) else float(v) for k, v in terms.items()}
    by_terms = float(total(signed))
    rx, rxh, ru, kappa = float(rx), float(rxh), float(ru), float(kappa)
    same = by_terms == margin or (np.isnan(by_terms) and np.isnan(margin))
    return {
        "signed": signed,
        "margin": by_terms,
        "decided_by": "these terms" if same else "a tighter bound than these terms",
        "radius": radius_breakdown(p, check, rx, rxh, ru, kappa),
        "kappa": {"value": kappa, "bound": kappa_bound, "widest": "input" if ru >= max(rx, rxh) else "state"},
    }


# ----------------------------------------------------------------------------- rounding allowances


def case_rounding(*arrays: np.ndarray) -> np.ndarray:
    """Per row: CASE_ULPS ulps of the largest magnitude among a case function's inputs and outputs (an
    allowance for the float64 evaluation of f or h, per coordinate of its result)."""
    return CASE_ULPS * EPS * row_max_abs(*arrays)


def arithmetic(*terms) -> np.ndarray | float:
    """ARITH_ULPS ulps of the sum of the operands' magnitudes: the certifier's own rounding in a margin."""
    total = 0.0
    for t in terms:
        a = np.abs(t.astype(np.float64, copy=False)) if isinstance(t, np.ndarray) else abs(float(t))
        if isinstance(total, np.ndarray) and np.shape(a) == total.shape:
            total += a  # in place: the same sum, fewer temporaries
        else:
            total = total + a
    return ARITH_ULPS * EPS * total
