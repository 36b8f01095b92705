"""A pair written as a user would, not tuned for nsr (issue 18's "pairs you have not seen"): a unit
mass-spring model (source) and a stiffer, damped real one with a weak actuator (target).

Source, position and velocity (ph, vh) in Xh = [-0.5, 0.5]^2, uh in [-1, 1], tau = 0.1:

    ph' = ph + tau vh,        vh' = vh + tau (-ph + uh)

Target, (p, v) in X = [-0.7, 0.7] x [-1.5, 1.5], u in [-10, 10]:

    p' = p + tau v,           v' = v + tau (-1.1 p - 0.25 v + 0.8 u)

Output the position; epsilon 0.1; X0 = Xh0 = [-0.25, 0.25]^2. Constants (infinity norm, largest
absolute Jacobian row sum): target p row 1 + tau = 1.1, v row 1.1 tau + 1 - 0.25 tau = 1.085: L_x 1.1,
L_u 0.8 tau = 0.08; source v row tau + 1 = 1.1: L_x 1.1, L_u 0.1; L_h 1.

The defaults are pair A's steps and source box with no target box (nsr-train chooses it from its
linear guess). ``nsr-train examples/pair_msd.py --out D``, then ``nsr-certify D/model.onnx
D/manifest.json``: docs/reproduction.md section 8.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1


def target_step(x, u, xp):
    p, v = x[:, 0], x[:, 1]
    return xp.stack([p + TAU * v, v + TAU * (-1.1 * p - 0.25 * v + 0.8 * u[:, 0])], axis=-1)


def source_step(x, u, xp):
    p, v = x[:, 0], x[:, 1]
    return xp.stack([p + TAU * v, v + TAU * (-p + u[:, 0])], axis=-1)


def source_controller(x, xp):
    return xp.clip(-(1.0 * x[:, 0:1] + 1.5 * x[:, 1:2]), -1.0, 1.0)


def make(constants: str = "sound") -> Pair:
    target = System(
        name="msd-real",
        states=Box([-0.7, -1.5], [0.7, 1.5]),
        initial=Box([-0.25, -0.25], [0.25, 0.25]),
        inputs=Box([-10.0], [10.0]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=Lipschitz(1.1, 0.08, 1.0),
        output_dim=1,
        state_names=("p", "v"),
        input_names=("u",),
    )
    source = System(
        name="msd-model",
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
        name="msd",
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
            "source_box": [[-0.25, 0.25], [-0.25, 0.25]],
            "max_minutes": 20.0,
        },
        source_file=__file__,
    )
