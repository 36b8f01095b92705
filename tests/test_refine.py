"""Adaptive cells (issue 9, spec v1.2 "Adaptive cells"): the interval and linear bounds enclose the
networks, leaves tile their roots, a certificate that needs splitting passes only when splitting is
allowed, one that is false between two leaves fails, and the report is the same for every chunk size
and worker count."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import build_linear

from certifier.bounds.relaxation import interval_bounds, linear_lower, linear_range
from certifier.cli import main
from certifier.load import load
from certifier.run.engine import Options, run
from formats.network import Clamp, Network, mlp


def random_net(rng, n_in: int, n_out: int, clamps: int = 0) -> Network:
    sizes = [n_in, *rng.integers(1, 16, size=int(rng.integers(1, 4))).tolist(), n_out]
    net = mlp(
        [(rng.normal(size=(o, i)) * 1.5, rng.normal(size=o)) for i, o in zip(sizes[:-1], sizes[1:])],
        ("v",),
    )
    extra = tuple(Clamp(-np.full(n_out, 1.0 + c), np.full(n_out, 0.5 + c)) for c in range(clamps))
    return Network(net.inputs, net.layers + extra)


def test_linear_and_interval_bounds_enclose_dense_samples():
    """On random networks (with trailing clamps too) and batches of random boxes of many sizes, every
    sampled value lies within both the interval and the linear-relaxation bounds, per output."""
    rng = np.random.default_rng(3)
    for trial in range(60):
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        net = random_net(rng, n, m, clamps=trial % 3)
        lo = rng.uniform(-2, 1, size=(6, n))
        hi = lo + rng.uniform(0, 1, size=(6, n)) * 10.0 ** rng.integers(-5, 1, size=(6, 1))
        ilo, ihi = interval_bounds(net, lo, hi)
        llo, lhi = linear_range(net, lo, hi)
        for b in range(6):
            pts = rng.uniform(lo[b], hi[b], size=(1500, n))
            corners = np.array(np.meshgrid(*zip(lo[b], hi[b]))).reshape(n, -1).T
            out = net.forward(np.concatenate([pts, corners]))
            assert np.all(out >= ilo[b]) and np.all(out <= ihi[b])
            assert np.all(out >= llo[b]) and np.all(out <= lhi[b]), (trial, b)


def test_linear_bound_is_tighter_than_intervals_on_small_boxes():
    """Not a soundness property, but the reason the escalation exists: on small boxes the relaxation's
    range is narrower than IBP's on most random networks."""
    rng = np.random.default_rng(5)
    tighter = 0
    for _ in range(30):
        net = random_net(rng, 3, 1)
        c = rng.normal(size=(50, 3))
        ilo, ihi = interval_bounds(net, c - 0.01, c + 0.01)
        llo, lhi = linear_range(net, c - 0.01, c + 0.01)
        tighter += int(np.median(lhi - llo) <= np.median(ihi - ilo))
    assert tighter >= 25


def test_linear_bound_keeps_the_rounding_of_huge_offsets():
    """z = relu(q + M) - M with M = 2**44: float64 rounds q to steps of 2**-8 there, so a bound computed
    without its rounding term would sit above the exact minimum. The exact minimum over [a, b] is a."""
    M = 2.0**44
    net = mlp([(np.array([[1.0]]), np.array([M])), (np.array([[1.0]]), np.array([-M]))], ("v",))
    a = np.array([[0.1234567]])
    low = linear_lower(net, a, a + 1e-3)[0]
    assert low <= 0.1234567
    ilo, _ = interval_bounds(net, a, a + 1e-3)
    assert ilo[0, 0] <= 0.1234567


def test_leaves_tile_their_roots():
    """Children halve one dimension each time (also several times at once): their boxes lie in the
    parent's and their volumes add up to it."""
    from cases.system import Box
    from certifier.cover.grids import AxisGrid
    from certifier.cover.refine import Refinement
    from formats.manifest import Grid

    sg = AxisGrid.over(Box([0.0, -1.0, 2.0], [1.0, 1.0, 2.5]), 0.1)
    ug = AxisGrid.over(Box([-0.5], [0.5]), 0.25)
    ref = Refinement.of(sg, ug, 2, 1, Grid(0.1, 0.25, 0.1, 0.1, None, 0.01, 0.05, (1.0, 0.3, 2.0, 0.5)))
    rng = np.random.default_rng(0)
    idx = np.c_[rng.integers(0, 10, 40), rng.integers(0, 20, 40), rng.integers(0, 5, 40), rng.integers(0, 4, 40)]
    lvl = np.zeros_like(idx)
    for times in (None, np.full(40, 3)):
        can, l2, i2 = ref.split(lvl, idx, times)
        assert can.all()
        w_parent = ref.widths(lvl).prod(axis=1).sum()
        assert np.isclose(ref.widths(l2).prod(axis=1).sum(), w_parent)
        pc, pw = ref.centres(lvl, idx), ref.widths(lvl)
        cc, cw = ref.centres(l2, i2), ref.widths(l2)
        inside = [
            np.any(
                np.all((cc[j] - cw[j] / 2 >= pc - pw / 2 - 1e-12) & (cc[j] + cw[j] / 2 <= pc + pw / 2 + 1e-12), axis=1)
            )
            for j in range(len(cc))
        ]
        assert all(inside)
        assert len(l2) == 40 * (2 if times is None else 8)


def c3(paths, **opts):
    out = run(load(*paths), Options(workers=1, **opts))
    return out, next(c for c in out.checks if c.name == "C3")


def test_a_certificate_that_needs_splitting_passes_only_when_it_may_split(tmp_path):
    """The linear certificate on coarse roots (step 0.06): without splitting its cells are too large for
    (c); allowed to split down to 0.015 it passes, with leaves below the root size."""
    coarse = dict(state_step=0.06, input_step=0.06)
    no_split = build_linear(tmp_path / "a", grid=coarse)
    out, res = c3(no_split)
    assert not out.passed and res.counts["c_output_inconclusive"] > 0
    fine = build_linear(tmp_path / "b", grid={**coarse, "min_state_step": 0.015, "min_input_step": 0.015})
    out, res = c3(fine)
    assert out.passed, res.reasons
    tree = res.details["refinement"]
    assert tree["split"] > 0 and max(int(d) for d in tree["depth"]) >= 2
    assert res.counts["evaluations"] > res.counts["active_cells"]
    _, off = c3(fine, refine=False)  # the uniform grid (the roots) cannot pass it
    assert off.passed is False


SPIKE = (0, 0.0, 1e-3, 2.0)  # K + 2 tent(p; 0, 1e-3): false where |p| < 1e-3 only


def test_a_certificate_false_between_two_leaves_fails(tmp_path, monkeypatch):
    """K has a spike of height 2 in the thin slab |p| < 1e-3, and p = 0 is a boundary between leaves at
    every level: no leaf centre sees the spike. The certificate is false there (0.2 * 2 moves p' far past
    epsilon), so the refinement must end in FAIL; if K's interval range ignored the box (the centre
    value only), it would pass."""
    paths = build_linear(
        tmp_path, grid=dict(state_step=0.04, input_step=0.04, min_state_step=0.02, min_input_step=0.04), k_spike=SPIKE
    )
    out, res = c3(paths)
    assert out.passed is False and res.counts["c_output_failed"] + res.counts["b_domain_failed"] > 0
    worst = res.worst["c_output"]["inconclusive"][0]
    assert abs(worst["x"][0]) <= worst["half_widths"][0] + 1e-12  # a leaf touching p = 0

    import certifier.bounds.relaxation as X
    import certifier.cover.refine as R
    import certifier.margins as M

    def centre(self, rows):
        return (self.net.forward((self.lo[rows] + self.hi[rows]) / 2),) * 2

    monkeypatch.setattr(R, "interval_bounds", lambda net, lo, hi: (net.forward((lo + hi) / 2),) * 2)
    monkeypatch.setattr(X.BoxBounds, "interval", centre)  # every level's intervals and K's linear range
    monkeypatch.setattr(X.BoxBounds, "linear_range", centre)
    monkeypatch.setattr(M, "leaf_kappa_lipschitz", lambda p, rx, rxh, ru: np.full(len(rx), np.inf))
    out, _ = c3(paths)
    assert out.passed, "a centre-only range should (wrongly) pass: the test would not catch the bug"


def c3_json(path) -> dict:
    doc = json.loads(path.read_text())
    return next(c for c in doc["checks"] if c["name"] == "C3")


@pytest.mark.parametrize("args", [["--chunk-size", "700"], ["--chunk-size", "5000", "--workers", "2"]])
def test_adaptive_report_is_the_same_for_every_chunk_size_and_worker_count(tmp_path, args):
    paths = build_linear(
        tmp_path, grid=dict(state_step=0.06, input_step=0.06, min_state_step=0.015, min_input_step=0.015)
    )
    ref_json, other = tmp_path / "a.json", tmp_path / "b.json"
    r1 = CliRunner().invoke(main, [*map(str, paths), "--workers", "1", "--json", str(ref_json)])
    r2 = CliRunner().invoke(main, [*map(str, paths), *args, "--json", str(other)])
    assert r1.exit_code == r2.exit_code == 0, r1.output + r2.output
    a, b = c3_json(ref_json), c3_json(other)
    assert a == b


def test_refine_off_is_the_uniform_grid(tmp_path):
    """--refine off gives the v1.1 counts: evaluations equal the (cell, input) pairs, no tree."""
    paths = build_linear(tmp_path)
    out, res = c3(paths, refine=False)
    assert out.passed and res.counts["evaluations"] == res.counts["pairs"]
    assert "refinement" not in res.details


def test_manifest_refinement_fields_are_validated(tmp_path):
    from formats.errors import FormatError
    from formats.manifest import read_manifest

    _, manifest = build_linear(tmp_path)
    doc = json.loads(manifest.read_text())
    for field, value, words in (
        ("min_state_step", 0.5, "above the root step"),
        ("min_state_step", -1.0, "> 0"),
        ("min_input_step", 1e-12, "2**30"),
        ("split_weights", [1.0, 2.0], "one per dimension"),
        ("split_weights", [1.0, 0.0, 1.0, 1.0], "> 0"),
    ):
        bad = json.loads(json.dumps(doc))
        bad["grid"][field] = value
        manifest.write_text(json.dumps(bad))
        with pytest.raises(FormatError, match=re.escape(words)) as err:
            read_manifest(manifest)
        assert f"grid.{field}" in str(err.value)


def test_c2_interval_bound_covers_the_whole_initial_cell(tmp_path, monkeypatch):
    """z = 0.7 - relu(q) - relu(-q) - 1.5 tent(xh; b, 1e-3) with b inside an initial cell but away from its
    centre: z < 0 there for every witness, so claim 1 is false and C2 must fail with refinement on (the
    Lipschitz margin fails on the tent's slope; the interval bound over {x0} x cell sees the dip). An
    interval bound over the centre alone would (wrongly) pass it."""
    import cases
    import certifier.checks as C
    from cases.linear import reference_networks
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    pair = cases.load("linear")
    _, k = reference_networks()
    b, w, a = -0.5 + 0.02 * 7 + 0.004, 1e-3, 1.5  # in the 8th initial cell of width 0.02, off its centre
    W1 = np.array([[0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    b1 = np.array([0, 0, -b + w, -b, -b - w])
    W2 = np.array([[-1.0, -1.0, -a / w, 2 * a / w, -a / w]])
    z = mlp([(W1, b1), (W2, np.array([0.7]))], ("x", "x_hat"))
    # C3's steps twice the initial step: C3 runs only after the weakened C2 passes, and quickly.
    paths = write_certificate(tmp_path, pair, z, k, epsilon=0.1, grid=Grid(0.04, 0.04, 0.02, witness_step=0.02))
    out = run(load(*paths), Options(workers=1))
    c2 = next(c for c in out.checks if c.name == "C2")
    assert c2.passed is False and c2.counts["failed"] >= 1

    real = C._initial_z_bounds

    def centre_only(p, W, c, zz, mz):
        import dataclasses

        return real(dataclasses.replace(p, r0=0.0), W, c, zz, mz)

    monkeypatch.setattr(C, "_initial_z_bounds", centre_only)
    out = run(load(*paths), Options(workers=1))
    assert next(c for c in out.checks if c.name == "C2").passed is True
