"""Pair A (issue 18): a double integrator (source) and a cart with drag and a mis-calibrated actuator.

Source, position and velocity (ph, vh) in Xh = [-0.5, 0.5]^2, input uh in Uh = [-1, 1], tau = 0.1:

    ph' = ph + tau vh,        vh' = vh + tau uh

Target, (p, v) in X = [-0.7, 0.7] x [-1.5, 1.5], u in U = [-8, 8]:

    p' = p + tau v,           v' = v + tau (1.2 u - 0.3 v)

Output: the position, y = p and yh = ph. Initial sets X0 = Xh0 = [-0.25, 0.25]^2. epsilon = 0.1.

Why a relation exists. With e = p - ph, e_w = v - vh and s = e + tau e_w, the linear interface
u = (uh + 0.3 v - 50 e - 15 e_w) / 1.2 gives e' = s, e_w' = -5 s and s' = 0.5 s, so
R = {|e| <= 0.1, |s| <= 0.05, |e_w| <= 0.5} is invariant with room, and |u| <= 7.4 on R
(the Girard-Pappas guess of trainer/guess.py is this interface and this relation).

Constants (infinity norm, largest absolute Jacobian row sum): target p row 1 + tau = 1.1, v row
1 - 0.3 tau = 0.97: L_x = 1.1, L_u = 1.2 tau = 0.12; source L_x = 1.1, L_u = tau = 0.1; L_h = 1.

Train and certify: nsr-train examples/pair_a.py --out out/pair_a, then nsr-certify out/pair_a/model.onnx
out/pair_a/manifest.json (``defaults`` below are the settings nsr-train uses: the certificate claims the
smaller boxes Xh = [-0.25, 0.25]^2 and X = [-0.4, 0.4] x [-0.85, 0.85]).
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1


def target_step(x, u, xp):
    p, v = x[:, 0], x[:, 1]
    return xp.stack([p + TAU * v, v + TAU * (1.2 * u[:, 0] - 0.3 * v)], axis=-1)


def source_step(x, u, xp):
    p, v = x[:, 0], x[:, 1]
    return xp.stack([p + TAU * v, v + TAU * u[:, 0]], axis=-1)


def source_controller(x, xp):
    """Bring the double integrator to rest at 0 (PD, within Uh)."""
    return xp.clip(-(1.0 * x[:, 0:1] + 1.5 * x[:, 1:2]), -1.0, 1.0)


def make(constants: str = "sound") -> Pair:
    target = System(
        name="cart",
        states=Box([-0.7, -1.5], [0.7, 1.5]),
        initial=Box([-0.25, -0.25], [0.25, 0.25]),
        inputs=Box([-8.0], [8.0]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=Lipschitz(1.1, 0.12, 1.0),
        output_dim=1,
        state_names=("p", "v"),
        input_names=("u",),
    )
    source = System(
        name="double-integrator",
        states=Box([-0.5, -0.5], [0.5, 0.5]),
        initial=Box([-0.25, -0.25], [0.25, 0.25]),
        inputs=Box([-1.0], [1.0]),
        step_fn=source_step,
        output_fn=projection((0,)),
        lipschitz=Lipschitz(1.1, 0.1, 1.0),
        output_dim=1,
        state_names=("ph", "vh"),
        input_names=("uh",),
    )
    return Pair(
        name="pair-a",
        source=source,
        target=target,
        source_controller=source_controller,
        defaults={
            "epsilon": 0.1,
            "state_step": 0.05,
            "input_step": 0.1,
            "initial_step": 0.05,
            "min_state_step": 0.05 / 16,
            "min_input_step": 0.1 / 16,
            # The certified boxes (the whole Xh is out of reach on 2 cores): Xh = [-0.25, 0.25]^2, and X
            # with the relation's room around it (|e| <= 0.1, |e_w| <= 0.5, plus the successors).
            "source_box": [[-0.25, 0.25], [-0.25, 0.25]],
            "target_box": [[-0.4, 0.4], [-0.85, 0.85]],
            "max_minutes": 20.0,
        },
        source_file=__file__,
    )
