"""Sim-to-real pendulum: the paper's inverted pendulum (source) and a heavier, damped, weaker real one.

Source (the paper's inverted pendulum at tau = 0.1), angle and rate (th_h, om_h) in Xh = [-0.5, 0.5]^2
(certificates may narrow it: examples/pendulum uses [-0.25, 0.25]^2), input uh in Uh = [-1, 1]:

    th_h' = th_h + tau om_h,    om_h' = om_h + tau (G sin th_h + 9.1 uh)

Target (the real pendulum: longer pole g / 1.1, viscous damping 0.3, actuator gain 7 with |u| <= 3),
(th, om) in X = [-0.6, 0.6] x [-1.5, 1.5] (room for the relation around Xh: eps in the angle, 0.75 in
the rate, plus the successors; examples/pendulum uses [-0.35, 0.35] x [-1.2, 1.2]):

    th' = th + tau om,          om' = om + tau ((G / 1.1) sin th - 0.3 om + 7 u)

Output: the angle, y = th and yh = th_h. Initial sets X0 = Xh0 = [-0.2, 0.2]^2. epsilon = 0.05.

Why a relation exists. In error coordinates e = th - th_h, e_w = om - om_h and s = e + tau e_w, the angles
move identically, so e' = s exactly. The interface (``reference_networks``: linear, with sin v ~ v)

    u = (D - (G / 1.1) th + 0.3 om + G th_h + 9.1 uh) / 7,    D = ((LAMBDA - 1) s - tau e_w) / tau^2

makes s' = LAMBDA s + tau^2 r with r = (G / 1.1)(sin th - th) - G (sin th_h - th_h), |r| <= 0.45 on the
boxes (|sin v - v| <= |v|^3 / 6). With LAMBDA = 0.5 the box R = {|e| <= eps, |s| <= eps / 2} is
invariant: |e'| = |s| <= eps / 2 and |s'| <= eps / 4 + 0.0045. R bounds e_w by (eps / 2 + eps) / tau = 0.75,
so on R (D = -50 e - 15 e_w = -50 (s + 0.2 e_w)) |D| <= 50 (eps / 2 + 0.2 * 0.75) = 8.75 and |u| <= (8.75 + 9.8 eps + 0.89 * 0.55 + 0.3 * 1.25 + 9.1) / 7 = 2.74 < 3:
the clamp never acts on R. The relation network is exact: z = min(eps - |e|, eps / 2 - |s|).

Why a grid cannot certify it (issue 9): with Lipschitz radii the target successor box has radius
L_x r + L_u kappa with kappa ~ L_K r = 22.5 r, so the interface's cancellation is charged in full twice;
check (d) then needs r ~ 1e-4 in four state dimensions. Bounding the successors through the closed loop
(``certifier.successors``: affine arithmetic over the leaf, K's linear relaxation, this file's own
``step``) keeps the cancellation, and adaptive cells certify the pair (examples/pendulum).

Constants (infinity norm, largest absolute Jacobian row sum on the boxes). Target: the th row
1 + tau = 1.1, the om row tau (G / 1.1) + (1 - 0.3 tau) = 0.89091 + 0.97 = 1.86091: L_x = 1.861, L_u =
7 tau = 0.7, L_h = 1. Source: the om row tau G + 1 = 1.98: L_x = 1.98, L_u = 0.91, L_h = 1.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

TAU = 0.1
G = 9.8
G_TARGET = G / 1.1
DAMPING = 0.3
GAIN = 7.0
GAIN_HAT = 9.1
U_MAX = 3.0
LAMBDA = 0.5  # the interface's contraction of s = e + tau e_w per step
EPSILON = 0.05

CONSTANTS = {"sound": {"target": Lipschitz(1.861, 0.7, 1.0), "source": Lipschitz(1.98, 0.91, 1.0)}}


def target_step(x, u, xp):
    th, om = x[:, 0], x[:, 1]
    return xp.stack([th + TAU * om, om + TAU * (G_TARGET * xp.sin(th) - DAMPING * om + GAIN * u[:, 0])], axis=-1)


def source_step(x, u, xp):
    th, om = x[:, 0], x[:, 1]
    return xp.stack([th + TAU * om, om + TAU * (G * xp.sin(th) + GAIN_HAT * u[:, 0])], axis=-1)


def source_controller(x, xp):
    """Keep the source pendulum upright (PD on angle and rate, within Uh)."""
    return xp.clip(-(2.0 * x[:, 0:1] + 0.5 * x[:, 1:2]), -1.0, 1.0)


def interface_gains(lam: float = LAMBDA) -> tuple[list[float], float]:
    """K's coefficients on (th, om, th_h, om_h, uh) (see the module doc) and its bias (0)."""
    a = (lam - 1.0) / TAU**2  # D = a s - e_w / tau = a e + (a tau - 1 / tau) e_w
    ce = a
    cw = a * TAU - 1.0 / TAU
    th = (ce - G_TARGET) / GAIN
    om = (cw + DAMPING) / GAIN
    thh = (-ce + G) / GAIN
    omh = -cw / GAIN
    return [th, om, thh, omh, GAIN_HAT / GAIN], 0.0


def reference_networks(*, lam: float = LAMBDA, eps: float = EPSILON, k_scale: float = 1.0, z_half: float = 0.5):
    """The hand-written relation and interface as exact ReLU networks.

    z(th, om, th_h, om_h) = min(eps - |e|, eps z_half - |s|) (ReLU layers [e, -e, s, -s], then
    [a, -a, a - b], then a - relu(a - b) = min(a, b)); K = clamp_[-3, 3](gains . v). The keywords plant
    bugs for the tests: ``k_scale`` scales K's gains (``k_scale != 1`` no longer cancels the mismatch),
    ``z_half`` widens the relation's s face (a relation that is not invariant)."""
    import numpy as np

    from formats.network import mlp

    e = [1.0, 0.0, -1.0, 0.0]
    s = [1.0, TAU, -1.0, -TAU]
    W1 = np.array([e, [-v for v in e], s, [-v for v in s]])
    # a = eps - h0 - h1, b = eps z_half - h2 - h3; layer 2: relu(a), relu(-a), relu(a - b).
    A = np.array([-1.0, -1.0, 0.0, 0.0])
    B = np.array([0.0, 0.0, -1.0, -1.0])
    W2 = np.array([A, -A, A - B])
    b2 = np.array([eps, -eps, eps - eps * z_half])
    W3 = np.array([[1.0, -1.0, -1.0]])
    z = mlp([(W1, np.zeros(4)), (W2, b2), (W3, np.zeros(1))], ("x", "x_hat"))
    gains, bias = interface_gains(lam)
    k = mlp(
        [(k_scale * np.array([gains]), np.array([bias]))],
        ("x", "x_hat", "u_hat"),
        clamp=(np.array([-U_MAX]), np.array([U_MAX])),
    )
    return z, k


def make(constants: str = "sound") -> Pair:
    consts = CONSTANTS[constants]
    target = System(
        name="real-pendulum",
        states=Box([-0.6, -1.5], [0.6, 1.5]),
        initial=Box([-0.2, -0.2], [0.2, 0.2]),
        inputs=Box([-U_MAX], [U_MAX]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=consts["target"],
        output_dim=1,
        state_names=("th", "om"),
        input_names=("u",),
    )
    source = System(
        name="inverted-pendulum",
        states=Box([-0.5, -0.5], [0.5, 0.5]),
        initial=Box([-0.2, -0.2], [0.2, 0.2]),
        inputs=Box([-1.0], [1.0]),
        step_fn=source_step,
        output_fn=projection((0,)),
        lipschitz=consts["source"],
        output_dim=1,
        state_names=("th_h", "om_h"),
        input_names=("uh",),
    )
    return Pair(
        name="pendulum",
        source=source,
        target=target,
        source_controller=source_controller,
        defaults={
            "epsilon": EPSILON,
            "eta": 0.05,
            "gamma": 0.02,
            "state_step": 0.05,
            "input_step": 0.1,
            "initial_step": 0.02,
            "min_state_step": 0.05 / 16,
            "min_input_step": 0.1 / 16,
        },
        constants=constants,
        constant_sets=tuple(CONSTANTS),
        source_file=__file__,
    )
