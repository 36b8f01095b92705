"""The paper's double pendulum in relation coordinates (issue 19 item 5; examples/build_double_pendulum.py).

The whole certificate takes minutes (docs/reproduction.md section 7 records the runs); here: the
hand-written relation network is the function the builder's docstring derives, its coordinates are
exact, sampled points of R keep the relation under the interface (and a planted interface does not),
and C3 on the roots through R's centre passes while the planted interface fails there.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

import build_double_pendulum as B  # noqa: E402


def _problem(paths):
    from certifier.bounds.lipschitz import lipschitz_bounds
    from certifier.load import load
    from certifier.problem import plan

    loaded = load(*paths)
    return plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), True)


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    return B.build(tmp_path_factory.mktemp("dp"), half_box=0.1, initial=0.002)


def test_the_relation_network_is_the_two_diamonds_and_a_box_in_xi():
    z, _ = B.networks()
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.02, 0.02, (4000, 6)) * np.array([1, 1, 0.1, 1, 1, 1])
    e, f = v[:, 0] - v[:, 4], v[:, 1] - v[:, 5]
    nu = np.stack([e, f, v[:, 2], v[:, 3]], 1) @ B.NU.T
    want = np.minimum(1 - np.abs(nu[:, 0]) - np.abs(nu[:, 1]), 1 - np.abs(nu[:, 2]) - np.abs(nu[:, 3]))
    assert np.allclose(z.forward(v)[:, 0], want, atol=1e-12)
    xi = v @ np.array(B.MATRIX).T
    # R = {z >= 0} is the xi box: both say the same on every sample
    in_box = (
        (np.abs(xi[:, 2]) * 4096 <= 1)
        & (np.abs(xi[:, 3]) * 32 <= 1)
        & (np.abs(xi[:, 4]) * 256 <= 1)
        & (np.abs(xi[:, 5]) * 8 <= 1)
    )
    assert np.array_equal(want >= 0, in_box) and 0 < in_box.sum() < len(v)


@pytest.mark.parametrize("k_scale", [1.0, 0.5])
def test_sampled_points_of_r_keep_the_relation_only_with_the_derived_interface(tmp_path, k_scale):
    got = B.sample(*B.build(tmp_path, half_box=0.1, initial=0.002, k_scale=k_scale, weights=False), count=200_000)
    assert got["checked"] > 50_000
    assert (got["violations"] == 0) == (k_scale == 1.0), got


@pytest.mark.parametrize("k_scale", [1.0, 0.5])
def test_c3_on_roots_through_the_relations_centre(tmp_path, k_scale):
    """Every (root, input) pair through R's centre at th, w = 0.025 passes C3 (the derived interface), and
    fails with the planted one, with violated rows."""
    from certifier.cover.refine import _check_leaves
    from certifier.results import StepResult, TreeStats

    p = _problem(B.build(tmp_path, half_box=0.1, initial=0.002, k_scale=k_scale))
    ref, g = p.refine, p.tcover.grid
    idx = np.stack(np.unravel_index(np.arange(g.size), tuple(g.counts)), -1)
    c = g.centres(idx)
    hit = np.all(np.abs(c[:, 2:]) <= g.steps[2:] / 2 + 1e-12, 1) & np.all(np.abs(c[:, :2] - 0.025) < g.steps[:2] / 2, 1)
    root = idx[np.nonzero(hit)[0][0]]
    st = StepResult(tree=TreeStats())
    todo = [(np.zeros((4, 7), np.int64), np.c_[np.repeat(root[None], 4, 0), np.arange(4)])]
    while todo and st.tree.tests < 20_000:
        lvl, li = todo.pop()
        out = _check_leaves(p, ref, lvl, li, np.zeros(len(lvl), bool), st, 0)
        if out is not None and len(out[0]):
            todo.append(out)
    d = st.tally("d_relation")
    if k_scale == 1.0:
        assert not todo and st.pairs > 0 and d.failed == 0 and st.tally("b_domain").failed == 0
        assert st.tally("c_output").failed == 0
    else:
        assert d.violated > 0 or st.tally("c_output").violated > 0
