"""nsr-train's in-process rounds judge as nsr-certify does (issue 18): C0's output slack of the finest
leaves with adaptive cells (not of the root cells), and a round run on nsr-certify's worker pool gives
the same result as in this process."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("torch")

import cases  # noqa: E402
import trainer.train as T  # noqa: E402
from certifier.engine import check_c0  # noqa: E402
from certifier.load import load  # noqa: E402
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

    import certifier.backends as B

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
