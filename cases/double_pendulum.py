"""The paper's double inverted pendulum (target) and inverted pendulum (source), appendix
"Experiment Settings: Double Pendulum".

Target, x = (th1, w1, th2, w2) in [-0.5, 0.5]^4, u in [-1, 1]^2, output (th1, w1):

    th1' = th1 + tau w1
    w1'  = w1 + tau (g sin th1 - sin(th1 - th2) w1^2) + 30 tau u1
    th2' = th2 + tau w2
    w2'  = w2 + tau (g sin th2 + sin(th1 - th2) w2^2) + 39 tau u2

Source, xh = (th, w) in [-0.5, 0.5]^2, uh in [-1, 1], output (th, w):

    th' = th + tau w        w' = w + tau g sin th + 9.1 tau uh

g = 9.8. X0 = X and Xh0 = Xh. The paper gives tau = 0.01 for the source only; we use tau = 0.01 for
both, since its Lipschitz constants (L_u = 0.39 = 39 tau) only fit the target with tau = 0.01.

Declared infinity-norm constants (largest absolute Jacobian row sum on the box):

* Target L_x, ``paper`` set: 1.098 (as published, equal to the source's). It is wrong. The w1 row is
  (tau (g cos th1 - c w1^2), |1 - 2 tau s w1|, tau c w1^2, 0) with s = sin(th1 - th2), c = cos(th1 - th2);
  since g cos th1 > c w1^2 on the box its sum is tau g cos th1 + |1 - 2 tau s w1|. With th1 = t,
  th2 = -0.5, w1 = 0.5 this is 1 + 0.098 cos t + 0.01 sin(0.5 + t), largest near t = 0.09:
  1.10317 > 1.098. The w2 row is symmetric.
* Target L_x, ``sound`` set: 1.1032 (the above, rounded up; checked on a dense grid by the tests).
* Target L_u = 0.39 (the w2 row), L_h = 1 (a projection).
* Source L_x = 1.098 (the w row: 1 + tau g |cos th|), L_u = 0.091, L_h = 1: the published values hold.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.01
G = 9.8

CONSTANTS = {
    "sound": {"target": Lipschitz(1.1032, 0.39, 1.0), "source": Lipschitz(1.098, 0.091, 1.0)},
    "paper": {"target": Lipschitz(1.098, 0.39, 1.0), "source": Lipschitz(1.098, 0.091, 1.0)},
}


def target_step(x, u, xp):
    th1, w1, th2, w2 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    s = xp.sin(th1 - th2)
    return xp.stack(
        [
            th1 + TAU * w1,
            w1 + TAU * (G * xp.sin(th1) - s * w1**2) + TAU * 30.0 * u[:, 0],
            th2 + TAU * w2,
            w2 + TAU * (G * xp.sin(th2) + s * w2**2) + TAU * 39.0 * u[:, 1],
        ],
        axis=-1,
    )


def source_step(x, u, xp):
    th, w = x[:, 0], x[:, 1]
    return xp.stack([th + TAU * w, w + TAU * (G * xp.sin(th) + 9.1 * u[:, 0])], axis=-1)


def source_controller(x, xp):
    """A linear state feedback that keeps the source pendulum upright (closed loop stable)."""
    u = -(2.0 * x[:, 0] + 0.5 * x[:, 1])
    return xp.clip(u, -1.0, 1.0)[:, None]


def make(constants: str = "sound") -> Pair:
    consts = CONSTANTS[constants]
    target = System(
        name="double-inverted-pendulum",
        states=Box([-0.5] * 4, [0.5] * 4),
        initial=Box([-0.5] * 4, [0.5] * 4),
        inputs=Box([-1.0, -1.0], [1.0, 1.0]),
        step_fn=target_step,
        output_fn=projection((0, 1)),
        lipschitz=consts["target"],
        output_dim=2,
        state_names=("th1", "w1", "th2", "w2"),
        input_names=("u1", "u2"),
    )
    source = System(
        name="inverted-pendulum",
        states=Box([-0.5, -0.5], [0.5, 0.5]),
        initial=Box([-0.5, -0.5], [0.5, 0.5]),
        inputs=Box([-1.0], [1.0]),
        step_fn=source_step,
        output_fn=projection((0, 1)),
        lipschitz=consts["source"],
        output_dim=2,
        state_names=("th", "w"),
        input_names=("uh",),
    )
    return Pair(
        name="double-pendulum",
        source=source,
        target=target,
        source_controller=source_controller,
        # The paper's settings (section "Double Pendulum").
        defaults={
            "epsilon": 0.05,
            "eta": 0.1,
            "gamma": 0.02,
            "state_step": 0.015,
            "input_step": 0.0005,
            "initial_step": 0.015,
        },
        constants=constants,
        constant_sets=tuple(CONSTANTS),
        source_file=__file__,
    )
