"""A pair written as a user would, not tuned for nsr (issue 18's "pairs you have not seen"): an
inverted-pendulum model (source) and a shorter, lightly damped real pendulum with a stronger motor.

Source (th_h, om_h) in Xh = [-0.5, 0.5]^2, uh in [-1, 1], tau = 0.1, G = 9.8:

    th_h' = th_h + tau om_h,    om_h' = om_h + tau (G sin th_h + 9.1 uh)

Target (th, om) in X = [-0.6, 0.6] x [-1.5, 1.5], u in [-3, 3]:

    th' = th + tau om,          om' = om + tau (1.2 G sin th - 0.1 om + 11 u)

Output the angle; epsilon 0.05; X0 = Xh0 = [-0.2, 0.2]^2. Constants (infinity norm): target om row
tau 1.2 G + 1 - 0.1 tau = 2.166, th row 1.1: L_x 2.166, L_u 11 tau = 1.1; source om row tau G + 1 =
1.98: L_x 1.98, L_u 0.91; L_h 1.

The defaults are the built-in pendulum's steps and source box with no target box (nsr-train chooses
it). ``nsr-train examples/pair_pendulum_b.py --out D``, then nsr-certify: docs/reproduction.md section 8.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1
G = 9.8


def target_step(x, u, xp):
    th, om = x[:, 0], x[:, 1]
    return xp.stack([th + TAU * om, om + TAU * (1.2 * G * xp.sin(th) - 0.1 * om + 11.0 * u[:, 0])], axis=-1)


def source_step(x, u, xp):
    th, om = x[:, 0], x[:, 1]
    return xp.stack([th + TAU * om, om + TAU * (G * xp.sin(th) + 9.1 * u[:, 0])], axis=-1)


def source_controller(x, xp):
    return xp.clip(-(2.0 * x[:, 0:1] + 0.5 * x[:, 1:2]), -1.0, 1.0)


def make(constants: str = "sound") -> Pair:
    target = System(
        name="pend-real",
        states=Box([-0.6, -1.5], [0.6, 1.5]),
        initial=Box([-0.2, -0.2], [0.2, 0.2]),
        inputs=Box([-3.0], [3.0]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=Lipschitz(2.166, 1.1, 1.0),
        output_dim=1,
        state_names=("th", "om"),
        input_names=("u",),
    )
    source = System(
        name="pend-model",
        states=Box([-0.5, -0.5], [0.5, 0.5]),
        initial=Box([-0.2, -0.2], [0.2, 0.2]),
        inputs=Box([-1.0], [1.0]),
        step_fn=source_step,
        output_fn=projection((0,)),
        lipschitz=Lipschitz(1.98, 0.91, 1.0),
        output_dim=1,
        state_names=("th_h", "om_h"),
        input_names=("uh",),
    )
    return Pair(
        name="pend2",
        source=source,
        target=target,
        source_controller=source_controller,
        defaults={
            "epsilon": 0.05,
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
