"""Closed-loop runs: the source driven by its controller (or random, or adversarial inputs), the target
started at the witness x0 of the source's initial state and driven by u = K(x, xh, uh).

K is evaluated with onnxruntime, in float32, as a deployment would run it. A run ends when the source
leaves Xh (the certificate promises nothing after that). A step where the outputs differ by more than
epsilon while the source is still in Xh is a *violation*: for a certified model it is a soundness bug,
reported with everything needed to replay the run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cases.system import closed_loop_step
from certifier.bounds.lipschitz import lipschitz_bounds
from certifier.checks import best_witnesses
from certifier.load import Loaded, with_spec
from certifier.problem import build_problem

INPUT_MODES = ("controller", "random", "adversarial")


@dataclass
class Runs:
    """What the runs produced (traces only for the first ``keep`` runs)."""

    mode: str
    runs: int
    steps: int
    seed: int
    worst_error: float
    worst_run: int
    worst_step: int
    exits: np.ndarray  # per run: first step at which the source was outside Xh, or -1
    violations: list[dict] = field(default_factory=list)  # the first 50, to replay
    violation_count: int = 0  # (run, step) pairs above epsilon while the source was in Xh
    y: np.ndarray | None = None  # (keep, steps+1, l) target outputs
    yh: np.ndarray | None = None  # (keep, steps+1, l) source outputs
    err: np.ndarray | None = None  # (keep, steps+1) output error (NaN after the source left)
    max_err_per_step: np.ndarray | None = None  # (steps+1,) over all runs still in Xh
    target_exits: np.ndarray | None = None  # per run: first step at which the target was outside X, or -1
    k_seconds_per_step: float = 0.0
    k_rows: int = 0

    def summary(self, epsilon: float) -> dict:
        exited = self.exits >= 0
        return {
            "inputs": self.mode,
            "runs": self.runs,
            "steps": self.steps,
            "seed": self.seed,
            "epsilon": epsilon,
            "worst_error": self.worst_error,
            "worst_run": self.worst_run,
            "worst_step": self.worst_step,
            "violations": self.violation_count,
            "violation_examples": self.violations[:20],
            "source_left": int(exited.sum()),
            "target_left": None if self.target_exits is None else int((self.target_exits >= 0).sum()),
            "first_exit_step": {
                "min": int(self.exits[exited].min()) if exited.any() else None,
                "median": float(np.median(self.exits[exited])) if exited.any() else None,
            },
            "k_inference_seconds_per_step": self.k_seconds_per_step,
            "k_rows_per_step": self.k_rows,
        }


class Session:
    """onnxruntime on the certificate's model (one session, float32)."""

    def __init__(self, data: bytes) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        self.sess = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        self.seconds = 0.0
        self.calls = 0

    def run(self, x, xh, uh) -> tuple[np.ndarray, np.ndarray]:
        t = time.perf_counter()
        feeds = {"x": x.astype(np.float32), "x_hat": xh.astype(np.float32), "u_hat": uh.astype(np.float32)}
        z, k = self.sess.run(["z", "K"], feeds)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return z[:, 0].astype(np.float64), k.astype(np.float64)

    def interface(self, x, xh, uh) -> np.ndarray:
        """K as deployed (onnxruntime, float32); ``last_seconds`` is how long the call took."""
        t = time.perf_counter()
        k = self.run(x, xh, uh)[1]
        self.last_seconds = time.perf_counter() - t
        return k


def initial_witnesses(loaded: Loaded, xh0: np.ndarray) -> np.ndarray:
    """For each source initial state, the witness C2 relates to its initial cell (best margin)."""
    p = build_problem(
        loaded.manifest,
        loaded.pair,
        loaded.z,
        loaded.k,
        lipschitz_bounds(loaded.z).used,
        lipschitz_bounds(loaded.k).used,
        True,
    )
    grid = p.s0grid
    idx = np.clip(np.floor((xh0 - grid.low) / grid.steps).astype(np.int64), 0, grid.counts - 1)
    cells, inverse = np.unique(idx, axis=0, return_inverse=True)
    _, best_w, _, _, _ = best_witnesses(p, grid.centres(cells), max(1, len(p.witnesses)))
    return p.witnesses[best_w[inverse.reshape(-1)]]


def simulate(
    loaded: Loaded, runs: int, steps: int, mode: str, seed: int = 0, keep: int = 20, candidates: int = 16, progress=None
) -> Runs:
    """Run ``runs`` closed loops for ``steps`` steps, vectorised over runs."""
    if mode not in INPUT_MODES:
        raise ValueError(f"--inputs must be one of {', '.join(INPUT_MODES)}")
    m = loaded.manifest
    target = with_spec(loaded.pair.target, m.target)
    source = with_spec(loaded.pair.source, m.source)
    rng = np.random.default_rng(seed)
    sess = Session(loaded.model_bytes)
    xh = source.initial.sample(rng, runs)
    x = initial_witnesses(loaded, xh)
    eps = m.epsilon
    keep = min(keep, runs)
    l = target.l
    Y = np.full((keep, steps + 1, l), np.nan)
    YH = np.full((keep, steps + 1, l), np.nan)
    E = np.full((keep, steps + 1), np.nan)
    max_err = np.full(steps + 1, np.nan)
    exits = np.full(runs, -1, dtype=np.int64)
    target_exits = np.full(runs, -1, dtype=np.int64)
    alive = np.ones(runs, dtype=bool)
    violations: list[dict] = []
    worst = (-1.0, -1, -1)
    lo_u, hi_u = source.inputs.low, source.inputs.high
    corners = np.stack(np.meshgrid(*[[a, b] for a, b in zip(lo_u, hi_u)], indexing="ij"), -1).reshape(-1, source.m)
    k_time_steps = 0.0

    def record(t, ids, xs, xhs):
        nonlocal worst
        e = np.max(np.abs(target.output(xs, np) - source.output(xhs, np)), axis=1)
        if len(e):
            i = int(np.argmax(e))
            if e[i] > worst[0]:
                worst = (float(e[i]), int(ids[i]), t)
            max_err[t] = float(e.max())
        bad = e > eps
        nonlocal_count[0] += int(bad.sum())
        for j in np.nonzero(bad)[0][: max(0, 50 - len(violations))]:
            violations.append(
                {
                    "run": int(ids[j]),
                    "step": t,
                    "error": float(e[j]),
                    "seed": seed,
                    "inputs": mode,
                    "x0": x0[ids[j]].tolist(),
                    "x_hat0": xh0[ids[j]].tolist(),
                }
            )
        out_x = ~np.all((xs >= target.states.low) & (xs <= target.states.high), axis=1)
        first = out_x & (target_exits[ids] < 0)
        target_exits[ids[first]] = t
        k_ = ids < keep
        Y[ids[k_], t] = target.output(xs[k_], np)
        YH[ids[k_], t] = source.output(xhs[k_], np)
        E[ids[k_], t] = e[k_]

    nonlocal_count = [0]
    x0, xh0 = x.copy(), xh.copy()
    record(0, np.arange(runs), x, xh)
    for t in range(steps):
        ids = np.nonzero(alive)[0]
        if len(ids) == 0:
            break
        xa, xha = x[ids], xh[ids]
        if mode == "controller":
            uh = np.clip(loaded.pair.source_controller(xha, np), lo_u, hi_u)
        elif mode == "random":
            uh = source.inputs.sample(rng, len(ids))
        else:
            # The adversary tries the input box's corners and random inputs, and keeps the one with
            # the largest next output error (ties: the smallest z at the next pair).
            cand = np.concatenate([corners, source.inputs.sample(rng, max(1, candidates - len(corners)))])
            C = len(cand)
            xr, xhr = np.repeat(xa, C, 0), np.repeat(xha, C, 0)
            ur = np.tile(cand, (len(ids), 1))
            _, yr, yhr = closed_loop_step(target, source, sess.interface, xr, xhr, ur)
            zr, _ = sess.run(yr, yhr, ur)
            er = np.max(np.abs(target.output(yr, np) - source.output(yhr, np)), axis=1)
            inside = np.all((yhr >= source.states.low) & (yhr <= source.states.high), axis=1)
            score = np.where(inside, er - 1e-6 * np.tanh(zr), -np.inf).reshape(len(ids), C)
            pick = np.argmax(score, axis=1)
            uh = cand[pick]
        _, xn, xhn = closed_loop_step(target, source, sess.interface, xa, xha, uh)
        k_time_steps += sess.last_seconds  # K's inference alone
        inside = np.all((xhn >= source.states.low) & (xhn <= source.states.high), axis=1)
        exits[ids[~inside]] = t + 1
        alive[ids[~inside]] = False
        x[ids], xh[ids] = xn, xhn
        record(t + 1, ids[inside], xn[inside], xhn[inside])
        if progress:
            progress(t + 1, steps, int(alive.sum()))
    return Runs(
        mode,
        runs,
        steps,
        seed,
        worst[0],
        worst[1],
        worst[2],
        exits,
        violations,
        nonlocal_count[0],
        Y,
        YH,
        E,
        max_err,
        k_seconds_per_step=k_time_steps / max(steps, 1),
        k_rows=runs,
        target_exits=target_exits,
    )
