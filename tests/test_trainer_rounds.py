"""nsr-train's in-process rounds judge as nsr-certify does (issue 18): C0's output slack of the finest
leaves with adaptive cells (not of the root cells), and a round run on nsr-certify's worker pool gives
the same result as in this process."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import cases  # noqa: E402
import trainer.train as T  # noqa: E402
from certifier.load import load  # noqa: E402
from certifier.run.engine import check_c0  # noqa: E402
from trainer.config import load_config  # noqa: E402
from trainer.export import export  # noqa: E402


def _trainer(case: str, overrides: dict) -> T.Trainer:
    cfg = load_config(case, None, "default", overrides)
    return T.Trainer(cfg, cases.load(cfg.case, cfg.constants))


@pytest.mark.parametrize(
    "case, overrides",
    [
        # the pendulum's own settings: root cells too wide for the slack, the finest leaves are not
        ("pendulum", {"source_box": [[-0.05, 0.05], [-0.05, 0.05]]}),
        ("linear", {"state_step": 0.05, "input_step": 0.05, "initial_step": 0.05}),
    ],
)
def test_the_rounds_output_slack_is_c0s(tmp_path, case, overrides):
    tr = _trainer(case, overrides)
    p, weights = tr.round_problem()
    model, manifest = export(tr, tr.pair, tmp_path, 0.0, weights=weights)
    loaded = load(model, manifest)
    c0, _, _ = check_c0(loaded, refine=loaded.manifest.grid.min_state_step is not None)
    assert tr.output_slack(p) == c0.details["output_slack"]["needed"]
    if case == "pendulum":  # the case this is about: the root cells alone would call it a failure
        t, s = tr.t, tr.s
        root = t.lipschitz.h * t.lipschitz.x * tr.r + s.lipschitz.h * (s.lipschitz.x * tr.r + s.lipschitz.u * tr.rho_j)
        assert tr.output_slack(p) < tr.cfg.epsilon <= root


def test_a_round_on_the_worker_pool_is_the_round_in_process(tmp_path, monkeypatch):
    """The demo's first round twice: in this process, then with POOL_MIN_SECONDS at 0 (every block but
    the probe on two spawned workers, from the exported certificate). Same counts, same counterexamples
    in the same order, and the pool did run."""
    quick = {"state_step": 0.05, "input_step": 0.05, "initial_step": 0.05, "chunk_size": 300, "workers": 2}

    import certifier.run.backends as B

    real, real_pool, pools = T.Trainer._round_blocks, B.local_pool, []

    def counted_pool(*a, **k):
        pools.append(a[2])  # the worker count
        yield from real_pool(*a, **k)

    monkeypatch.setattr(B, "local_pool", counted_pool)

    def round_of(pool: bool):
        tr = _trainer("demo", quick)
        monkeypatch.setattr(T, "POOL_MIN_SECONDS", 0.0 if pool else float("inf"))
        used = []

        def spy(self, *a, **k):
            for i, res in real(self, *a, **k):
                used.append(i)
                yield i, res

        monkeypatch.setattr(T.Trainer, "_round_blocks", spy)
        rr = tr.certify_round()
        return rr, used, len(tr._round_tasks(np.arange(len(tr.round_blocks))))

    (a, used_a, n), (b, used_b, _) = round_of(False), round_of(True)
    assert pools == [2]  # only the second round, on two workers
    assert n > 2 and sorted(used_a) == sorted(used_b) == list(range(n))
    assert used_a == list(range(n))  # in process: in order
    fields = ("passed", "c2_failed", "c3_failed", "c3_pairs", "complete", "sub_failed", "weights")
    assert {f: getattr(a, f) for f in fields} == {f: getattr(b, f) for f in fields}
    np.testing.assert_array_equal(a.failures, b.failures)
    assert a.c3_failed > 0  # an untrained demo: the comparison is not of two empty rounds
    assert json.dumps(dataclasses.asdict(a)["sub_failed"]) == json.dumps(dataclasses.asdict(b)["sub_failed"])


PAIR_A = str(Path(__file__).resolve().parents[1] / "examples" / "pair_a.py")


PENDULUM_B = str(Path(__file__).resolve().parents[1] / "examples" / "pair_pendulum_b.py")


@pytest.mark.parametrize(
    "case, cells, witnesses, wstep",
    [
        (PAIR_A, (100, 400), 100, 0.05),  # the witnesses kept on their step
        (PENDULUM_B, (64, 256), 256, 0.025),  # a thinner relation: the witnesses on the finer step too
    ],
    ids=["pair_a", "pair_pendulum_b"],
)
def test_c2_failing_on_its_cells_width_gets_finer_initial_cells_and_the_export_carries_them(
    tmp_path, case, cells, witnesses, wstep
):
    """The guesses of pair A and of the angle pair: every initial cell at the case's initial step 0.05
    fails C2 for the cell's width (every centre has a related witness). The trainer halves the initial
    step (pair A: keeping the witnesses; the angle pair: its witnesses at 0.05 are too far from the new
    cells' centres, so on 0.025 too), says so, and the exported certificate's C2 (as nsr-certify builds
    it from the files) passes."""
    from certifier.checks import check_c2
    from certifier.problem import build_problem

    tr = _trainer(case, {})
    p, weights = tr.round_problem()
    c2 = check_c2(p, tr.cfg.chunk_size)
    assert not c2.passed and c2.counts["failed"] == cells[0] and c2.counts["violated"] == 0
    said: list[str] = []
    tr.round_blocks = []  # C3 left out: this is about C2, which a round checks first
    rr = tr.certify_round(progress=said.append)
    assert rr.c2_failed == 0
    assert tr.cfg.initial_step == 0.025 and tr.cfg.witness_step == wstep
    assert tr.cfg.sources["initial_step"] == "trainer" and len(tr.s0c) == cells[1] and tr.r0 == pytest.approx(0.0125)
    assert len(said) == 1 and "initial_step 0.025 passes" in said[0]
    q, _ = tr.round_problem()
    res = check_c2(q, tr.cfg.chunk_size)  # the next round's problem has the finer cells
    assert res.passed and res.counts["initial_cells"] == cells[1] and res.counts["witnesses"] == witnesses
    model, manifest = export(tr, tr.pair, tmp_path, 0.0, weights=weights)
    grid = json.loads(manifest.read_text())["grid"]
    assert (grid["initial_step"], grid["witnesses"]["step"]) == (0.025, wstep)
    loaded = load(model, manifest)
    m = loaded.manifest
    lp = build_problem(m, loaded.pair, loaded.z, loaded.k, p.Lz, p.LK, refine=True)
    again = check_c2(lp, tr.cfg.chunk_size)
    assert again.passed and again.counts == res.counts


def test_c2_with_a_violated_centre_is_not_refined():
    """Finer initial cells cannot mend a centre that no witness relates: the step stays as it was."""
    tr = _trainer(PAIR_A, {})
    p, _ = tr.round_problem()
    from certifier.checks import check_c2

    c2 = check_c2(p, tr.cfg.chunk_size)
    forged = dataclasses.replace(c2, counts={**c2.counts, "violated": 1})
    said: list[str] = []
    q, res = tr.refine_initial(p, forged, said.append)
    assert q is p and res is forged and tr.cfg.initial_step == 0.05 and not said


def _failed_round(tmp_path, monkeypatch, config: str) -> str:
    """nsr-train demo with every round's blocks after the first on the pool: it must end in a failed
    round, exit 4, with the best attempt and a checkpoint written; its output."""
    from click.testing import CliRunner

    from trainer.cli import main

    monkeypatch.setattr(T, "POOL_MIN_SECONDS", 0.0)
    (tmp_path / "quick.toml").write_text(config)
    out = tmp_path / "out"
    args = ["demo", "--out", str(out), "--init", "random", "--config", str(tmp_path / "quick.toml")]
    args += ["--max-rounds", "3", "--state-step", "0.05", "--input-step", "0.05", "--initial-step", "0.05"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 4, res.output
    assert "round failed: the round's worker pool failed" in res.output
    assert (out / "manifest.json").is_file() and (out / "checkpoint.pt").is_file()
    return res.output


def test_a_broken_round_pool_writes_the_best_attempt_and_exits_4(tmp_path, monkeypatch):
    """A round whose worker pool breaks (a worker that cannot start: nsr's code changed on disk during
    the run, say) is not a crash with nothing written: the best attempt and a checkpoint are written,
    the line says what failed, and the exit code is 4 (internal error)."""
    from concurrent.futures.process import BrokenProcessPool

    import certifier.run.backends as B

    def broken(*a, **k):
        raise BrokenProcessPool("A child process terminated abruptly")
        yield  # a generator, as local_pool is

    monkeypatch.setattr(B, "local_pool", broken)
    _failed_round(tmp_path, monkeypatch, "chunk_size = 300\nround_every = 5\n")


def test_a_round_worker_with_other_code_writes_the_best_attempt_and_exits_4(tmp_path, monkeypatch):
    """The real failure behind the test above: the round's workers run other nsr code than this process
    (the payload's fingerprint is not theirs). Their first block says so (a WorkerSetupError, not a broken
    pool), and the round fails the same way: the best attempt and a checkpoint written, exit 4."""
    import dataclasses

    import certifier.run.engine as E

    real = E.payload_of
    monkeypatch.setattr(E, "payload_of", lambda *a: dataclasses.replace(real(*a), fingerprint="changed-on-disk"))
    output = _failed_round(tmp_path, monkeypatch, "chunk_size = 300\nround_every = 5\nworkers = 2\n")
    assert "runs other nsr code" in output


def test_with_a_minimum_initial_step_c2_splits_and_the_export_carries_it(tmp_path):
    """Pair A with min_initial_step 0.05 / 8: the in-process C2 splits the initial cells that fail for
    their width (instead of the trainer halving the initial step), the export writes the minimum, and
    nsr-certify's C2 built from the files has the same counts."""
    from certifier.checks import check_c2
    from certifier.problem import build_problem

    tr = _trainer(PAIR_A, {"min_initial_step": 0.05 / 8})
    p, weights = tr.round_problem()
    assert p.c2_levels == 3
    c2 = check_c2(p, tr.cfg.chunk_size)
    assert c2.passed and c2.counts["split"] == 100 and c2.counts["leaves"] == 400
    tr.round_blocks = []
    rr = tr.certify_round()
    assert rr.c2_failed == 0 and tr.cfg.initial_step == 0.05  # nothing for the trainer to refine
    model, manifest = export(tr, tr.pair, tmp_path, 0.0, weights=weights)
    assert json.loads(manifest.read_text())["grid"]["min_initial_step"] == 0.05 / 8
    loaded = load(model, manifest)
    lp = build_problem(loaded.manifest, loaded.pair, loaded.z, loaded.k, p.Lz, p.LK, refine=True)
    again = check_c2(lp, tr.cfg.chunk_size)
    assert again.passed and again.counts == c2.counts
