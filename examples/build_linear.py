"""Build examples/linear: the hand-written certificate of the linear pair (no torch, no training).

python examples/build_linear.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import cases
from cases.linear import reference_networks
from formats.certificate import write_certificate
from formats.manifest import Grid


def build(
    out_dir: str | Path,
    *,
    grid: dict | None = None,
    epsilon: float | None = None,
    delta: float = 1e-6,
    witness_points=None,
    target=None,
    source=None,
    **bugs,
) -> tuple[Path, Path]:
    """Write the certificate; ``grid``, ``epsilon``, ``delta``, ``witness_points`` and the boxes can be
    overridden, and ``bugs`` go to ``reference_networks`` (the tests plant bugs this way)."""
    pair = cases.load("linear")
    z, k = reference_networks(**bugs)
    d = {**pair.defaults, **(grid or {})}
    return write_certificate(
        out_dir,
        pair,
        z,
        k,
        epsilon=epsilon if epsilon is not None else d["epsilon"],
        delta=delta,
        target=target,
        source=source,
        grid=Grid(
            d["state_step"],
            d["input_step"],
            d["initial_step"],
            witness_step=None if witness_points is not None else d["initial_step"],
            witness_points=witness_points,
            min_state_step=d.get("min_state_step"),
            min_input_step=d.get("min_input_step"),
            split_weights=d.get("split_weights"),
        ),
        training={"eta": d["eta"], "gamma": d["gamma"], "seed": None, "iterations": 0, "method": "hand-written"},
        claims={"L_z": 2.0, "L_V": 0.5, "L_K": 12.25},
    )


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent / "linear"
    for path in build(out):
        print(path)
