"""nsr-train in relation coordinates (issue 19 item 1, ``coordinates = "error"``): the trainer writes
xi = (x_hat, x - Pi x_hat) into the manifest, M's inverse is exact by construction and the certifier
accepts it, the rounds check the cover nsr-certify checks, and the training cells stay those of the
T-cover over X x X_hat."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

import cases
from formats.errors import FormatError
from trainer.guess import ERROR_MAP_BITS, error_coordinates, error_map


def _exact_product(M, P) -> list[list[Fraction]]:
    D = len(M)
    return [[sum(Fraction(M[i][k]) * Fraction(P[k][j]) for k in range(D)) for j in range(D)] for i in range(D)]


@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (3, 2), (2, 3)])
def test_the_error_coordinates_inverse_is_exact_for_any_map(shape):
    rng = np.random.default_rng(7)
    pi = np.round(rng.normal(size=shape) * 2.0**ERROR_MAP_BITS) / 2.0**ERROR_MAP_BITS
    M, P = error_coordinates(pi)
    D = sum(shape)
    assert _exact_product(M, P) == [[Fraction(int(i == j)) for j in range(D)] for i in range(D)]
    v = rng.normal(size=D)
    xi = np.array(M) @ v
    n, nh = shape
    np.testing.assert_allclose(xi[:nh], v[n:])  # xi = (x_hat, x - Pi x_hat)
    np.testing.assert_allclose(xi[nh:], v[:n] - pi @ v[n:])
    assert not any(np.signbit(a) and a == 0 for row in M + P for a in row)  # no -0.0 written


def test_the_error_map_is_the_matching_map_on_dyadic_entries():
    pair = cases.load("pendulum")
    assert error_map(pair.target, pair.source).tolist() == [[1.0, 0.0], [0.0, 1.0]]  # the pendulum's e = th - th_h
    demo = cases.load("demo")
    pi = error_map(demo.target, demo.source)
    assert pi.shape == (demo.target.n, demo.source.n)
    assert np.all(pi * 2.0**ERROR_MAP_BITS == np.round(pi * 2.0**ERROR_MAP_BITS))


def test_the_setting_is_checked():
    from trainer.config import SettingError, load_config

    with pytest.raises(FormatError, match="coordinates"):
        load_config("pendulum", None, "default", {"coordinates": "diagonal"})
    with pytest.raises(SettingError, match="min_state_step"):
        load_config("linear", None, "default", {"coordinates": "error"})  # the linear case has uniform cells
    assert load_config("pendulum", None, "default", {"coordinates": "error"}).coordinates == "error"


def test_a_uniform_case_asked_for_coordinates_is_a_usage_error():
    pytest.importorskip("torch")
    from click.testing import CliRunner

    from trainer.cli import main

    out = CliRunner().invoke(main, ["linear", "--coordinates", "error", "--out", "unused"])
    assert out.exit_code == 2 and "min_state_step" in out.output and "Traceback" not in out.output


def test_the_pendulum_trained_in_error_coordinates_certifies_with_fewer_evaluations(tmp_path):
    """On X_hat = [-0.05, 0.05]^2: the round in xi passes, the export names xi and nsr-certify passes it
    with the round's pairs; in (x, x_hat) the same networks need several times the evaluations."""
    pytest.importorskip("torch")
    import trainer.train as T
    from certifier.load import load
    from certifier.run.engine import Options, run
    from trainer.config import load_config
    from trainer.export import export

    box = {"source_box": [[-0.05, 0.05], [-0.05, 0.05]]}
    counts = {}
    for coords in ("error", "none"):
        cfg = load_config("pendulum", None, "default", {**box, "coordinates": coords, "workers": 1})
        tr = T.Trainer(cfg, cases.load("pendulum"))
        # training cells: the T-cover over X x X_hat in both, whatever cover C3 runs on
        assert type(tr.train_cover).__name__ == "TCover" and len(tr.cx) > 0
        assert type(tr.tcover).__name__ == ("CoordinateCover" if coords == "error" else "TCover")
        rr = tr.certify_round()
        assert rr.passed and rr.complete
        model, manifest = export(tr, tr.pair, tmp_path / coords, 0.0)
        loaded = load(model, manifest)  # the manifest's validation, exact inverse included
        c = loaded.manifest.grid.coordinates
        assert (c is None) == (coords == "none")
        if c is not None:
            assert np.array(c.inverse)[:2, :2].tolist() == [[1.0, 0.0], [0.0, 1.0]]  # x = w + Pi x_hat
        out = run(loaded, Options(workers=1))
        c3 = next(r for r in out.checks if r.name == "C3")
        assert out.passed and c3.counts["pairs"] - c3.counts["exempt"] == rr.c3_pairs
        counts[coords] = c3.counts["evaluations"]
    assert counts["error"] * 10 < counts["none"], counts  # 9,008 and 317,208 on 2026-12-22


def test_auto_chooses_error_coordinates_with_adaptive_cells_unless_they_cost_the_output_slack(monkeypatch):
    pytest.importorskip("torch")
    import trainer.train as T
    from trainer.config import load_config

    box = {"source_box": [[-0.05, 0.05], [-0.05, 0.05]]}

    def trainer(case, overrides=box):
        cfg = load_config(case, None, "default", dict(overrides))
        assert cfg.coordinates == "auto"
        return T.Trainer(cfg, cases.load(case))

    tr = trainer("pendulum")
    assert tr.coordinates is not None and tr.cfg.coordinates == "error" and tr.cfg.sources["coordinates"] == "trainer"
    assert tr.problem.refine.frame is not None
    tr = trainer("linear", {})  # uniform cells: no coordinates
    assert tr.coordinates is None and tr.cfg.coordinates == "none"
    real = T.Trainer._finest_slack
    monkeypatch.setattr(
        T.Trainer, "_finest_slack", lambda self, p: np.inf if p.refine.frame is not None else real(self, p)
    )
    tr = trainer("pendulum")  # xi's finest leaves would leave no slack: cells in (x, x_hat)
    assert tr.coordinates is None and tr.cfg.coordinates == "none" and tr.problem.refine.frame is None


@pytest.mark.slow
def test_counterexamples_in_relation_coordinates_are_boxes_of_x_and_x_hat():
    """The failing leaves a round collects in xi are their bounding boxes within X x X_hat (the boxes the
    box losses train on): inside the boxes, no wider than the widest leaf's, on random demo networks
    (Pi = (0.997, 0.502): the boxes are wider than the leaves' xi widths in x)."""
    pytest.importorskip("torch")
    import trainer.train as T
    from trainer.config import load_config

    quick = {"state_step": 0.05, "input_step": 0.05, "initial_step": 0.05, "chunk_size": 2000, "init": "random"}
    quick |= {"min_state_step": 0.0125, "min_input_step": 0.0125, "coordinates": "error", "workers": 1}
    monkey = pytest.MonkeyPatch()
    monkey.setattr(T, "POOL_MIN_SECONDS", float("inf"))
    try:
        cfg = load_config("demo", None, "default", quick)
        tr = T.Trainer(cfg, cases.load("demo"))
        rr = tr.certify_round()
    finally:
        monkey.undo()
    t, s = tr.t, tr.s
    d = t.n + s.n + s.m
    F = rr.failures
    assert len(F) and F.shape[1] == 2 * d and rr.c3_failed > 0
    c, hw = F[:, :d], F[:, d:]
    low = np.r_[t.states.low, s.states.low, s.inputs.low]
    high = np.r_[t.states.high, s.states.high, s.inputs.high]
    assert np.all(c - hw >= low - 1e-12) and np.all(c + hw <= high + 1e-12)
    widest = np.r_[tr.tcover.r * np.ones(t.n + s.n), tr.ugrid.steps / 2]
    assert np.all(hw <= widest * (1 + 1e-9)) and np.any(hw[:, : t.n] > hw[:, t.n : t.n + s.n].max() * 1.5)
