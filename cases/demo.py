"""The demo pair: a one-tank simulator (source) and a two-tank plant (target). Nonlinear, 3-D in all.

Source (the simulator), level hh in Xh = [0.4, 1.0], pump flow uh in Uh = [0.1, 0.9], tau = 0.1:

    hh' = hh + tau (uh - A_HAT sqrt(hh))                  (Torricelli outflow, A_HAT = 0.5)

Target (the plant), levels (h1, h2) in X = [0.25, 1.15] x [0, 0.8], reversible pump u in [-1, 1]:

    h1' = h1 + tau (B u - A1 sqrt(h1) - K12 (h1 - h2))     (other outlet, stronger pump, a side pipe)
    h2' = h2 + tau (K12 (h1 - h2) - A2 h2)                  (a balance tank the simulator leaves out)

with B = 5, A1 = 0.6, K12 = 2, A2 = 2. Output: the level of the main tank, y = h1 and yh = hh.
Initial sets: Xh0 = [0.5, 0.8], X0 = [0.4, 0.9] x [0.2, 0.5]. Default epsilon = 0.05.

Why a relation exists. With e = h1 - hh, the interface (``interface`` below)

    u = (uh - A_HAT sqrt(hh) + A1 sqrt(h1) + K12 (h1 - h2) - e / tau) / B

cancels the mismatch and gives e' = 0 (deadbeat). On T (|e| <= eps plus a cell) it never clamps: the
bracket lies between 0.1 - 0.5 + 0.6 sqrt(0.25) - 2 * 0.55 - 0.6 = -1.8 and
0.9 - 0.5 sqrt(0.4) + 0.6 sqrt(1.15) + 2 * 1.15 + 0.6 = 4.13, inside B U = [-5, 5]. So R = T is
invariant as far as the tracked level goes, with the whole of epsilon to spare for the cells' radii.
The balance tank cannot be steered but is stable (h2' = 0.6 h2 + 0.2 h1 moves towards h1 / 2): at
the top of its interval a cell centre moves down by about 0.1, at the bottom up by at least
0.2 * 0.3 - 0.4 * 0.005 = 0.058, more than the successor radius, so target successors stay in X.
The error direction is actuated directly, the loop contracts in one step and n + nh = 3: the three
properties docs/certifiable-cases.md asks of a pair certifiable on a grid.
``tests/test_cases.py`` runs check C3 with this interface on the default grid (it passes, also with
L_K inflated threefold, as a trained network's bound will be).

Constants (infinity norm, largest absolute Jacobian row sum on the boxes). Target: the h1 row is
(|1 - tau (A1 / (2 sqrt h1) + K12)|, tau K12), largest at h1 = 1.15: 1 - 0.1 * 0.2797 = 0.97203; the
h2 row is (tau K12, |1 - tau (K12 + A2)|) = 0.2 + 0.6 = 0.8. L_x = 0.9721, L_u = tau B = 0.5, L_h = 1.
Source: 1 - tau A_HAT / (2 sqrt hh) <= 1 - 0.025 = 0.975 (at hh = 1), L_x = 0.975, L_u = 0.1, L_h = 1.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1
A_HAT = 0.5
A1 = 0.6
K12 = 2.0
A2 = 2.0
B = 5.0

CONSTANTS = {"sound": {"target": Lipschitz(0.9721, 0.5, 1.0), "source": Lipschitz(0.975, 0.1, 1.0)}}


def target_step(x, u, xp):
    h1, h2 = x[:, 0], x[:, 1]
    flow = K12 * (h1 - h2)
    return xp.stack(
        [
            h1 + TAU * (B * u[:, 0] - A1 * xp.sqrt(h1) - flow),
            h2 + TAU * (flow - A2 * h2),
        ],
        axis=-1,
    )


def source_step(x, u, xp):
    hh = x[:, 0]
    return (hh + TAU * (u[:, 0] - A_HAT * xp.sqrt(hh)))[:, None]


def source_controller(x, xp):
    """A level controller for the simulator: hold the level at 0.7 (outflow feed-forward plus P)."""
    return xp.clip(A_HAT * xp.sqrt(x[:, 0:1]) - 2.0 * (x[:, 0:1] - 0.7), 0.1, 0.9)


def interface(x, xh, uh, xp):
    """The exact-cancellation interface of the docstring (not a ReLU network: a reference)."""
    h1, h2, hh = x[:, 0], x[:, 1], xh[:, 0]
    e = h1 - hh
    u = (uh[:, 0] - A_HAT * xp.sqrt(hh) + A1 * xp.sqrt(h1) + K12 * (h1 - h2) - e / TAU) / B
    return xp.clip(u, -1.0, 1.0)[:, None]


def make(constants: str = "sound") -> Pair:
    consts = CONSTANTS[constants]
    target = System(
        name="two-tank",
        states=Box([0.25, 0.0], [1.15, 0.8]),
        initial=Box([0.4, 0.2], [0.9, 0.5]),
        inputs=Box([-1.0], [1.0]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=consts["target"],
        output_dim=1,
        state_names=("h1", "h2"),
        input_names=("u",),
    )
    source = System(
        name="one-tank",
        states=Box([0.4], [1.0]),
        initial=Box([0.5], [0.8]),
        inputs=Box([0.1], [0.9]),
        step_fn=source_step,
        output_fn=projection((0,)),
        lipschitz=consts["source"],
        output_dim=1,
        state_names=("hh",),
        input_names=("uh",),
    )
    return Pair(
        name="demo",
        source=source,
        target=target,
        source_controller=source_controller,
        defaults={
            "epsilon": 0.05,
            "eta": 0.05,
            "gamma": 0.02,
            "state_step": 0.01,
            "input_step": 0.01,
            "initial_step": 0.01,
        },
        constants=constants,
        constant_sets=tuple(CONSTANTS),
        source_file=__file__,
    )
