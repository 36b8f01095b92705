"""Build a hand-written certificate of the paper's double pendulum (issue 19 item 5), in relation coordinates.

The pair is the paper's (``cases/double_pendulum.py``: tau = 0.01, target (th1, w1, th2, w2) with inputs
(u1, u2) in [-1, 1]^2, source (th, w) with uh in [-1, 1], outputs (th1, w1) and (th, w), epsilon 0.05).
No training: the relation and the interface are derived here.

Link 1 follows the source. With e = th1 - th and f = w1 - w, e' = e + tau f exactly, and the linear
interface u1 = (0.091 uh - (tau g + k1) e - (1 + k2) f) / 0.3 (sin v ~ v) gives f' = -k1 e - k2 f + d1, with
d1 = tau (g ((sin th1 - th1) - (sin th - th)) - sin(th1 - th2) w1^2) the part a linear K cannot cancel.
The gains put the error's left eigenvectors at q_c = c e + f for c = 64 and c = 32 (k2 = -1 + 96 tau,
k1 = c - c^2 tau + c k2): q_64' = 0.68 q_64 + d1 and q_32' = 0.36 q_32 + d1, |d1| <= 0.0011 on the
relation below (|sin(th1 - th2)| <= 0.47, w1^2 <= 0.23 at H = 0.45); f = 2 q_32 - q_64, e = (q_64 - q_32) / 32.

Link 2 is held near upright: u2 = -((tau g + k1') th2 + (1 + k2') w2) / 0.39 with the eigen-coordinates
p_c = c th2 + w2, c = 16 and 8 (k2' = -1 + 24 tau, k1' = 1.28): p_16' = 0.92 p_16 + d2, p_8' = 0.84 p_8 + d2,
d2 = tau (g (sin th2 - th2) + sin(th1 - th2) w2^2), |d2| <= 7.5e-5 on the relation; th2 = (p_16 - p_8) / 8,
w2 = 2 p_8 - p_16.

The relation: |nu_1| + |nu_2| <= 1 and |nu_3| + |nu_4| <= 1 with nu = (32 q_64, 64 q_32, 8 p_16, 16 p_8)
(z is the smaller of the two slacks, an exact ReLU network). Invariant: the first sum becomes at most
0.68 + 96 |d1| <= 0.79, the second at most 0.92 + 24 |d2| <= 0.93, and on it |f| <= 1/32, |e| <= 1e-3,
|th2| <= 0.016, |w2| <= 1/8, |u1| <= 0.47, |u2| <= 0.13. Since |a| + |b| = max(|a + b|, |a - b|), R is a
box in xi = (th, w, e + 3 f / 128, f, th2 + 3 w2 / 32, w2) (|xi_2| <= 1/4096, |xi_3| <= 1/32,
|xi_4| <= 1/256, |xi_5| <= 1/8), unimodular with dyadic entries (M P = I exactly), which the certificate
names (spec v1.6); the split weights are each coordinate's width over R's half-width.

Boxes: the source box X_hat = [-H, H]^2 leaves room for the error inside the case's X = [-0.5, 0.5]^4
(H <= 0.45: X's faces are not the source's, since th1 = th + e would leave X at X_hat's faces); the
target box is X_hat's plus room for the successors of leaves whose source leaves X_hat and for leaves that
straddle R's faces. The initial sets are small: C2 needs, for each initial cell, a witness within 1e-4 of
its centre (R is 5e-4 wide along xi_2), so X0 = [-a, a]^2 x {0}^2 with its witness grid on the initial
cells' centres (2e-4 apart), (2a / 2e-4)^2 cells times as many witnesses.

python examples/build_double_pendulum.py [OUT_DIR] [--half-box H] [--initial A]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

import cases
from cases.double_pendulum import TAU, G
from cases.system import Box
from certifier.bounds.lipschitz import lipschitz_bounds
from formats.certificate import system_spec, write_certificate
from formats.files import write_json_atomic
from formats.manifest import Coordinates, Grid
from formats.network import mlp

HERE = Path(__file__).resolve().parent

C1, C2 = 64.0, 32.0  # link 1: q_c = c e + f
K2 = -1.0 + TAU * (C1 + C2)
K1 = C1 - C1 * C1 * TAU + C1 * K2
D1, D2 = 16.0, 8.0  # link 2: p_c = c th2 + w2
K2B = -1.0 + TAU * (D1 + D2)
K1B = D1 - D1 * D1 * TAU + D1 * K2B
# The relation: |nu_1| + |nu_2| <= 1 and |nu_3| + |nu_4| <= 1 with nu = (32 q_64, 64 q_32, 8 p_16, 16 p_8),
# on (e, f, th2, w2): nu_1 = 2048 e + 32 f, nu_2 = 2048 e + 64 f, nu_3 = 128 th2 + 8 w2, nu_4 = 128 th2 + 16 w2.
NU = np.array(
    [
        [2048.0, 32.0, 0.0, 0.0],
        [2048.0, 64.0, 0.0, 0.0],
        [0.0, 0.0, 128.0, 8.0],
        [0.0, 0.0, 128.0, 16.0],
    ]
)

# xi = M v over v = (th1, w1, th2, w2, th, w): (th, w, (nu_1 + nu_2) / 4096, f, (nu_3 + nu_4) / 256, w2), in
# which |nu_1| + |nu_2| = max(|nu_1 + nu_2|, |nu_1 - nu_2|) makes R the box |xi_2| <= 1/4096, |f| <= 1/32,
# |xi_4| <= 1/256, |w2| <= 1/8. Unimodular with dyadic entries: P = M^-1 exactly.
MATRIX = (
    (0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    (1.0, 3 / 128, 0.0, 0.0, -1.0, -3 / 128),  # e + 3 f / 128
    (0.0, 1.0, 0.0, 0.0, 0.0, -1.0),  # f
    (0.0, 0.0, 1.0, 3 / 32, 0.0, 0.0),  # th2 + 3 w2 / 32
    (0.0, 0.0, 0.0, 1.0, 0.0, 0.0),  # w2
)
INVERSE = (
    (1.0, 0.0, 1.0, -3 / 128, 0.0, 0.0),  # th1 = th + xi_2 - 3 xi_3 / 128
    (0.0, 1.0, 0.0, 1.0, 0.0, 0.0),  # w1 = w + f
    (0.0, 0.0, 0.0, 0.0, 1.0, -3 / 32),  # th2 = xi_4 - 3 xi_5 / 32
    (0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    (1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
)
SPLIT_WEIGHTS = (1e-4, 1e-4, 1.0, 1 / 128, 1 / 16, 1 / 512, 1e-5)  # xi, then u_hat: width over R's half-width


def networks(k_scale: float = 1.0):
    """z = min(1 - |nu_1| - |nu_2|, 1 - |nu_3| - |nu_4|) as an exact ReLU network, and the linear interface
    (``k_scale`` scales K's feedback gains: a planted bug for the tests)."""
    # nu on v = (th1, w1, th2, w2, th, w): e = th1 - th, f = w1 - w
    E = np.array([[1.0, 0, 0, 0, -1.0, 0], [0, 1.0, 0, 0, 0, -1.0], [0, 0, 1.0, 0, 0, 0], [0, 0, 0, 1.0, 0, 0]])
    rows = NU @ E
    W1 = np.array([r for row in rows for r in (row, -row)])  # h = relu(+-nu_i)
    A, B = np.r_[np.ones(4), np.zeros(4)], np.r_[np.zeros(4), np.ones(4)]
    # a = 1 - sum h[:4], b = 1 - sum h[4:]; layer 2: relu(a), relu(-a), relu(a - b); z = min(a, b)
    W2 = np.array([-A, A, -A + B])
    b2 = np.array([1.0, -1.0, 0.0])
    W3 = np.array([[1.0, -1.0, -1.0]])
    z = mlp([(W1, np.zeros(8)), (W2, b2), (W3, np.zeros(1))], ("x", "x_hat"))
    g1, g2 = TAU * 30.0, TAU * 39.0
    ce, cf = -(TAU * G + k_scale * K1), -(1.0 + k_scale * K2)  # on e = th1 - th and f = w1 - w
    u1 = np.array([ce, cf, 0.0, 0.0, -ce, -cf, TAU * 9.1]) / g1
    u2 = np.array([0.0, 0.0, -(TAU * G + k_scale * K1B), -(1.0 + k_scale * K2B), 0.0, 0.0, 0.0]) / g2
    k = mlp([(np.array([u1, u2]), np.zeros(2))], ("x", "x_hat", "u_hat"), clamp=(-np.ones(2), np.ones(2)))
    return z, k


def build(
    out_dir: str | Path,
    *,
    half_box: float = 0.1,
    initial: float = 0.01,
    state_step: float = 0.05,
    levels: int = 12,
    weights: bool = True,
    k_scale: float = 1.0,
) -> tuple[Path, Path]:
    """Write the certificate: source box [-H, H]^2 (``half_box``), initial sets of half-width ``initial``."""
    H, a = float(half_box), float(initial)
    if not 0 < H <= 0.45 or not 0 < a <= H:
        raise ValueError("need 0 < initial <= half_box <= 0.45")
    pair = cases.load("double-pendulum")
    z, k = networks(k_scale)
    target, source = system_spec(pair.target), system_spec(pair.source)
    source = dataclasses.replace(source, states=Box([-H, -H], [H, H]), initial=Box([-a, -a], [a, a]))
    target = dataclasses.replace(
        target,
        # Room around R's reach: the rate for successors whose source leaves X_hat (not exempt as a whole
        # leaf near X_hat's faces), the second link for leaves that straddle R's faces.
        states=Box([-H - 0.01, -min(H + 0.2, 0.5), -0.05, -0.3], [H + 0.01, min(H + 0.2, 0.5), 0.05, 0.3]),
        initial=Box([-a, -a, 0.0, 0.0], [a, a, 0.0, 0.0]),
    )
    step0 = 2 * a / np.ceil(2 * a / 2e-4)  # initial cells about 2e-4 wide, witnesses on their centres
    zb, kb = lipschitz_bounds(z), lipschitz_bounds(k)
    model, manifest = write_certificate(
        out_dir,
        pair,
        z,
        k,
        epsilon=0.05,
        target=target,
        source=source,
        grid=Grid(
            state_step,
            0.5,
            float(step0),
            witness_step=float(step0),
            min_state_step=state_step / 2**levels,
            min_input_step=0.5 / 4,
            coordinates=Coordinates(MATRIX, INVERSE),
        ),
        training={"eta": None, "gamma": None, "seed": None, "iterations": 0, "method": "hand-written"},
        claims={"L_z": zb.used, "L_V": zb.used / 4, "L_K": kb.used},
    )
    if weights:  # the relation's faces first: measured weights see no gain in halving a cell far wider than R
        doc = json.loads(Path(manifest).read_text())
        doc["grid"]["split_weights"] = list(SPLIT_WEIGHTS)
        write_json_atomic(Path(manifest), doc)
    return model, manifest


def sample(model: str | Path, manifest: str | Path, count: int = 1_000_000, seed: int = 0) -> dict:
    """Claim 3 sampled in float64 on a certificate built here: ``count`` points of R (xi uniform in R's
    box, a third of each coordinate pushed onto its faces; th, w uniform in X_hat) with random source
    inputs (a fifth on Uh's faces); counts the points in R, those whose source successor stays in X_hat,
    and those of them whose successor pair leaves X, the epsilon-band or R (a violation)."""
    from cases.system import closed_loop_step
    from certifier.load import load
    from certifier.problem import plan

    loaded = load(model, manifest)
    p = plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), True)
    fr, t, s = p.refine.frame, p.target, p.source
    rng = np.random.default_rng(seed)
    half = np.array([1 / 4096, 1 / 32, 1 / 256, 1 / 8])
    w = rng.uniform(-1, 1, (count, 4))
    w = np.where(rng.random((count, 4)) < 0.3, np.sign(w), w)
    v = np.c_[rng.uniform(s.states.low, s.states.high, (count, 2)), w * half] @ fr.P.T
    x, xh = v[:, :4], v[:, 4:]
    uh = rng.uniform(-1, 1, (count, 1))
    uh = np.where(rng.random((count, 1)) < 0.2, np.sign(uh), uh)
    k, y, yh = closed_loop_step(t, s, p.interface, x, xh, uh)
    in_r = np.all((x >= t.states.low) & (x <= t.states.high), 1) & (p.zval(x, xh) >= 0)
    in_r &= np.max(np.abs(x[:, :2] - xh), 1) <= p.eps
    rows = in_r & np.all((yh >= s.states.low) & (yh <= s.states.high), 1)
    zy = p.zval(y, yh)
    ok = np.all((y >= t.states.low) & (y <= t.states.high), 1) & (np.max(np.abs(y[:, :2] - yh), 1) <= p.eps)
    ok &= zy >= 0
    return {
        "in_R": int(in_r.sum()),
        "checked": int(rows.sum()),
        "violations": int((rows & ~ok).sum()),
        "min_z_successor": float(zy[rows].min()) if rows.any() else None,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(HERE / "double-pendulum"))
    ap.add_argument("--half-box", type=float, default=0.1)
    ap.add_argument("--initial", type=float, default=0.01)
    ap.add_argument("--sample", type=int, default=0, metavar="N", help="then sample claim 3 at N points of R")
    args = ap.parse_args()
    paths = build(args.out, half_box=args.half_box, initial=args.initial)
    for path in paths:
        print(path)
    if args.sample:
        print(sample(*paths, count=args.sample))
