"""The network Lipschitz bounds are sound upper bounds in the infinity norm (spec: "Bounds")."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from certifier.bounds import lipschitz_bounds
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
