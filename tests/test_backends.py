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


def test_a_cluster_that_finishes_nothing_times_out_with_exit_4(tmp_path):
    model, manifest = build_linear(tmp_path)
    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=":0", silence_logs=40) as empty:
        code, out = certify(model, manifest, "--cluster", empty.scheduler_address, "--cluster-timeout", "2")
    assert code == 4 and "no block finished for 2 s" in out
