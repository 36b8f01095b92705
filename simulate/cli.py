"""``nsr-simulate MODEL MANIFEST --out DIR``: the transfer in action, and a falsifier.

Exit codes: 0 no violation found, 1 a violation (outputs more than epsilon apart while the source
stayed in Xh: for a certified model, a soundness bug), 2 usage, 3 bad input, 4 internal.
"""

from __future__ import annotations

import io
import json
import sys
import time
from pathlib import Path

import click
import numpy as np

from formats.errors import exit_codes_help


@click.command(
    context_settings={"help_option_names": ["-h", "--help"]},
    epilog=exit_codes_help("no violation found", "a violation found (for a certified model: a soundness bug)"),
)
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("manifest", type=click.Path(dir_okay=False))
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder for traces, summary and figures."
)
@click.option("--runs", type=click.IntRange(min=1), default=100, show_default=True, help="Closed-loop runs.")
@click.option("--steps", type=click.IntRange(min=1), default=200, show_default=True, help="Steps per run.")
@click.option(
    "--inputs",
    "mode",
    type=click.Choice(["controller", "random", "adversarial"]),
    default="controller",
    show_default=True,
    help="Source inputs: the case's controller, uniform random, or a greedy adversary (the falsifier).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of initial states and inputs.")
@click.option(
    "--keep", type=click.IntRange(min=1), default=20, show_default=True, help="Runs whose traces are saved and plotted."
)
@click.option("--no-plot", is_flag=True, help="Skip the figures (they need the plot extra; default: draw them).")
@click.option("--debug", is_flag=True, help="Show a traceback on internal errors (default: one line).")
@click.version_option(package_name="nsr")
def main(model, manifest, out_dir, runs, steps, mode, seed, keep, no_plot, debug):
    """Simulate the closed loop of a certificate's interface and look for violations."""
    from formats.errors import guarded, make_console

    console = make_console()
    body = lambda: _run(console, model, manifest, Path(out_dir), runs, steps, mode, seed, keep, no_plot)  # noqa: E731
    sys.exit(guarded("nsr-simulate", console, debug, body))


def _run(console, model, manifest, out: Path, runs, steps, mode, seed, keep, no_plot) -> int:
    from certifier.load import load
    from formats.errors import ExitCode, FormatError
    from formats.files import write_bytes_atomic, write_json_atomic
    from simulate.run import simulate

    loaded = load(model, manifest)
    m = loaded.manifest
    if loaded.model_sha256 != m.model_sha256:
        raise FormatError(
            Path(model).name,
            None,
            f"has sha256 {loaded.model_sha256}, the manifest pins {m.model_sha256} (model.sha256)",
        )
    if loaded.pair is None:
        raise FormatError(
            Path(manifest).name,
            "pair.source_sha256",
            f"is {m.source_sha256}, but {loaded.case_file} has sha256 {loaded.case_sha256} (not executed)",
        )
    eps = loaded.manifest.epsilon
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    last = [-1]

    bar = None
    if console.is_terminal:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        )
        task = bar.add_task("simulating", total=steps)
        bar.start()

    def progress(t, total, alive):
        if bar is not None:
            bar.update(task, completed=t, description=f"{alive:,} runs with the source in Xh")
            return
        tenth = int(10 * t / total)
        if tenth != last[0]:
            last[0] = tenth
            console.print(f"step {t}/{total}: {alive:,} runs with the source still in Xh", markup=False)

    try:
        res = simulate(loaded, runs, steps, mode, seed=seed, keep=keep, progress=progress)
    finally:
        if bar is not None:
            bar.stop()
    summary = res.summary(eps)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["model_sha256"] = loaded.model_sha256
    buf = io.BytesIO()
    np.savez_compressed(
        buf, y=res.y, y_hat=res.yh, error=res.err, max_error_per_step=res.max_err_per_step, exits=res.exits
    )
    write_bytes_atomic(out / "traces.npz", buf.getvalue())
    figs = []
    if not no_plot:
        try:
            from simulate.plot import figures

            figs = [str(p) for p in figures(res, eps, out, loaded.pair.target.state_names)]
        except ImportError:
            console.print(
                "nsr-simulate: matplotlib is not installed (pip install -e '.[plot]' in a clone of nsr): no figures",
                markup=False,
            )
    summary["figures"] = figs
    write_json_atomic(out / "summary.json", summary)
    console.print(
        f"{runs:,} runs x {steps:,} steps, inputs {mode}: worst error {res.worst_error:.4g} (epsilon {eps:g}); "
        f"the source left Xh in {summary['source_left']:,} runs; K inference {1e3 * res.k_seconds_per_step:.3f} ms "
        f"per step for {runs:,} runs; {summary['seconds']:.1f} s",
        markup=False,
    )
    if res.violations:
        v = res.violations[0]
        console.print(
            f"VIOLATION: {res.violation_count} (run, step) pair(s) with error above epsilon while the source stayed in Xh; first: "
            f"run {v['run']} step {v['step']} error {v['error']:.4g}. Replay: nsr-simulate {model} {manifest} --out DIR "
            f"--runs {runs} --steps {steps} --inputs {mode} --seed {seed} (run {v['run']}: x0 {v['x0']}, x_hat0 {v['x_hat0']})",
            style="bold red",
            markup=False,
        )
        console.print(json.dumps(v), markup=False)
        return ExitCode.NEGATIVE
    console.print("no violation found", style="bold green", markup=False)
    return ExitCode.OK


if __name__ == "__main__":
    main()
