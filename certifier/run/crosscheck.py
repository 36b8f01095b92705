"""onnxruntime against nsr's reading of the graph, on the points the checks use.

nsr checks its own float64 reading of ``model.onnx``; the claim is about the graph onnxruntime runs.
The strict reader makes the two the same function; this cross-check is the second line. It evaluates
both on random points of the boxes and on a deterministic sample of what C2 and C3 evaluate (cell
centres with input centres, their successors, witnesses with initial-cell centres) and compares each
output coordinate with its own a priori bound (``certifier.bounds.rounding``: any float32 evaluation against
nsr's float64 one). A difference above it means the file means something nsr does not understand:
bad input. onnxruntime runs twice: with its default graph optimisations (fused nodes) and with none
(the nodes as written). No relative tolerance: a large output elsewhere cannot hide a difference, and scaling z
down cannot make the tolerance large.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cases.system import closed_loop_step
from formats.errors import FormatError
from formats.model import OPTIMISATIONS, onnxruntime_forward

RANDOM_POINTS = 256
SAMPLE_BLOCKS = 16
CELLS_PER_BLOCK = 64
INPUTS_PER_CELL = 8
INITIAL_CELLS = 256
WITNESSES_PER_CELL = 8


@dataclass(frozen=True)
class CrossCheck:
    z_points: int
    k_points: int
    z_max_difference: float
    k_max_difference: float
    worst_fraction_of_bound: float  # max over points and outputs of difference / bound

    def to_json(self) -> dict:
        return {
            "z_points": self.z_points,
            "K_points": self.k_points,
            "z_max_difference": self.z_max_difference,
            "K_max_difference": self.k_max_difference,
            "worst_fraction_of_bound": self.worst_fraction_of_bound,
        }


def _spread(count: int, most: int) -> np.ndarray:
    """Up to ``most`` indices spread evenly over range(count), first and last included."""
    if count <= most:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, most).round().astype(np.int64))


def _inside(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(pts) & (pts >= lo) & (pts <= hi), axis=1)


def sample_points(p, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(z inputs, K inputs): random points of the boxes and a deterministic sample of checked points."""
    rng = np.random.default_rng(seed)
    zbox, kbox = p.rounding.z.box, p.rounding.k.box
    zs = [rng.uniform(zbox.low, zbox.high, (RANDOM_POINTS, zbox.dim))]
    ks = [rng.uniform(kbox.low, kbox.high, (RANDOM_POINTS, kbox.dim))]
    n = p.target.n
    blocks = p.tcover.blocks(16384)
    uj = _spread(len(p.ucentres), INPUTS_PER_CELL)
    for b in _spread(len(blocks), SAMPLE_BLOCKS):
        _idx, X, XH = p.tcover.cells(*blocks[int(b)])
        sel = _spread(len(X), CELLS_PER_BLOCK)
        X, XH = X[sel], XH[sel]
        if not len(X):
            continue
        zs.append(np.concatenate([X, XH], axis=1))
        ci, cj = np.repeat(np.arange(len(X)), len(uj)), np.tile(uj, len(X))
        x, xh, uh = X[ci], XH[ci], p.ucentres[cj]
        ks.append(np.concatenate([x, xh, uh], axis=1))
        with np.errstate(all="ignore"):
            _, y, yh = closed_loop_step(p.target, p.source, p.interface, x, xh, uh)
            succ = np.concatenate([y, yh], axis=1)
        zs.append(succ[_inside(succ, zbox.low, zbox.high)])
    cells = _spread(p.s0grid.size, INITIAL_CELLS)
    c = p.s0grid.centres(np.stack(np.unravel_index(cells, tuple(p.s0grid.counts)), axis=-1))
    w = p.witnesses[_spread(len(p.witnesses), WITNESSES_PER_CELL)]
    zs.append(np.concatenate([np.repeat(w, len(c), axis=0), np.tile(c, (len(w), 1))], axis=1))
    Z, K = np.concatenate(zs), np.concatenate(ks)
    assert Z.shape[1] == n + p.source.n
    return Z, K


def crosscheck(p, model_bytes: bytes, file: str = "model.onnx", seed: int = 0) -> CrossCheck:
    """Compare onnxruntime with nsr's reading; FormatError when any output differs by more than its bound."""
    Z, K = sample_points(p, seed)
    n, nh = p.target.n, p.source.n
    mh = p.source.m
    # One onnxruntime call per point set: the z points with a fixed input, the K points as they are.
    u0 = np.broadcast_to(p.ucentres[:1], (len(Z), mh))
    runs = []
    try:
        for level in OPTIMISATIONS:  # the fused graph and the graph as written
            z_ort, _ = onnxruntime_forward(model_bytes, Z[:, :n], Z[:, n:], u0, level)
            _, k_ort = onnxruntime_forward(model_bytes, K[:, :n], K[:, n : n + nh], K[:, n + nh :], level)
            runs += [("z", z_ort), ("K", k_ort)]
    except Exception as exc:
        raise FormatError(
            file, None, f"onnxruntime cannot run it ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
        ) from None
    worst = 0.0
    diffs = {"z": 0.0, "K": 0.0}
    ours = {"z": (p.z.forward(Z), p.rounding.z.deployed), "K": (p.k.forward(K), p.rounding.k.deployed)}
    for name, ort in runs:
        nsr, bound = ours[name]
        if nsr.shape != ort.shape:
            raise FormatError(
                file, f"output '{name}'", f"has shape {ort.shape} in onnxruntime, {nsr.shape} in nsr's reading"
            )
        diff = np.abs(nsr - ort)
        bad = ~(diff <= bound[None, :])  # NaN or inf from either side is bad too
        if bad.any():
            i, j = (int(v[0]) for v in np.nonzero(bad))
            raise FormatError(
                file,
                f"output '{name}'[{j}]",
                f"onnxruntime gives {ort[i, j]!r} and nsr's reading {nsr[i, j]!r} (difference {diff[i, j]:.3g}, above the "
                f"float32 bound {bound[j]:.3g}): the graph means something nsr does not understand",
            )
        diffs[name] = max(diffs[name], float(np.max(diff)) if diff.size else 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(bound[None, :] > 0, diff / bound[None, :], 0.0)
        worst = max(worst, float(np.max(frac)) if frac.size else 0.0)
    return CrossCheck(len(Z), len(K), diffs["z"], diffs["K"], worst)
