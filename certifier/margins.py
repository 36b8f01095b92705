"""The radius formulas of the spec, one function each (the checks use nothing else).

Each term is what a cell or an input cell adds on top of its centre's values; dropping any one of them
makes the certifier unsound, and the test suite plants a certificate for each that only that term
catches (tests/test_soundness_terms.py).
"""

from __future__ import annotations


def step_radii(p, r: float) -> tuple[float, float, float]:
    """kappa = L_K max(r, rho_j); rho = L_x r + L_u kappa; rho_hat = L_xh r + L_uh rho_j."""
    kappa = p.LK * max(r, p.rho)
    rho = p.target.lipschitz.x * r + p.target.lipschitz.u * kappa
    rhoh = p.source.lipschitz.x * r + p.source.lipschitz.u * p.rho
    return kappa, rho, rhoh


def out_radius(p, r: float) -> float:
    """A cell is out when z(centre) + L_z r < -delta."""
    return p.Lz * r


def successor_z_radius(p, rho: float, rhoh: float) -> float:
    """(d): z(y, yh) - L_z max(rho, rho_hat) > delta."""
    return p.Lz * max(rho, rhoh)


def initial_z_radius(p) -> float:
    """C2: z(x0, c_k) - L_z r'_k > delta."""
    return p.Lz * p.r0


def delta(p) -> float:
    """The numerical safety margin kept on every comparison."""
    return p.delta
