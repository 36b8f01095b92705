"""A linear pair whose relation and interface are exact ReLU networks, written down by hand.

It exists to test the certifier independently of any training.

Source (1-D): xh' = 0.95 xh + 0.1 uh, Xh = [-1, 1], Xh0 = [-0.5, 0.5], Uh = [-0.5, 0.5], output xh.
Target (2-D): p' = 0.9 p + 0.5 q + 0.2 u,  q' = 0.1 p + 0.7 q,  X = [-1.2, 1.2] x [-1, 1],
X0 = [-0.6, 0.6] x [-0.5, 0.5], U = [-2.8, 2.8], output p. The hidden mode q is stable but feeds p
strongly, so the interface must cancel it, and it can only do so while |q| is small enough for u to stay
inside U.

Why a relation exists (epsilon = 0.1): with e = p - xh, the interface

    u = K(p, q, xh, uh) = clamp_U(-4.5 p - 2.5 q + 4.75 xh + 0.5 uh)

gives e' = 0 whenever it does not clamp. On R = {|e| <= eps, |q| <= 0.7} it never clamps:
|0.2 u| <= 0.9 |e| + 0.05 |xh| + 0.5 |q| + 0.1 |uh| <= 0.09 + 0.05 + 0.35 + 0.05 = 0.54 < 0.56.
R is invariant: |q'| <= 0.1 * 1.1 + 0.7 * 0.7 = 0.6 < 0.7, and e' = 0. The relation network is
z(p, q, xh) = 0.7 - |q| = 0.7 - relu(q) - relu(-q), which is exact. Where |q| approaches 1 the interface
clamps and the error grows past epsilon: a relation network that ignores q is wrong, and the tests
plant exactly that bug.

Constants (infinity norm, exact): target L_x = 1.4 (the p row: 0.9 + 0.5), L_u = 0.2, L_h = 1; source
L_x = 0.95, L_u = 0.1, L_h = 1.
"""

from __future__ import annotations

from cases.system import Box, Lipschitz, Pair, System, projection

A = ((0.9, 0.5), (0.1, 0.7))
B = (0.2, 0.0)
A_HAT = 0.95
B_HAT = 0.1

CONSTANTS = {"sound": {"target": Lipschitz(1.4, 0.2, 1.0), "source": Lipschitz(0.95, 0.1, 1.0)}}


def target_step(x, u, xp):
    p, q = x[:, 0], x[:, 1]
    return xp.stack(
        [A[0][0] * p + A[0][1] * q + B[0] * u[:, 0], A[1][0] * p + A[1][1] * q + B[1] * u[:, 0]],
        axis=-1,
    )


def source_step(x, u, xp):
    return A_HAT * x + B_HAT * u


def source_controller(x, xp):
    """Drive the source towards 0.5 and back (a slow proportional controller)."""
    return xp.clip(-0.5 * (x[:, 0:1] - 0.5), -0.5, 0.5)


def make(constants: str = "sound") -> Pair:
    consts = CONSTANTS[constants]
    target = System(
        name="linear-2d",
        states=Box([-1.2, -1.0], [1.2, 1.0]),
        initial=Box([-0.6, -0.5], [0.6, 0.5]),
        inputs=Box([-2.8], [2.8]),
        step_fn=target_step,
        output_fn=projection((0,)),
        lipschitz=consts["target"],
        output_dim=1,
        state_names=("p", "q"),
        input_names=("u",),
    )
    source = System(
        name="linear-1d",
        states=Box([-1.0], [1.0]),
        initial=Box([-0.5], [0.5]),
        inputs=Box([-0.5], [0.5]),
        step_fn=source_step,
        output_fn=projection((0,)),
        lipschitz=consts["source"],
        output_dim=1,
        state_names=("xh",),
        input_names=("uh",),
    )
    return Pair(
        name="linear",
        source=source,
        target=target,
        source_controller=source_controller,
        defaults={
            "epsilon": 0.1,
            "eta": 0.05,
            "gamma": 0.05,
            "state_step": 0.02,
            "input_step": 0.02,
            "initial_step": 0.02,
        },
        constants=constants,
        constant_sets=tuple(CONSTANTS),
        source_file=__file__,
    )


def reference_networks(
    *,
    k_gain: float = 1.0,
    k_bias: float = 0.0,
    clamp: bool = True,
    clamp_to: float = 2.8,
    ignore_q: bool = False,
    slab: float | None = None,
    k_offset: float = 20.0,
    z_offset: float | None = None,
    k_spike: tuple[int, float, float, float] | None = None,
):
    """The hand-written relation and interface as exact ReLU networks (``formats.network.Network``).

    z(p, q, xh) = 0.7 - relu(q) - relu(-q); K = clamp_U(relu(G v + M) - M) with G the interface gain
    above and M = 20 (larger than |G v| on the boxes, so the ReLU is the identity there). The keyword
    arguments plant bugs for the tests: a wrong gain, a bias, no clamp or a clamp wider than U
    (``clamp_to``), a relation that ignores q,
    ``slab=q0``: the relation z = 0.005 - |q - q0|, a slab thinner than a grid cell, and large offsets
    that make the networks lose precision: ``k_offset`` (the M above; float32 loses about M 2**-24) and
    ``z_offset`` (z = 0.7 - relu(relu(q + M) - M) - relu(relu(-q + M) - M); float64 loses about M 2**-53),
    ``k_spike=(i, b, w, a)``: K plus a tent of height a and half-width w centred at input coordinate i = b
    (zero outside |v_i - b| < w: a certificate false only in a thin slab, e.g. between two cells).
    """
    import numpy as np

    from formats.network import mlp

    if ignore_q:  # z = 0.7 everywhere: R = T, wider than any invariant set
        z = mlp([(np.zeros((1, 3)), np.array([0.7]))], ("x", "x_hat"))
    elif slab is not None:
        z = mlp(
            [
                (np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.array([-slab, slab])),
                (np.array([[-1.0, -1.0]]), np.array([0.005])),
            ],
            ("x", "x_hat"),
        )
    elif z_offset is not None:  # relu(q + M) - M rounds q to float64's grid at M
        Mz = z_offset
        z = mlp(
            [
                (np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.array([Mz, Mz])),
                (np.eye(2), np.array([-Mz, -Mz])),
                (np.array([[-1.0, -1.0]]), np.array([0.7])),
            ],
            ("x", "x_hat"),
        )
    else:
        z = mlp(
            [(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros(2)), (np.array([[-1.0, -1.0]]), np.array([0.7]))],
            ("x", "x_hat"),
        )
    G = k_gain * np.array([[-4.5, -2.5, 4.75, 0.5]])
    M = k_offset
    W1, b1, W2 = G, np.array([M + k_bias]), np.array([[1.0]])
    if k_spike is not None:  # tent(v) = (relu(v - b + w) - 2 relu(v - b) + relu(v - b - w)) / w
        i, b, w, a = k_spike
        e = np.zeros((3, 4))
        e[:, i] = 1.0
        W1 = np.vstack([G, e])
        b1 = np.r_[M + k_bias, -b + w, -b, -b - w]
        W2 = np.array([[1.0, a / w, -2 * a / w, a / w]])
    k = mlp(
        [(W1, b1), (W2, np.array([-M]))],
        ("x", "x_hat", "u_hat"),
        clamp=(np.array([-clamp_to]), np.array([clamp_to])) if clamp else None,
    )
    return z, k
