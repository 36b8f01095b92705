"""nsr-certify on a Dask cluster gives the local report (apart from meta), refuses workers with other
code, loads a user's case file from the shipped bytes, survives a killed worker, and fails instead of
hanging when nothing completes (issue 10). Skipped where ``distributed`` is not installed."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import COARSE, build_linear

distributed = pytest.importorskip("distributed")

from certifier.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
    ) as c:
        yield c


def certify(*args) -> tuple[int, str]:
    res = CliRunner().invoke(main, [str(a) for a in args])
    return res.exit_code, res.output


def report_without_meta(path: Path) -> dict:
    doc = json.loads(path.read_text())
    return {k: v for k, v in doc.items() if k != "meta"}


@pytest.mark.slow  # end to end, minutes: the second tier
@pytest.mark.parametrize("planted", [{}, {"k_gain": 0.6}])
def test_the_cluster_report_is_the_local_one(tmp_path, cluster, planted):
    model, manifest = build_linear(tmp_path, grid=COARSE, **planted)
    local, remote = tmp_path / "local.json", tmp_path / "remote.json"
    code_l, _ = certify(model, manifest, "--workers", "1", "--chunk-size", "1000", "--json", local)
    code_r, out = certify(
        model, manifest, "--cluster", cluster.scheduler_address, "--chunk-size", "1000", "--json", remote
    )
    assert code_l == code_r == (1 if planted else 0), out
    assert report_without_meta(local) == report_without_meta(remote)
    meta = json.loads(remote.read_text())["meta"]["backend"]
    assert meta["backend"] == "dask" and meta["workers"] == 2 and len(meta["code_fingerprint"]) == 64


def test_a_worker_with_other_code_is_refused(tmp_path, cluster):
    model, manifest = build_linear(tmp_path)
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
        first = sorted(client.scheduler_info()["workers"])[0]
        client.run(exec, "import certifier.run.backends as b; b._OWN[:] = ['other code']", workers=[first])
        try:
            code, out = certify(model, manifest, "--cluster", cluster.scheduler_address)
        finally:
            client.run(exec, "import certifier.run.backends as b; b._OWN.clear()", workers=[first])
    assert code == 4 and "run other nsr code" in out and "verdict" not in out


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_a_user_case_file_travels_as_bytes(tmp_path, cluster):
    """The manifest names case.py relative to itself; workers never resolve that path: they load the
    bytes the client sent (checked against the sha256), so it works from any directory or node."""
    import cases
    from cases.linear import reference_networks
    from certifier.run.backends import Payload, problem_for
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    folder = tmp_path / "cert"
    folder.mkdir()
    (folder / "case.py").write_text("import cases\n\ndef make():\n    return cases.load('linear')\n")
    pair = cases.load(f"{folder / 'case.py'}:make")
    z, k = reference_networks()
    model, manifest = write_certificate(folder, pair, z, k, epsilon=0.1, grid=Grid(0.02, 0.02, 0.02, witness_step=0.02))
    assert json.loads(manifest.read_text())["pair"]["case"] == "case.py:make"
    code, out = certify(model, manifest, "--cluster", cluster.scheduler_address, "--quiet")
    assert code == 0, out
    # The mechanism itself: with the original file gone, a worker still builds the problem.
    from certifier.run.backends import own_fingerprint

    data = (folder / "case.py").read_bytes()
    import hashlib

    payload = Payload(
        model.read_bytes(),
        json.loads(manifest.read_text()),
        "manifest.json",
        data,
        hashlib.sha256(data).hexdigest(),
        "case.py",
        2.0,
        12.25,
        own_fingerprint(),
    )
    (folder / "case.py").unlink()
    assert problem_for(payload).tcover.grid.size > 0


@pytest.mark.slow
def test_a_killed_worker_does_not_change_the_report(tmp_path, cluster):
    """One worker is killed (SIGKILL, by its pid) after the third block finished: Dask reruns its tasks
    elsewhere (each carries the whole payload) and the report is the local one."""
    from certifier.load import load
    from certifier.report import build_report
    from certifier.run.engine import Options, run

    model, manifest = build_linear(tmp_path, grid=COARSE)
    local = build_report(load(model, manifest), run(load(model, manifest), Options(workers=1, chunk_size=500)), {})
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
        pids = sorted(client.run(os.getpid).values())
    killed = []

    def progress(done, total, cells):
        if done >= 3 and not killed:
            os.kill(pids[0], signal.SIGKILL)
            killed.append((done, total))

    loaded = load(model, manifest)
    out = run(loaded, Options(chunk_size=500, cluster=cluster.scheduler_address), progress=progress)
    remote = build_report(loaded, out, {})
    assert killed and killed[0][0] < killed[0][1]  # it happened with blocks still to run
    assert out.passed
    assert {k: v for k, v in remote.items() if k != "meta"} == {k: v for k, v in local.items() if k != "meta"}


def _blocks_run_on(client) -> int:
    """How many nsr blocks the cluster's scheduler saw finish (``_run_block``'s tasks: Dask drops the
    leading underscore from a task's prefix)."""
    counts = client.run_on_scheduler(
        lambda dask_scheduler: {k: dict(v.state_counts) for k, v in dask_scheduler.task_prefixes.items()}
    )
    return counts.get("run_block", {}).get("memory", 0)


def test_a_long_c2_runs_on_the_cluster_with_the_local_result(tmp_path, cluster):
    """With --cluster, C2's blocks after the first, timed one go to the cluster's workers once they would
    take parallel_min_seconds (they all ran in the client before): the scheduler sees them finish, the
    meta says so, and C2's result is the in-process one field by field (here it fails, with violated and
    split cells, so C3 never runs)."""
    from conftest import tent_z

    import cases
    from cases.linear import reference_networks
    from certifier.load import load
    from certifier.run.engine import C2_BLOCKS_PER_WORKER, Options, run
    from formats.certificate import write_certificate
    from formats.manifest import Grid

    grid = Grid(0.04, 0.04, 0.02, witness_step=0.02, min_initial_step=0.02 / 16)
    paths = write_certificate(
        tmp_path, cases.load("linear"), tent_z(-0.5 + 0.02 * 7 + 0.004), reference_networks()[1], epsilon=0.1, grid=grid
    )
    alone = run(load(*paths), Options(workers=1))
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
        before = _blocks_run_on(client)
        said: list[str] = []
        remote = run(
            load(*paths), Options(cluster=cluster.scheduler_address, parallel_min_seconds=0.0), say=said.append
        )
        ran = _blocks_run_on(client) - before
    assert remote.backend["c2_backend"] == "dask" and remote.backend["c2_workers"] == 2
    assert any(s.startswith("C2: the ") and "the cluster's 2 workers" in s for s in said), said
    assert ran == 2 * C2_BLOCKS_PER_WORKER - 1, (ran, said)  # C2's blocks after the first (C3 never ran)
    (c2a,), (c2r,) = ([c for c in out.checks if c.name == "C2"] for out in (alone, remote))
    assert not c2a.passed and c2a.counts["violated"] and c2a.counts["split"]
    assert (c2r.passed, c2r.counts, c2r.margins, c2r.worst, c2r.reasons) == (
        c2a.passed,
        c2a.counts,
        c2a.margins,
        c2a.worst,
        c2a.reasons,
    )


def test_a_block_the_cluster_lost_is_a_cluster_error_not_a_result():
    """A scheduler that dies mid-run cancels its futures (distributed's FutureCancelledError, a
    concurrent.futures.CancelledError) or drops the connection (CommClosedError, an OSError): the run
    stops with a ClusterError naming the block (exit 4), never a result or a bare cancellation."""
    from concurrent.futures import CancelledError

    from certifier.run.backends import ClusterError, dask_cluster

    class Lost:
        def __init__(self, exc):
            self.exc = exc

        def done(self):
            return True

        def result(self):
            raise self.exc

        def cancel(self):
            pass

    class Client:
        def __init__(self, exc):
            self.exc = exc

        def scheduler_info(self):
            return {"workers": {"a": {}}}

        def submit(self, *args, **kwargs):
            return Lost(self.exc)

    for exc in (CancelledError("scheduler-connection-lost"), OSError("comm closed")):
        with pytest.raises(ClusterError, match="the cluster lost block 0"):
            list(dask_cluster(Client(exc), None, {0: ("initial", 0, 1, 8)}, 60.0))


def test_a_cluster_that_finishes_nothing_times_out_with_exit_4(tmp_path):
    model, manifest = build_linear(tmp_path)
    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=":0", silence_logs=40) as empty:
        code, out = certify(model, manifest, "--cluster", empty.scheduler_address, "--cluster-timeout", "2")
    assert code == 4 and "no block finished for 2 s" in out
