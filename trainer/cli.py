"""``nsr-train [CASE] --out DIR``: train V and K for a pair and write a certificate for nsr-certify.

Exit codes: 0 exported and the in-process check (C2 and C3 as nsr-certify runs them) passed; 1 exported,
not certified in-process (the best attempt is written: nsr-certify may still be run on it); 2 usage (a bad
flag); 3 bad input (an unknown case or setting, a config file that cannot be read); 4 internal; 130 on
SIGINT after writing the best attempt and a checkpoint. Verdicts are nsr-certify's alone.
"""

from __future__ import annotations

import os

# One BLAS thread for numpy (set before it is first imported); torch's threads are --threads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import click  # noqa: E402
from rich.console import Console  # noqa: E402

from cases.system import CONSTANT_SETS  # noqa: E402
from formats.errors import exit_codes_help  # noqa: E402


def round_line(n: int, rr, last: dict, left: float) -> str:
    """One round's progress line; a round the budget cut says its pass share is of the pairs it checked."""
    losses = " ".join(f"{k}={v:.3g}" for k, v in last.items() if k not in ("phase", "Lz", "LK"))
    if rr.complete:
        checked = f"{100 * rr.fraction_passing:.3f}% of (cell, input) pairs pass"
    elif rr.c3_pairs:
        checked = (
            f"{100 * rr.fraction_passing:.3f}% of the {rr.c3_pairs:,} (cell, input) pairs checked before the budget "
            "cut the round pass"
        )
    else:
        checked = "no (cell, input) pair checked before the budget cut the round"
    return (
        f"round {n}: iteration {rr.iteration}, phase {last.get('phase')}, losses {losses}; "
        f"L_z {rr.Lz:.3g}, L_K {rr.LK:.3g}; {checked}, "
        f"{rr.c3_failed:,} fail, {rr.c2_failed} initial cells fail; {left:.1f} min left"
    )


def _default(key: str, text: str) -> str:
    """Help text with the built-in default of a setting (the case's defaults and --config come first)."""
    from trainer.config import TrainConfig

    value = getattr(TrainConfig(), key)
    return f"{text} Default: the case's or --config's, else {value!r}."


@click.command(
    context_settings={"help_option_names": ["-h", "--help"]},
    epilog=exit_codes_help(
        "exported, the in-process check passed (the verdict is nsr-certify's)",
        "exported, not certified in-process (the best attempt)",
    ),
)
@click.argument("case", required=False)
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder for model.onnx and manifest.json."
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    help="A TOML file of training settings (keys: the flags below with _ for -). Default: none.",
)
@click.option(
    "--preset",
    type=click.Choice(["default", "paper"]),
    default="default",
    show_default=True,
    help="paper: the paper's architectures (V 5x20, K 5x200, N = 500).",
)
@click.option("--constants", default=None, metavar="SET", help=f"The case's constant set: {CONSTANT_SETS}.")
@click.option("--seed", type=int, default=None, help=_default("seed", "Seed of the initial weights and samples."))
@click.option("--epsilon", type=float, default=None, help=_default("epsilon", "Output tolerance."))
@click.option("--state-step", type=float, default=None, help=_default("state_step", "Root cell width in the states."))
@click.option("--input-step", type=float, default=None, help=_default("input_step", "Cell width in the source input."))
@click.option(
    "--initial-step", type=float, default=None, help=_default("initial_step", "Cell width in the source's initial set.")
)
@click.option(
    "--min-state-step",
    type=float,
    default=None,
    help=_default("min_state_step", "Adaptive cells: split root cells down to this (none: no splitting)."),
)
@click.option(
    "--min-input-step",
    type=float,
    default=None,
    help=_default("min_input_step", "Adaptive cells: split input cells down to this (none: no splitting)."),
)
@click.option(
    "--min-initial-step",
    type=float,
    default=None,
    help=_default(
        "min_initial_step", "Adaptive initial cells: C2 splits initial cells down to this (none: no splitting)."
    ),
)
@click.option(
    "--source-box",
    default=None,
    metavar="H|LO:HI,...",
    help="Certify a smaller source box: H for [-H, H] in every dimension, or LO:HI per dimension. Default: the case's or --config's, else the case's own box.",
)
@click.option(
    "--target-box",
    default=None,
    metavar="H|LO:HI,...",
    help="The target's box X for the certificate (inside the case's), as --source-box. Default: the case's or --config's, else the case's own box.",
)
@click.option(
    "--init",
    type=click.Choice(["auto", "linear", "random"]),
    default=None,
    help=_default("init", "Start from the linearised pair's Girard-Pappas interface (linear) or random weights."),
)
@click.option(
    "--coordinates",
    type=click.Choice(["auto", "none", "error"]),
    default=None,
    help=_default(
        "coordinates",
        "Adaptive cells as boxes of (x, x_hat) (none) or of the error coordinates (x_hat, x - Pi x_hat) (error; needs --min-state-step); auto: error where the finest leaves keep C0's output slack.",
    ),
)
@click.option(
    "--max-minutes",
    type=float,
    default=None,
    help=_default("max_minutes", "Budget of the whole run in minutes, in-process checks and export included."),
)
@click.option("--max-rounds", type=int, default=None, help=_default("max_rounds", "Certification rounds at most."))
@click.option(
    "--workers",
    type=click.IntRange(min=0),
    default=None,
    help=_default(
        "workers", "Processes for the in-process rounds' blocks, as nsr-certify's --workers (0: every core)."
    ),
)
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default=None,
    help=_default("device", "auto: CUDA when present."),
)
@click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="torch threads. The trained weights depend on it: examples/demo is the default, one thread.",
)
@click.option("--resume", is_flag=True, help="Continue from DIR/checkpoint.pt (default: start afresh).")
@click.option("--quiet", "-q", is_flag=True, help="No progress lines (default: one per round).")
@click.option("--debug", is_flag=True, help="Show a traceback on internal errors (default: one line).")
@click.version_option(package_name="nsr")
def main(
    case,
    out_dir,
    config_file,
    preset,
    constants,
    seed,
    epsilon,
    state_step,
    input_step,
    initial_step,
    min_state_step,
    min_input_step,
    min_initial_step,
    source_box,
    target_box,
    init,
    coordinates,
    max_minutes,
    max_rounds,
    workers,
    device,
    threads,
    resume,
    quiet,
    debug,
):
    """Train a neural simulation relation for CASE (default: demo; a built-in name, package.module:attr or
    path/file.py[:attr], attr make by default) and export it to --out."""
    from formats.errors import guarded, make_console

    console = make_console()
    overrides = dict(
        constants=constants,
        seed=seed,
        epsilon=epsilon,
        state_step=state_step,
        input_step=input_step,
        initial_step=initial_step,
        min_state_step=min_state_step,
        min_input_step=min_input_step,
        min_initial_step=min_initial_step,
        source_box=source_box,
        target_box=target_box,
        init=init,
        coordinates=coordinates,
        max_minutes=max_minutes,
        max_rounds=max_rounds,
        workers=workers,
        device=device,
    )

    def body() -> int:
        import cases
        from formats.errors import ExitCode, FormatError
        from trainer.config import load_config

        t0 = time.perf_counter()  # the budget counts from here
        from certifier.run.backends import tune_malloc

        tune_malloc()
        cfg = load_config(case, config_file, preset, overrides)
        try:
            pair = cases.load(cfg.case, cfg.constants)
        except cases.CaseError as exc:  # the CASE argument names nothing usable: bad input, as in every command
            raise FormatError("case", None, str(exc)) from None
        try:
            import torch
        except ImportError:
            console.print(
                "nsr-train: needs torch, the 'train' extra: pip install -e '.[train]' in a clone of nsr", markup=False
            )
            return ExitCode.USAGE
        torch.set_num_threads(threads)
        return _run(console, cfg, pair, Path(out_dir), resume, quiet, t0)

    from trainer.config import SettingError

    sys.exit(guarded("nsr-train", console, debug, body, usage_errors=(SettingError,)))


def _run(console: Console, cfg, pair, out: Path, resume: bool, quiet: bool, t0: float) -> int:
    from formats.errors import ExitCode
    from trainer.export import export
    from trainer.train import train

    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    if resume and not ckpt.is_file():
        console.print(f"nsr-train: --resume: no checkpoint at {ckpt}", markup=False)
        return ExitCode.USAGE
    say = (lambda s: None) if quiet else (lambda s: console.print(s, markup=False))
    from trainer.train import resolve_device

    device = resolve_device(cfg.device)
    from trainer.config import describe

    say(
        f"training {pair.name} ({pair.constants}): epsilon {cfg.epsilon:g}, steps {cfg.state_step:g}/{cfg.input_step:g}, "
        f"seed {cfg.seed}, budget {cfg.max_minutes:g} min / {cfg.max_rounds} rounds, {device}; settings (from):"
    )
    for line in describe(cfg):
        say(line)
    deadline = t0 + cfg.max_minutes * 60

    def on_round(rr, last):
        left = max(0.0, cfg.max_minutes - (time.perf_counter() - t0) / 60)
        say(round_line(len(tr_rounds) + 1, rr, last, left))
        tr_rounds.append(rr)

    tr_rounds: list = []
    bar = None
    if console.is_terminal and not quiet:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(
            TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console, transient=True
        )
        task = bar.add_task("training (budget)", total=cfg.max_minutes * 60)
        bar.start()
        plain = on_round

        def on_round(rr, last):  # noqa: F811 - the live bar wraps the plain line
            plain(rr, last)
            bar.update(
                task,
                completed=time.perf_counter() - t0,
                description=f"round {len(tr_rounds)} phase {last.get('phase')}: {100 * rr.fraction_passing:.2f}% pass",
            )

    try:
        tr = train(cfg, pair, on_round, resume=ckpt if resume else None, checkpoint=ckpt, say=say, deadline=deadline)
    finally:
        if bar is not None:
            bar.stop()
    minutes = (time.perf_counter() - t0) / 60
    model_path, manifest_path = export(tr, pair, out, minutes)
    best = tr.history[tr.best[3]] if tr.best else None
    state = (
        "the in-process checks passed"
        if best and best.passed
        else "the in-process checks did not pass (exported the best attempt)"
    )
    say(f"trained in {minutes:.1f} min; {state}. Wrote {model_path} and {manifest_path}")
    say(f"verdicts come from the certifier: nsr-certify {model_path} {manifest_path}")
    if tr.failed:
        console.print(f"nsr-train: internal error: {tr.failed}", markup=False)
        return ExitCode.INTERNAL
    if tr.interrupted:
        raise getattr(tr, "stopped_by", KeyboardInterrupt)("the best attempt and a checkpoint are written")
    return ExitCode.OK if best is not None and best.passed else ExitCode.NEGATIVE


if __name__ == "__main__":
    main()
