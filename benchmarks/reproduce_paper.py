"""The paper's numbers beside nsr's: validity conditions, constants, and the grids a cover needs.

    python benchmarks/reproduce_paper.py

Every number in docs/reproduction.md's first three sections is printed by this command.
"""

from __future__ import annotations

import math

import cases
from cases.audit import audit_pair
from certifier.cover.grids import AxisGrid, TCover

# As reported in the paper's experiments section: epsilon, eta, gamma, e, e_hat, L_V, L_K, |T_d|.
REPORTED = {
    "vehicle": dict(epsilon=0.02, eta=0.3, gamma=0.016, e=0.002, eh=0.0005, LV=23.0, LK=8.32e-5, Td=5e7),
    "double-pendulum": dict(epsilon=0.05, eta=0.1, gamma=0.02, e=0.015, eh=0.0005, LV=13.3, LK=5.17e-2, Td=1.5e6),
}


def paper_conditions(t, s, r) -> dict:
    e, eh, LV, LK = r["e"], r["eh"], r["LV"], r["LK"]
    lip1 = t.h * (t.x * e / 2 + t.u * LK * max(e / 2, eh / 2)) + s.h * (s.x * e / 2 + s.u * eh / 2)
    lip15 = LV * (max(t.x, s.x) * e / 2 + max(t.u * LK * e / 2, s.u * eh / 2))
    lip2 = LV * e / 2
    return {"n_lip1": (lip1, r["gamma"]), "n_lip1.5": (lip15, 2 * r["eta"]), "n_lip2": (lip2, r["eta"])}


def main() -> None:
    for name, r in REPORTED.items():
        print(f"== {name}")
        for cset in ("paper", "sound"):
            pair = cases.load(name, cset)
            t, s = pair.target.lipschitz, pair.source.lipschitz
            conds = paper_conditions(t, s, r)
            txt = "; ".join(
                f"{k}: {lhs:.5g} <= {rhs:.4g} {'holds' if lhs <= rhs else 'FAILS'}" for k, (lhs, rhs) in conds.items()
            )
            print(f"paper's validity conditions with the {cset} constants (L_x = {t.x}): {txt}")
        # If L_V was a spectral-norm (l2) bound, the infinity-norm bound can be sqrt(n_in) larger.
        n_in = cases.load(name).target.n + cases.load(name).source.n
        lv_inf = math.sqrt(n_in) * r["LV"]
        print(
            f"if the reported L_V = {r['LV']} is an l2 bound: infinity-norm L_V <= sqrt({n_in}) L_V = {lv_inf:.4g}; "
            f"n_lip2 then reads {lv_inf * r['e'] / 2:.4g} <= {r['eta']} {'holds' if lv_inf * r['e'] / 2 <= r['eta'] else 'FAILS'}"
        )
        for cset in ("paper", "sound"):
            res = audit_pair(cases.load(name, cset), samples=20000, rounds=120)
            refuted = [f"{a.system} {a.name} = {a.declared:g} (observed {a.observed:.6g})" for a in res if a.refuted]
            print(
                f"audit of the {cset} constants: " + ("refuted: " + ", ".join(refuted) if refuted else "none refuted")
            )
        pair = cases.load(name)
        tc = TCover(pair.target, pair.source, r["e"], r["epsilon"])
        ug = AxisGrid.over(pair.source.inputs, r["eh"])
        full = AxisGrid.over(
            cases.Box(
                [*pair.target.states.low, *pair.source.states.low], [*pair.target.states.high, *pair.source.states.high]
            ),
            r["e"],
        ).size
        print(
            f"grid at the paper's e = {r['e']}: X x Xh has {full:.3g} cells; the T-cover keeps about "
            f"{tc.candidates:.3g} (cells near T); the input cover at e_hat = {r['eh']} has {ug.size:,} cells; "
            f"(cell, input) pairs {tc.candidates * ug.size:.3g}; the paper reports |T_d| = {r['Td']:.2g}"
        )
        print()


if __name__ == "__main__":
    main()
