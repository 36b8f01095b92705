"""The network Lipschitz bounds are sound upper bounds in the infinity norm (spec: "Bounds")."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from certifier.bounds.lipschitz import lipschitz_bounds
from formats.network import mlp


def test_each_bound_covers_a_row_of_ones():
    """One layer W = (1, ..., 1): the infinity-norm constant is n, attained along (1, ..., 1).
    (c) needs its sqrt(n_in) factor: the spectral norm alone is sqrt(n)."""
    n = 9
    b = lipschitz_bounds(mlp([(np.ones((1, n)), np.zeros(1))], ("x",)))
    assert b.row_sum_product >= n and b.abs_product >= n and b.spectral >= n
    assert b.used >= n and b.used <= n * (1 + 1e-8)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), depth=st.integers(1, 4), width=st.integers(1, 12), n_in=st.integers(1, 6))
def test_bounds_dominate_observed_ratios_and_b_is_never_above_a(seed, depth, width, n_in):
    rng = np.random.default_rng(seed)
    sizes = [n_in] + [width] * (depth - 1) + [2]
    net = mlp([(rng.normal(size=(o, i)), rng.normal(size=o)) for i, o in zip(sizes[:-1], sizes[1:])], ("x",))
    b = lipschitz_bounds(net)
    assert b.abs_product <= b.row_sum_product * (1 + 1e-12)
    x = rng.normal(size=(2000, n_in))
    d = rng.choice([-1.0, 1.0], size=x.shape) * 1e-4  # sign-vector steps: where the inf-norm ratio peaks
    far = rng.normal(size=x.shape)
    for y in (x + d, far):
        ratio = np.max(np.abs(net.forward(x) - net.forward(y)), axis=1) / np.max(np.abs(x - y), axis=1)
        assert ratio.max() <= b.used * (1 + 1e-6)


def test_interval_bounds_enclose_dense_samples_on_random_networks():
    """Network.interval (per layer: |W| split into signs via centre-radius, ReLU and clamp monotone,
    rounded outward) encloses every sampled output, box by box and for a batch of boxes at once."""
    from formats.network import mlp

    rng = np.random.default_rng(7)
    for trial in range(20):
        n = int(rng.integers(1, 5))
        sizes = [n, *rng.integers(1, 12, size=int(rng.integers(1, 4))).tolist(), int(rng.integers(1, 3))]
        net = mlp(
            [(rng.normal(size=(o, i)) * 2, rng.normal(size=o)) for i, o in zip(sizes[:-1], sizes[1:])],
            tuple(f"v{i}" for i in range(n)),
            clamp=(-np.ones(sizes[-1]), np.ones(sizes[-1])) if trial % 2 else None,
        )
        lo = rng.uniform(-2, 1, size=(8, n))
        hi = lo + rng.uniform(0, 1.5, size=(8, n))
        blo, bhi = net.interval(lo, hi)  # all eight boxes at once
        for b in range(8):
            pts = rng.uniform(lo[b], hi[b], size=(2000, n))
            corners = np.array(np.meshgrid(*zip(lo[b], hi[b]))).reshape(n, -1).T
            out = net.forward(np.concatenate([pts, corners]))
            one_lo, one_hi = net.interval(lo[b], hi[b])
            assert np.all(out >= one_lo) and np.all(out <= one_hi)
            assert np.all(out >= blo[b]) and np.all(out <= bhi[b])  # batched: other rounding, still enclosing
