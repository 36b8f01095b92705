"""The paper's vehicle pair (appendix "Experiment Settings: Vehicle"), exactly as published.

Target: the 5-D kinematic car x = (x1, x2, delta, v, psi), tau = 0.1,

    x1' = x1 + tau v sin(psi)     x2' = x2 + tau v cos(psi)
    delta' = delta + tau u1       v' = v + tau u2       psi' = psi + tau v tan(delta)

output y = (x1, x2). Source: the 3-D car xh = (xh1, xh2, xh3),

    xh1' = xh1 + tau sin(xh3)     xh2' = xh2 + tau cos(xh3)     xh3' = xh3 + tau u

output yh = (xh1, xh2). Boxes: Xh = [-2,3] x [0,8] x [-1,1], Xh0 = [-2,-1] x [0,2] x [-1,1],
Uh = [-0.5, 0.5], X = Xh x [-1,1]^2, X0 = Xh0 x [-1,1]^2, U = [-1,1]^2.

Declared infinity-norm constants. The infinity norm of the Jacobian is its largest absolute row sum;
on a convex domain its supremum is a Lipschitz constant in the infinity norm.

* Target L_x, ``paper`` set: 1.1, as published. It is wrong: the psi row of the Jacobian is
  (0, 0, tau v sec^2(delta), tau tan(delta), 1), whose absolute sum reaches
  1 + 0.1 (tan 1 + sec^2 1) = 1.49829... at |delta| = |v| = 1. ``nsr-audit vehicle --constants paper``
  finds a pair of points proving it.
* Target L_x, ``sound`` set: 1.4983 (the row above, rounded up; the x1, x2 rows reach at most
  1 + 0.1 max(|sin psi| + |cos psi|) = 1 + 0.1 sqrt 2, the delta and v rows 1).
* Target L_u = 0.1 (the delta and v rows, tau each), L_h = 1 (a projection).
* Source L_x = 1.1 (the xh1 row: 1 + tau |cos xh3|), L_u = 0.1, L_h = 1: the published values hold.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1
SOURCE_STATES = Box([-2.0, 0.0, -1.0], [3.0, 8.0, 1.0])
SOURCE_INITIAL = Box([-2.0, 0.0, -1.0], [-1.0, 2.0, 1.0])
SOURCE_INPUTS = Box([-0.5], [0.5])
TARGET_STATES = Box([-2.0, 0.0, -1.0, -1.0, -1.0], [3.0, 8.0, 1.0, 1.0, 1.0])
TARGET_INITIAL = Box([-2.0, 0.0, -1.0, -1.0, -1.0], [-1.0, 2.0, 1.0, 1.0, 1.0])
TARGET_INPUTS = Box([-1.0, -1.0], [1.0, 1.0])

CONSTANTS = {
    "sound": {"target": Lipschitz(1.4983, 0.1, 1.0), "source": Lipschitz(1.1, 0.1, 1.0)},
    "paper": {"target": Lipschitz(1.1, 0.1, 1.0), "source": Lipschitz(1.1, 0.1, 1.0)},
}


def target_step(x, u, xp):
    x1, x2, de, v, psi = x[:, 0], x[:, 1], x[:, 2], x[:, 3], x[:, 4]
    return xp.stack(
        [
            x1 + TAU * v * xp.sin(psi),
            x2 + TAU * v * xp.cos(psi),
            de + TAU * u[:, 0],
            v + TAU * u[:, 1],
            psi + TAU * v * xp.tan(de),
        ],
        axis=-1,
    )


def source_step(x, u, xp):
    x1, x2, th = x[:, 0], x[:, 1], x[:, 2]
    return xp.stack(
        [x1 + TAU * xp.sin(th), x2 + TAU * xp.cos(th), th + TAU * u[:, 0]],
        axis=-1,
    )


def source_controller(x, xp):
    """Steer the source car towards the lane xh1 = 0.5 while it drives up the domain."""
    u = -0.5 * x[:, 2] - 0.3 * (x[:, 0] - 0.5)
    return xp.clip(u, -0.5, 0.5)[:, None]


def make(constants: str = "sound") -> Pair:
    consts = CONSTANTS[constants]
    target = System(
        name="car5",
        states=TARGET_STATES,
        initial=TARGET_INITIAL,
        inputs=TARGET_INPUTS,
        step_fn=target_step,
        output_fn=projection((0, 1)),
        lipschitz=consts["target"],
        output_dim=2,
        state_names=("x1", "x2", "delta", "v", "psi"),
        input_names=("u1", "u2"),
    )
    source = System(
        name="car3",
        states=SOURCE_STATES,
        initial=SOURCE_INITIAL,
        inputs=SOURCE_INPUTS,
        step_fn=source_step,
        output_fn=projection((0, 1)),
        lipschitz=consts["source"],
        output_dim=2,
        state_names=("xh1", "xh2", "xh3"),
        input_names=("uh",),
    )
    return Pair(
        name="vehicle",
        source=source,
        target=target,
        source_controller=source_controller,
        # The paper's settings: eta, gamma, e, e_hat, epsilon (section "Vehicle").
        defaults={
            "epsilon": 0.02,
            "eta": 0.3,
            "gamma": 0.016,
            "state_step": 0.002,
            "input_step": 0.0005,
            "initial_step": 0.002,
        },
        constants=constants,
        constant_sets=tuple(CONSTANTS),
        source_file=__file__,
    )
