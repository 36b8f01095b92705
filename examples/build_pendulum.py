"""Build examples/pendulum: the hand-written certificate of the sim-to-real pendulum (no torch, no training).

The relation and interface are ``cases.pendulum.reference_networks``; the grid is the case's defaults
(roots 0.05 in the states, 0.1 in the input, halved down to 1/16 of that), the split weights measured by
``certifier.cover.refine.measure_split_weights`` as nsr-train does. Only adaptive cells with closed-loop
successor bounds certify it (README "Figures"; docs/reproduction.md).

python examples/build_pendulum.py [OUT_DIR] [--half-box H] [--coordinates]   (H: the source box [-H, H]^2,
default 0.25; 0.5 is the case's own box)

With ``--coordinates`` the cells are boxes in the relation's own coordinates (spec v1.6, manifest
``grid.coordinates``): xi = (th_h, om_h, e, sigma) with e = th - th_h and sigma = 1.25 e + 0.125 e_w
(= 1.25 s), in which R = {|e| <= eps, |sigma| <= 1.25 eps / 2} is a box. The matrices are dyadic, so M P = I
exactly; the finest leaves are 2 levels finer (their bounding boxes in (th, om) are 19 times wider than
their xi widths, and C0 checks the output slack of those boxes).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cases
from cases.pendulum import reference_networks
from certifier.bounds.lipschitz import lipschitz_bounds
from formats.certificate import write_certificate
from formats.manifest import Coordinates, Grid

HERE = Path(__file__).resolve().parent

# xi = M (th, om, th_h, om_h) = (th_h, om_h, e, sigma), and its exact inverse (dyadic entries: M P = I exactly).
RELATION_MATRIX = (
    (0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
    (1.0, 0.0, -1.0, 0.0),
    (1.25, 0.125, -1.25, -0.125),
)
RELATION_INVERSE = (
    (1.0, 0.0, 1.0, 0.0),  # th = th_h + e
    (0.0, 1.0, -10.0, 8.0),  # om = om_h + e_w, e_w = 8 sigma - 10 e
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
)
# xi = (th_h, om_h, th - th_h, om - om_h): the error coordinates (``coordinates="error"``).
ERROR_MATRIX = ((0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), (1.0, 0.0, -1.0, 0.0), (0.0, 1.0, 0.0, -1.0))
ERROR_INVERSE = ((1.0, 0.0, 1.0, 0.0), (0.0, 1.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0))


def build(
    out_dir: str | Path,
    *,
    half_box: float | None = None,
    levels: int = 4,
    weights: bool = True,
    case: str = "pendulum",
    coordinates: bool | str = False,
    **bugs,
) -> tuple[Path, Path]:
    """Write the certificate; ``half_box`` H sets the source box [-H, H]^2 (default 0.25, at most the
    case's 0.5; the target's box is [-H - 0.1, H + 0.1] x [-H - 0.95, H + 0.95]; below 0.25 both
    initial sets shrink to [-0.8 H, 0.8 H]^2), ``levels`` the halvings allowed per dimension (the case's
    minimum steps are 4 levels below its roots; with ``coordinates`` 2 more), ``coordinates`` the relation
    coordinates above (True; ``"error"``: xi = (x_hat, x - x_hat), levels unchanged), ``case`` the pair's reference (the tests plant variants of
    the pendulum's dynamics this way), ``bugs`` go to ``reference_networks`` (and planted networks)."""
    from certifier.problem import write_split_weights
    from formats.certificate import system_spec

    pair = cases.load(case)
    z, k = reference_networks(**bugs)
    d = pair.defaults
    target, source = system_spec(pair.target), system_spec(pair.source)
    H = 0.25 if half_box is None else float(half_box)
    if H != 0.5:  # X_hat = [-H, H]^2; X keeps room for the relation (+eps, +0.75, and the successors)
        from cases.system import Box

        init = Box([-0.8 * H, -0.8 * H], [0.8 * H, 0.8 * H]) if H < 0.25 else source.initial
        source = dataclasses.replace(source, states=Box([-H, -H], [H, H]), initial=init)
        target = dataclasses.replace(target, states=Box([-H - 0.1, -H - 0.95], [H + 0.1, H + 0.95]), initial=init)
    zb, kb = lipschitz_bounds(z), lipschitz_bounds(k)
    coords = None
    if coordinates == "error":  # xi = (x_hat, x - x_hat): integer matrices, bounding boxes twice as wide
        coords = Coordinates(ERROR_MATRIX, ERROR_INVERSE)
    elif coordinates:
        coords = Coordinates(RELATION_MATRIX, RELATION_INVERSE)
        levels += 2
    model, manifest = write_certificate(
        out_dir,
        pair,
        z,
        k,
        epsilon=d["epsilon"],
        target=target,
        source=source,
        grid=Grid(
            d["state_step"],
            d["input_step"],
            d["initial_step"],
            witness_step=d["initial_step"],
            min_state_step=d["state_step"] / 2**levels,
            min_input_step=d["input_step"] / 2**levels,
            coordinates=coords,
        ),
        training={"eta": d["eta"], "gamma": d["gamma"], "seed": None, "iterations": 0, "method": "hand-written"},
        claims={"L_z": zb.used, "L_V": zb.used / 4, "L_K": kb.used},
    )
    if weights:
        write_split_weights(model, manifest)
    return model, manifest


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(HERE / "pendulum"))
    ap.add_argument("--half-box", type=float, default=None)
    ap.add_argument("--coordinates", action="store_true", help="cells in the relation's coordinates (spec v1.6)")
    args = ap.parse_args()
    for path in build(args.out, half_box=args.half_box, coordinates=args.coordinates):
        print(path)
