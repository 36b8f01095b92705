"""Export the trained networks as a certificate (model.onnx + manifest.json) for nsr-certify."""

from __future__ import annotations

import platform
from pathlib import Path

import torch

from cases.system import Pair
from certifier.bounds.lipschitz import lipschitz_bounds
from certifier.cover.refine import split_weights
from formats.certificate import system_spec, write_certificate
from formats.manifest import Grid
from trainer.train import Trainer


def export(
    tr: Trainer, pair: Pair, out_dir: str | Path, minutes: float, weights: tuple | None = None
) -> tuple[Path, Path]:
    """The trainer's current networks as a certificate. ``weights``: the split weights to write (a
    round's own, when a round exports its networks for its worker pool); by default the best round's."""
    cfg = tr.cfg
    z, k = tr.exported()
    zb, kb = lipschitz_bounds(z), lipschitz_bounds(k)
    final = tr.problem.with_networks(z, k, zb.used, kb.used)
    rounding = final.rounding
    last = tr.history[tr.best[3]] if tr.best else None
    if final.refine is None:
        weights = None
    elif weights is None:  # the best round's (the tree it checked), else measured here
        weights = last.weights if last is not None and last.weights is not None else tuple(split_weights(final))
    return write_certificate(
        out_dir,
        pair,
        z,
        k,
        epsilon=cfg.epsilon,
        delta=cfg.delta,
        grid=Grid(
            cfg.state_step,
            cfg.input_step,
            cfg.initial_step,
            witness_step=cfg.witness_step or cfg.initial_step,
            min_state_step=cfg.min_state_step,
            min_input_step=cfg.min_input_step,
            split_weights=weights,
            min_initial_step=cfg.min_initial_step,
            coordinates=tr.coordinates,
        ),
        training={
            "eta": cfg.eta,
            "gamma": cfg.gamma,
            "seed": cfg.seed,
            # What the weights depend on (README "Reproducing a training run"): the same seed, torch
            # version, thread count and CPU type give the same weights; anything else may not.
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu": cpu_name(),
            "machine": platform.machine(),
            "init": "random" if tr.guess is None else f"linear (Girard-Pappas), lambda {tr.guess.lam:g}",
            "restarts": tr.restarts,
            "interrupted": bool(getattr(tr, "interrupted", False)),
            "in_process_check": "passed" if last is not None and last.passed else "did not pass",
            "iterations": tr.iteration,
            "rounds": len(tr.history),
            "minutes": round(minutes, 2),
            "algorithm": "alternating V/K (paper Algorithm 1) with counterexample-guided rounds",
            "config": cfg.to_json(),
            "config_sources": dict(cfg.sources),
            "best_round": None
            if last is None
            else {
                "iteration": last.iteration,
                "c2_failed_cells": last.c2_failed,
                "c3_failed_pairs": last.c3_failed,
                "complete": last.complete,
            },
        },
        claims={
            "L_z": float(tr.z.lipschitz_bound().detach()),
            "L_V": float(tr.z.lipschitz_bound().detach()) / 4,
            "L_K": float(tr.k.lipschitz_bound().detach()),
            "L_z_float32": zb.used,
            "L_K_float32": kb.used,
            "K_deployment_error": rounding.k_error,
            "z_evaluation_error": rounding.z_error,
        },
        extra_provenance={"torch": torch.__version__, "torch_threads": torch.get_num_threads()},
        target=system_spec(tr.t),
        source=system_spec(tr.s),
    )


def cpu_name() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"
