"""Messages that say what to change (issue 17 item 5) and the simulation figure (item 7).

The failing certificates are the small planted ones of tests/conftest.py on a coarse grid (a second or
two each): the breakdown of every failing worst row must add up to the margin the check reported, bit for
bit, and the advice must name the setting that shrinks the largest term.
"""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
from conftest import build_linear

from certifier import margins as M
from certifier.advice import row_advice
from certifier.load import load
from certifier.report import build_report, summary_lines, write_junit
from certifier.run.engine import Options, Rate, run

COARSE = {"state_step": 0.1, "input_step": 0.1, "initial_step": 0.1}
SLAB = [[c, 0.0] for c in np.linspace(-0.49, 0.49, 50).tolist()]  # witnesses on the slab z = 0.005 - |q|


def report_of(tmp_path, refine: bool = True, **build):
    loaded = load(*build_linear(tmp_path, **build))
    outcome = run(loaded, Options(workers=1, fail_fast=False, refine=refine))
    return loaded, outcome, build_report(loaded, outcome, {})


def failing_rows(report, check: str):
    c = next(c for c in report["checks"] if c["name"] == check)
    return [
        (sub, row)
        for sub, groups in c["worst"].items()
        for g in ("violated", "inconclusive", "tightest")
        for row in groups.get(g, [])
        if row["status"] != "pass"
    ]


@pytest.fixture(scope="module")
def uniform(tmp_path_factory):
    """A uniform grid too coarse for the linear certificate: (c) and (d) fail, all inconclusive."""
    return report_of(tmp_path_factory.mktemp("uniform"), refine=False, grid=COARSE)


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """The same manifest certified with refinement on (the default): no minimum steps, so no splits."""
    return report_of(tmp_path_factory.mktemp("coarse"), grid=COARSE)


def test_terms_reproduce_the_reported_margin_on_the_uniform_grid(uniform):
    _, _, report = uniform
    rows = failing_rows(report, "C3")
    assert {sub for sub, _ in rows} >= {"c_output", "d_relation"}
    for sub, row in rows:
        t = row["terms"]
        assert t["decided_by"] == "these terms"
        # the signed terms, added left to right, are the check's margin bit for bit
        assert M.total(t["signed"]) == row["margin"] == t["margin"]
        radius = -t["signed"][M.RADIUS_TERM[sub]]
        assert math.isclose(sum(t["radius"].values()), radius, rel_tol=1e-9)
        assert t["kappa"]["bound"] == "lipschitz" and t["kappa"]["widest"] == "state"
    # the rows that pass carry no breakdown
    c3 = next(c for c in report["checks"] if c["name"] == "C3")
    assert all("terms" not in r for g in c3["worst"].values() for r in g.get("tightest", []) if r["status"] == "pass")


def test_refined_terms_add_up_or_say_a_tighter_bound_decided(coarse):
    _, _, report = coarse
    rows = failing_rows(report, "C3")
    assert rows
    for _sub, row in rows:
        t = row["terms"]
        if t["decided_by"] == "these terms":
            assert M.total(t["signed"]) == row["margin"]
        else:  # the closed loop or a relaxation gave a better margin than the Lipschitz-form terms
            assert M.total(t["signed"]) < row["margin"]


def test_c2_terms_reproduce_the_best_witness_margin(tmp_path):
    _, _, report = report_of(tmp_path, refine=False, grid=COARSE, witness_points=[[0.6, 0.0]])
    rows = failing_rows(report, "C2")
    assert rows
    for _, row in rows:
        t = row["terms"]
        assert t["part"] in ("z", "output")
        assert M.total(t["signed"]) == row["margin"] == t["margin"]
        assert t["other_part_margin"] >= row["margin"]


def test_uniform_inconclusive_fail_names_the_setting_and_suggests_min_steps(uniform):
    loaded, outcome, report = uniform
    advice = report["advice"]
    rows = [a for a in advice if a["subcheck"] in ("c_output", "d_relation")]
    assert rows and all(a["term"] in ("output_radius", "z_radius") for a in rows)
    assert all("grid.state_step (0.1)" in a["setting"] and "tighter K" in a["setting"] for a in rows)
    (sugg,) = [a for a in advice if a["setting"] == "grid.min_state_step, grid.min_input_step"]
    from certifier.cover.refine import Refinement

    g, m = loaded.grids, loaded.manifest
    grid = dataclasses.replace(m.grid, min_state_step=sugg["min_state_step"], min_input_step=sugg["min_input_step"])
    depth = Refinement.of(g.state, g.inputs, m.target.states.dim, m.source.states.dim, grid).max_depth
    assert sugg["max_depth"] == depth > 0
    assert sugg["evaluations_upper_bound"] == outcome.cost["pairs_upper_bound"] * 2**depth
    # the suggested halvings make the worst rows' scaling terms small enough: m + S (1 - 2**-k) > 0
    k = round(math.log2(m.grid.state_step / sugg["min_state_step"]))
    c3 = next(c for c in report["checks"] if c["name"] == "C3")
    short = []  # whether k - 1 halvings would leave a worst row (or C0's output slack) failing
    for sub in ("c_output", "d_relation"):
        row = c3["worst"][sub]["inconclusive"][0]
        scaling = sum(v for key, v in row["terms"]["radius"].items() if key != "network_rounding")
        assert row["margin"] + scaling * (1 - 2.0**-k) > 0
        short.append(row["margin"] + scaling * (1 - 2.0 ** -(k - 1)) <= 0)
    slack = next(c for c in report["checks"] if c["name"] == "C0")["details"]["output_slack"]
    short.append(slack["needed"] * 2.0 ** -(k - 1) >= slack["epsilon"])
    assert any(short) and k > 1
    lines = summary_lines(report)
    assert any(ln.strip().startswith("advice: C3 (c)") and "largest term output_radius" in ln for ln in lines)
    assert any("add grid.min_state_step" in ln and f"{sugg['evaluations_upper_bound']:,}" in ln for ln in lines)


def test_refined_manifest_names_min_steps_and_gets_no_suggestion(tmp_path):
    _, _, report = report_of(tmp_path, grid={**COARSE, "min_state_step": 0.05, "min_input_step": 0.05})
    assert report["verdict"] == "FAIL"
    advice = report["advice"]
    assert advice and all(a["setting"] != "grid.min_state_step, grid.min_input_step" for a in advice)
    assert any("grid.min_state_step (0.05)" in a["setting"] for a in advice)


def test_violated_rows_say_no_smaller_cell_helps(tmp_path):
    _, _, report = report_of(tmp_path, grid=COARSE, k_gain=0.6)
    c = [a for a in report["advice"] if a["check"] == "C3" and a["status"] == "violated"]
    assert c and "genuine counterexample" in c[0]["text"]
    assert not any(a["setting"].startswith("grid.min_state_step,") for a in report["advice"])  # violated: no plan


def test_junit_failure_carries_the_advice(uniform, tmp_path):
    _, _, report = uniform
    path = tmp_path / "junit.xml"
    write_junit(path, report)
    assert "advice: C3 (c)" in path.read_text()


def test_pass_has_no_advice(linear_cert):
    loaded = load(*linear_cert)
    report = build_report(loaded, run(loaded, Options(workers=1)), {})
    assert report["verdict"] == "PASS" and report["advice"] == []


@pytest.mark.parametrize(
    "part, setting",
    [
        ("input_half_width", "grid.input_step (0.1)"),
        ("state_half_widths", "grid.state_step (0.1)"),
        ("kappa", "a tighter K (L_K = 3), or a smaller grid.input_step (0.1)"),
    ],
)
def test_row_advice_maps_the_largest_radius_part_to_its_setting(part, setting):
    radius = {"state_half_widths": 0.01, "input_half_width": 0.01, "kappa": 0.01, "network_rounding": 0.0}
    radius[part] = 0.05
    row = {
        "status": "inconclusive",
        "margin": -0.02,
        "terms": {
            "signed": {"epsilon": 0.1, "delta": -1e-6, "output_error": -0.01, "output_radius": -0.11},
            "decided_by": "these terms",
            "radius": radius,
            "kappa": {"value": 0.01, "bound": "lipschitz", "widest": "input"},
        },
    }
    a = row_advice("C3", "c_output", row, {"state_step": 0.1, "input_step": 0.1, "initial_step": 0.1}, 3.0)
    assert a["term"] == "output_radius" and setting in a["setting"]
    # a large centre error is the interface's or epsilon's, not the grid's
    row["terms"]["signed"]["output_error"] = -0.5
    a = row_advice("C3", "c_output", row, {"state_step": 0.1, "input_step": 0.1, "initial_step": 0.1}, 3.0)
    assert a["term"] == "output_error" and "epsilon" in a["setting"]


# ----------------------------------------------------------------------------- time estimate and progress


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_rate_corrects_the_estimate_after_the_first_blocks():
    """Measured from the first block finished in the run (here 20 s of pool start-up, which counted from
    the start would say 4 times as much), once 5 % of the blocks and 2 s have passed since."""
    clock = Clock()
    rate = Rate(1, clock)  # block 0 done before (the calibration)
    assert rate.remaining(1, 101) is None
    clock.t += 20.0
    assert rate.correction(2, 101, 10.0) is None  # the first block here: the origin
    clock.t += 1.0
    assert rate.correction(4, 101, 10.0) is None  # 2 of 100 blocks since: not yet 5 %
    clock.t += 4.0
    assert rate.remaining(7, 101) == pytest.approx(5.0 / 5 * 94)
    line = rate.correction(7, 101, 10.0)
    assert line and "5 blocks in 5.0 s" in line and "about 94 s left" in line and "10 s in all" in line
    assert rate.correction(8, 101, 10.0) is None  # once


def test_plain_progress_line_shows_the_time_left():
    from rich.console import Console

    from certifier.cli import Progress

    buf = io.StringIO()
    clock = Clock()
    prog = Progress(Console(file=buf, force_terminal=False, width=200), True, clock)
    prog(1, 100, 10)
    for done in range(2, 41):
        clock.t += 0.5
        prog(done, 100, 10)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("C3 step: 1/100 blocks") and "left" not in lines[0]
    # 39 blocks in 19.5 s: 0.5 s per block, 60 to go
    assert lines[-1] == "C3 step: 40/100 blocks, 400 cells, " + lines[-1].split(", ")[2] + ", about 30 s left"


# ----------------------------------------------------------------------------- the trajectory figure


def fake_runs(exit_step: int):
    from simulate.run import Runs

    steps = 30
    t = np.arange(steps + 1)
    y = np.stack([np.sin(t / 5.0), np.cos(t / 5.0)], axis=-1)[None].repeat(2, axis=0)
    err = np.full((2, steps + 1), 0.01)
    exits = np.array([exit_step, -1])
    return Runs(
        "random",
        2,
        steps,
        0,
        0.01,
        0,
        0,
        np.array([-1, -1]),
        y=y,
        yh=y.copy(),  # the source exactly on the target: both must stay visible
        err=err,
        max_err_per_step=err.max(axis=0),
        target_exits=exits,
    )


def test_trajectory_figure_marks_the_target_leaving_x_and_keeps_both_lines_visible(tmp_path):
    pytest.importorskip("matplotlib")
    from simulate.plot import EXIT_LABEL, figures, trajectory_figure

    res = fake_runs(12)
    fig = trajectory_figure(res, 0.1, ("p", "q"))
    ax = fig.axes[0]
    marks = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("target-exit")]
    assert len(marks) == 1 and marks[0].get_label() == EXIT_LABEL
    assert list(marks[0].get_xydata()[0]) == pytest.approx(list(res.y[0, 12]))
    target = [ln for ln in ax.get_lines() if ln.get_label() == "target"][0]
    source = [ln for ln in ax.get_lines() if ln.get_label() == "source"][0]
    assert (target.get_linestyle(), target.get_linewidth()) != (source.get_linestyle(), source.get_linewidth())
    assert target.get_linewidth() > source.get_linewidth() and source.get_zorder() > target.get_zorder()
    assert len(fig.axes) >= 2 and fig.axes[1].get_ylabel().startswith("||h(x)")  # the error's own panel
    paths = figures(res, 0.1, tmp_path, ("p", "q"))
    assert (tmp_path / "trajectories.png").stat().st_size > 0 and len(paths) == 2
    # no exit, no mark
    fig2 = trajectory_figure(fake_runs(-1), 0.1, ("p", "q"))
    assert not [ln for ln in fig2.axes[0].get_lines() if (ln.get_gid() or "").startswith("target-exit")]


def narrow_target():
    """The linear target with X = [-0.3, 0.3]^2 and X0 = [-0.1, 0.1]^2: the target soon leaves X."""
    import cases
    from cases.system import Box
    from formats.certificate import system_spec

    t = system_spec(cases.load("linear").target)
    return dataclasses.replace(t, states=Box([-0.3, -0.3], [0.3, 0.3]), initial=Box([-0.1, -0.1], [0.1, 0.1]))


def test_simulate_records_where_the_target_leaves_x(tmp_path):
    """A target box X narrower than where the target goes: the runs record the first step outside it."""
    from simulate.run import simulate

    loaded = load(*build_linear(tmp_path, grid=COARSE, target=narrow_target()))
    res = simulate(loaded, runs=40, steps=40, mode="random", seed=1, keep=40)
    assert res.target_exits is not None and (res.target_exits >= 0).any()
    for i in np.nonzero(res.target_exits >= 0)[0]:
        s = res.target_exits[i]
        assert s > 0 and np.isfinite(res.y[i, s]).all()  # started inside X0, left later, traced there
    assert (res.target_exits < 0).any()  # not every run: the mark is per run
    assert res.summary(0.1)["target_left"] == int((res.target_exits >= 0).sum())


# ----------------------------------------------------------------------------- the term builders are the checks'


def _failures(tmp_path, refine=False, **build) -> dict:
    loaded = load(*build_linear(tmp_path, **build))
    out = run(loaded, Options(workers=1, fail_fast=False, refine=refine))
    c2, c3 = (next(c for c in out.checks if c.name == n) for n in ("C2", "C3"))
    return {"C2": c2.counts.get("failed", 0), **{k: v for k, v in c3.counts.items() if k.endswith("_failed")}}


@pytest.mark.parametrize(
    "builder, key, build",
    [
        ("domain_terms", "b_domain_failed", "narrow"),
        ("output_terms", "c_output_failed", dict(grid=COARSE)),
        ("relation_terms", "d_relation_failed", dict(grid=COARSE)),
        ("total", "c_output_failed", dict(grid=COARSE)),
        ("initial_output_terms", "C2", dict(grid={**COARSE, "initial_step": 0.2})),
        ("initial_z_terms", "C2", dict(slab=0.0, witness_points=SLAB, grid=COARSE)),
    ],
)
def test_the_checks_compute_their_margins_from_the_term_builders(tmp_path, monkeypatch, builder, key, build):
    """Cutting a term builder (or ``total``) down to its first term, the centre's value, makes a planted
    failure pass: the margins the checks decide on are the ones the breakdown reports."""
    if build == "narrow":
        build = dict(grid=COARSE, target=narrow_target())
    before = _failures(tmp_path / "a", **build)
    assert before[key] > 0
    orig = getattr(M, builder)
    if builder == "total":
        monkeypatch.setattr(M, "total", lambda terms: next(iter(terms.values())))
    else:
        monkeypatch.setattr(M, builder, lambda *a: dict(list(orig(*a).items())[:1]))
    assert _failures(tmp_path / "b", **build)[key] < before[key]
