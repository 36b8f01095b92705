"""Training V (as its logit z) and K: the paper's Algorithm 1 aimed at the repaired checks.

* Algorithm 1: the two networks are trained in alternation, ``period`` iterations each.
* Losses (on the logit z, margins from eta and gamma), each a hinge on one condition of the spec:
  - V: witnesses related to the whole initial cell (l1, C2); cells whose one-step error is below
    eps - gamma get z above the margin (l2, the paper's n_cond2, kept as a training target); cells whose
    error is above get z below the out threshold (l4, n_cond3); successors of cells that are not out
    get z above L_z max(rho, rho_hat) plus the margin (l3, check (d)).
  - K: the successor box inside X (b), successor outputs eps-close with the radii (c), successors in
    R (d), and the paper's output-matching term. The radii rho, rho_hat are computed from the torch
    Lipschitz bounds, so every hinge also pushes L_K and L_z down where they cost a check.
* Counterexample-guided rounds: every ``round_every`` iterations the certifier's own check code runs
  in-process on the exported (float32-rounded) networks; failing (cell, input) pairs join the training
  data. Training stops at an in-process PASS or at the budget; the best attempt is kept. Verdicts come
  from nsr-certify alone: the manifest never claims one.
* The budget bounds the whole run: training steps and rounds look at one deadline, a round that reaches
  it stops between blocks (an incomplete round never counts as a pass), and rounds visit the blocks in a
  random order so a cut round is a sample. Adaptive rounds use split weights measured on the round's
  networks, and the export writes those of the best round, so nsr-certify builds the same tree.
* Start: the Girard-Pappas guess of trainer/guess.py (``init``); a run that collapses (L_K near 0, or
  the pass fraction stuck for three rounds) restarts from another guess.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import certifier.margins as M
from cases.system import Box, Pair, System, closed_loop_step
from certifier.bounds.lipschitz import lipschitz_bounds
from certifier.checks import CheckResult, c3_block, check_c2, finest_radii
from certifier.cover.grids import AxisGrid, CoordinateCover, TCover
from certifier.cover.refine import split_weights
from certifier.problem import Problem, block_cells, initial_levels
from formats.errors import Terminated, raise_if_stopped
from formats.files import write_bytes_atomic
from formats.manifest import Coordinates
from formats.network import Affine, Clamp, Network, Relu
from trainer.bounds import leaf_bounds
from trainer.config import SettingError, TrainConfig
from trainer.guess import LinearGuess, error_coordinates, error_map, linear_guess
from trainer.nets import Net, PolytopeZ

MAX_TRAIN_CELLS = 1_000_000  # cells held for training; larger covers are sampled block by block
MAX_ROUND_PAIRS = 30_000_000  # in-process rounds on larger covers check a sample of blocks (never a PASS)
INITIAL_HALVINGS = 3  # C2 failing only on its cells' width: initial_step / 2, / 4, / 8 are tried
MAX_INITIAL_PAIRS = 20_000_000  # ... while C2's (initial cell, witness) pairs stay below this many
BOX_ROOM = 0.05  # the box losses aim this far inside each margin (relative)
BOX_BATCH = 256  # counterexample boxes per step (each costs 1 + 2d closed-loop steps: 1024 doubled the demo's step)
POOL_MIN_SECONDS = 10.0  # a round's remaining blocks go to a worker pool when they would take longer


@dataclass
class RoundResult:
    iteration: int
    seconds: float
    passed: bool
    c2_failed: int
    c3_failed: int
    c3_pairs: int
    slack_ok: bool
    Lz: float
    LK: float
    failures: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    complete: bool = True  # every block of the round was checked (a round cut by the budget is not)
    sub_failed: dict = field(default_factory=dict)  # C3 sub-check -> failing pairs
    weights: tuple | None = None  # the split weights the round used (adaptive cells)

    @property
    def score(self) -> tuple:
        return (not self.passed, not self.slack_ok, self.c2_failed, -self.fraction_passing)

    @property
    def fraction_passing(self) -> float:
        """The share of checked (cell, input) pairs that pass; a round the budget cut before any is 0, not 1
        (it must not read, or score as the best attempt, as a round that passed everything)."""
        if self.c3_pairs == 0:
            return 1.0 if self.complete else 0.0
        return 1.0 - self.c3_failed / self.c3_pairs


def resolve_device(name: str) -> str:
    """``auto``: CUDA when present, else the CPU; ``cuda`` fails clearly when there is none."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SettingError("--device cuda: torch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise SettingError(f"--device must be auto, cpu or cuda, got {name!r}")
    return name


def float32_network(net: Network) -> Network:
    """The network as the certifier will read it: weights rounded to float32."""
    layers = []
    for layer in net.layers:
        if isinstance(layer, Affine):
            layers.append(
                Affine(layer.W.astype(np.float32).astype(np.float64), layer.b.astype(np.float32).astype(np.float64))
            )
        elif isinstance(layer, Clamp):
            layers.append(
                Clamp(layer.low.astype(np.float32).astype(np.float64), layer.high.astype(np.float32).astype(np.float64))
            )
        else:
            layers.append(Relu())
    return Network(net.inputs, tuple(layers))


class RoundFailed(RuntimeError):
    """A round could not be checked (its worker pool broke): nsr-train writes the best attempt so far
    and a checkpoint, then exits 4."""


class Trainer:
    def __init__(self, cfg: TrainConfig, pair: Pair) -> None:
        self.cfg, self.pair = cfg, pair
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        s = narrowed(pair.source, cfg.source_box)
        if cfg.target_box is None:
            reach = guessed_target_box(cfg, pair.target, s)
            if reach is not None:
                cfg.target_box = reach
                cfg.sources["target_box"] = "trainer"
        t = narrowed(pair.target, cfg.target_box, "target_box")
        self.t, self.s = t, s
        self.device = torch.device(resolve_device(cfg.device))
        self.restarts = 0
        self.guess: LinearGuess | None = None
        self.init_networks()
        # The certifier's own covers; each round checks them with the current networks swapped in. The
        # relation coordinates (cfg.coordinates) are fixed for the run, as the certificate names them.
        self.coordinates = self._coordinates()
        self.problem = self._problem(self.coordinates)
        if cfg.coordinates == "auto":
            if self.coordinates is not None and not self._finest_slack(self.problem) < cfg.epsilon:
                self.coordinates = None  # the finest leaves' bounding boxes leave no output slack
                self.problem = self._problem(None)
            cfg.coordinates = "none" if self.coordinates is None else "error"
            cfg.sources["coordinates"] = "trainer"
        self.tcover = self.problem.tcover  # C3's cover: the rounds' blocks
        # The training cells: the T-cover over X x X_hat (in relation coordinates C3's root cells tile the
        # hull of Xi, most of them far from T: the T-cover's cells are the ones that may meet it).
        self.train_cover = (
            TCover(t, s, cfg.state_step, cfg.epsilon) if isinstance(self.tcover, CoordinateCover) else self.tcover
        )
        self.k_rounding = self.problem.k_error
        self.box_bound, self.box_bound_why = self._box_bound()
        blocks = self.train_cover.blocks(65536)
        order = (
            self.rng.permutation(len(blocks))
            if self.train_cover.candidates > MAX_TRAIN_CELLS
            else np.arange(len(blocks))
        )
        parts, held = [], 0
        for bi in order:
            part = self.train_cover.cells(*blocks[bi])
            parts.append(part)
            held += len(part[1])
            if held >= MAX_TRAIN_CELLS:
                break
        self.cover_sampled = held < self.train_cover.candidates and len(parts) < len(blocks)
        self.cx = np.concatenate([p[1] for p in parts])
        self.cxh = np.concatenate([p[2] for p in parts])
        if len(self.cx) == 0:
            raise SettingError("the T-cover is empty: no cell meets T (check epsilon and the boxes)")
        self.ugrid = self.problem.ugrid
        self.uc = self.problem.ucentres
        # nsr-certify's blocks (block_cells): the same work per block, so a round runs as fast as it does.
        all_blocks = self.tcover.blocks(block_cells(self.problem, cfg.chunk_size))
        per_block = max(1, self.tcover.candidates // max(len(all_blocks), 1)) * len(self.uc)
        limit = max(1, MAX_ROUND_PAIRS // per_block)
        self.round_blocks = (
            all_blocks
            if len(all_blocks) <= limit
            else [all_blocks[i] for i in sorted(self.rng.choice(len(all_blocks), limit, replace=False))]
        )
        self.round_complete = len(self.round_blocks) == len(all_blocks)
        self.w = self.problem.witnesses
        self._initial_cells()
        self.r, self.rho_j = self.train_cover.r, self.ugrid.radius
        # Counterexamples: failing leaves as boxes, (centre, half-widths) per (x, x_hat, u_hat) coordinate.
        self.ce = np.zeros((0, 2 * (t.n + s.n + s.m)))
        self.iteration = 0
        self.history: list[RoundResult] = []
        self.best: tuple | None = None  # (score, z state, k state, round)

    def _coordinates(self) -> Coordinates | None:
        """The manifest's ``grid.coordinates`` that ``cfg.coordinates`` asks for (None: cells in (x, x_hat));
        "auto" asks for the error coordinates wherever cells are adaptive and Pi can be computed."""
        mode = self.cfg.coordinates
        if mode == "none" or (mode == "auto" and self.cfg.min_state_step is None):
            return None
        try:
            pi = error_map(self.t, self.s)
        except (np.linalg.LinAlgError, ValueError) as exc:
            if mode == "auto":
                return None
            raise SettingError(f"coordinates = error: {exc}") from None
        return Coordinates(*error_coordinates(pi))

    def _problem(self, coordinates: Coordinates | None) -> Problem:
        """The certifier's problem for the settings, with the current networks."""
        cfg = self.cfg
        z0, k0 = self.exported()
        return Problem.over(
            self.t,
            self.s,
            z0,
            k0,
            lipschitz_bounds(z0).used,
            lipschitz_bounds(k0).used,
            cfg.epsilon,
            cfg.delta,
            cfg.state_step,
            cfg.input_step,
            cfg.initial_step,
            cfg.witness_step or cfg.initial_step,
            min_state_step=cfg.min_state_step,
            min_input_step=cfg.min_input_step,
            min_initial_step=cfg.min_initial_step,
            coordinates=coordinates,
        )

    def _finest_slack(self, p: Problem) -> float:
        """C0's output slack of the finest leaves of an adaptive problem (as ``check_c0`` computes it)."""
        rx, rxh, rho = finest_radii(p.refine, self.t.n, self.s.n)
        return M.output_slack(self.t.lipschitz, self.s.lipschitz, rx, rho, rxh)

    def _initial_cells(self) -> None:
        """C2's initial cells as training data: their centres, radius, and for each the witness whose
        output is nearest (the one C2 will most likely use)."""
        self.s0 = self.problem.s0grid
        self.s0c = self.s0.all_centres()
        self.r0 = self.s0.radius
        hw, hc = self.t.output(self.w, np), self.s.output(self.s0c, np)
        best = [int(np.argmin(np.max(np.abs(hw - hc[i]), axis=1))) for i in range(len(hc))]
        self.w_best = self.w[best]

    def refine_initial(self, p: Problem, c2: CheckResult, say: Callable[[str], None]) -> tuple[Problem, CheckResult]:
        """C2 on finer initial cells, when that is what it lacks: every failing cell's centre has a related
        witness (none violated), so only the bound over the cell's width fails. The initial step is halved
        up to INITIAL_HALVINGS times while the (cell, witness) pairs stay under MAX_INITIAL_PAIRS; at each
        step the witnesses are first kept, then put on the same finer step (a thin relation needs a
        witness near every cell: the angle pair of examples/pair_pendulum_b.py). The first grid on which
        C2 passes is kept for the rest of the run and the export, and said (its source becomes
        "trainer"). C2 is cheap beside C3; a grid on which it still fails is not kept."""
        counts = c2.counts
        if c2.passed or counts["violated"] or counts["nonfinite"]:
            return p, c2
        cfg, step = self.cfg, self.cfg.initial_step
        wstep = cfg.witness_step or cfg.initial_step
        for _ in range(INITIAL_HALVINGS):
            step /= 2
            grid = AxisGrid.over(self.s.initial, step)
            min_step = None if cfg.min_initial_step is None else min(cfg.min_initial_step, step)
            levels = initial_levels(grid, min_step) if p.refine is not None else 0
            for ws in dict.fromkeys((wstep, step)):  # the witnesses as they are, then as fine as the cells
                W = AxisGrid.over(self.t.initial, ws).all_centres()
                if grid.size * len(W) > MAX_INITIAL_PAIRS:
                    continue
                q = dataclasses.replace(p, s0grid=grid, r0=grid.radius, witnesses=W, c2_levels=levels)
                res = check_c2(q, cfg.chunk_size)
                if not res.passed:
                    continue
                said = "witnesses unchanged" if ws == wstep else f"witness_step {ws:g}, {len(W):,} witnesses"
                say(
                    f"  C2: {counts['failed']} of {counts['initial_cells']} initial cells failed at initial_step "
                    f"{cfg.initial_step:g} (their centres pass); initial_step {step:g} passes ({grid.size:,} cells, "
                    f"{said}): using it"
                )
                cfg.initial_step, cfg.witness_step = step, ws
                if min_step != cfg.min_initial_step:  # a manifest's minimum is at most its step
                    cfg.min_initial_step = min_step
                    cfg.sources["min_initial_step"] = "trainer"
                cfg.sources["initial_step"] = "trainer"
                cfg.sources["witness_step"] = "trainer" if ws != wstep else cfg.sources.get("witness_step", "built-in")
                self.problem = dataclasses.replace(
                    self.problem, s0grid=grid, r0=grid.radius, witnesses=W, c2_levels=levels
                )
                self.w = W
                self._initial_cells()
                return q, res
        return p, c2

    def init_networks(self) -> None:
        """Networks and optimisers from the guess numbered ``self.restarts`` (see ``initial_guess``)."""
        cfg, t, s = self.cfg, self.t, self.s
        self.guess = initial_guess(cfg, t, s, self.restarts)
        zlo, zhi = np.r_[t.states.low, s.states.low], np.r_[t.states.high, s.states.high]
        klo, khi = np.r_[zlo, s.inputs.low], np.r_[zhi, s.inputs.high]
        if self.guess is not None:
            self.z = PolytopeZ(self.guess.faces, self.guess.bounds, inputs=("x", "x_hat"))
        else:
            self.z = Net(t.n + s.n, 1, cfg.z_hidden, zlo, zhi, skip=cfg.skip, inputs=("x", "x_hat"))
            with torch.no_grad():
                self.z.layers[-1].bias.fill_(1.0)  # start with every cell in the relation
        self.k = Net(
            t.n + s.n + s.m,
            t.m,
            cfg.k_hidden,
            klo,
            khi,
            skip=cfg.skip,
            clamp=(t.inputs.low, t.inputs.high),
            inputs=("x", "x_hat", "u_hat"),
        )
        if self.guess is not None:  # K = the linear interface through the affine path, the MLP's output 0
            with torch.no_grad():
                self.k.skip.weight.copy_(torch.tensor(self.guess.gains))
                self.k.skip.bias.copy_(torch.tensor(self.guess.bias))
                self.k.layers[-1].weight.zero_()
                self.k.layers[-1].bias.zero_()
        self.z.to(self.device)
        self.k.to(self.device)
        self.opt_z = torch.optim.Adam(self.z.parameters(), lr=cfg.lr * (0.05 if self.guess is not None else 1.0))
        self.opt_k = torch.optim.Adam(self.k.parameters(), lr=cfg.lr * (0.05 if self.guess is not None else 1.0))

    def collapsed(self) -> str | None:
        """Why the run looks collapsed (L_K near 0, a constant K, a pass fraction that does not move)."""
        h = self.history[-(len(self.history) - self.restart_round) :] if len(self.history) > self.restart_round else []
        if not h or h[-1].passed:
            return None
        if h[-1].LK < 1e-3:
            return f"L_K = {h[-1].LK:.2g}: K is nearly constant"
        if len(h) >= 3 and all(r.complete for r in h[-3:]):
            f = [r.fraction_passing for r in h[-3:]]
            if max(f) - min(f) < 1e-4 and h[-1].c3_failed > 0:
                return f"the pass fraction has stayed at {100 * f[-1]:.3f}% for 3 rounds"
        return None

    def restart(self) -> None:
        self.restarts += 1
        self.restart_round = len(self.history)
        torch.manual_seed(self.cfg.seed + 1000 * self.restarts)
        self.init_networks()

    restart_round = 0

    # ------------------------------------------------------------------------------ losses

    def _boxes(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """A batch of counterexample boxes (centres, half-widths), or None when there are none."""
        if not len(self.ce):
            return None
        d = self.ce.shape[1] // 2
        b = self.ce[self.rng.integers(0, len(self.ce), min(len(self.ce), BOX_BATCH))]
        return self._t(b[:, :d]), self._t(b[:, d:])

    def box_losses(self, centre: torch.Tensor, half: torch.Tensor) -> dict[str, torch.Tensor]:
        """C3's margins (b), (c), (d) and the out test over leaf boxes ``centre +- half``, bounded as the
        certifier's closed-loop level bounds them (``trainer.bounds``: K's linear relaxation over the box
        as an affine form, the case's step on forms, z's relaxation over the successor form and over the
        box), so that a box whose loss is zero is a leaf that level passes, with BOX_ROOM to spare for
        the certifier's rounding. Per box the loss is the smaller of "out of R" and "margins hold";
        ``box_b``, ``box_c``, ``box_d`` are the margins' parts, for the round lines. Exempt leaves (source
        successor box off X_hat) count nothing. A case whose code affine arithmetic does not model gets
        the first-order estimate (:meth:`box_estimate`) instead."""
        if self.box_bound == "off":
            return self._no_box_loss(centre)
        if self.box_bound == "estimate":
            return self.box_estimate(centre, half)
        cfg = self.cfg
        lb = leaf_bounds(self.z, self.k, self.t, self.s, centre, half, cfg.epsilon, cfg.delta, self.k_rounding)
        room = BOX_ROOM * (cfg.epsilon - cfg.delta)
        b = torch.relu(room - lb.mb)
        c = torch.relu(room - lb.mc)
        d_ = torch.relu(self.problem.z_error + room - lb.md)
        out = torch.relu(lb.z_up + cfg.delta + room)
        per_box = torch.minimum(out, 10 * (b + c) + d_)
        finite = torch.isfinite(per_box) & torch.isfinite(b + c + d_)
        if not bool(finite.all()):  # a box where the case's code has no enclosure: trained without it
            keep = finite.detach()
            return self.box_losses(centre[keep], half[keep]) if bool(keep.any()) else self._no_box_loss(centre)
        w = (~lb.exempt).detach().double()
        nact = w.sum().clamp(min=1.0)
        per_box = per_box * w
        return {
            "box": per_box.sum() / nact,
            "box_b": (b * w).sum() / nact,
            "box_c": (c * w).sum() / nact,
            "box_d": (d_ * w).sum() / nact,
        }

    def _no_box_loss(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        zero = like.sum() * 0
        return dict.fromkeys(("box", "box_b", "box_c", "box_d"), zero)

    def guess_saturation(self, rows: int = 20_000) -> str | None:
        """A line when the starting guess's interface leaves the target's input box U on more than 1 % of a
        fixed sample of the training (cell, input) centres inside its relation, else None: training then
        starts from an interface that K's clamp cuts, and no setting of the trainer's fixes that."""
        if self.guess is None or not len(self.cx):
            return None
        rng = np.random.default_rng(0)
        i, j = rng.integers(0, len(self.cx), rows), rng.integers(0, len(self.uc), rows)
        got = self.guess.inputs_outside(
            np.c_[self.cx[i], self.cxh[i], self.uc[j]], self.t.inputs.low, self.t.inputs.high
        )
        if got is None or got[0] <= 0.01:
            return None
        share, umax = got
        box = [[float(a), float(b)] for a, b in zip(self.t.inputs.low, self.t.inputs.high)]
        return (
            f"the guess's interface leaves the target's input box U = {box} at {100 * share:.1f}% of the sampled "
            f"related (cell, input) centres (it asks for |u| up to {', '.join(f'{m:.3g}' for m in umax)}): K's clamp "
            "saturates there and cannot cancel the mismatch; widen U in the case if the system allows it, or "
            "shrink the source box"
        )

    def _box_bound(self) -> tuple[str, str]:
        """("bound", "") when the case's code runs on trainer.bounds' forms (the certifier's closed-loop
        level), else ("estimate", why not); "off" on the uniform grid (no minimum steps), which nsr-certify
        checks with the Lipschitz radii alone: the centre losses (``losses``) already aim at those margins."""
        if self.problem.refine is None:
            return "off", ""
        n, nh, m = self.t.n, self.s.n, self.s.m
        c = np.r_[(self.t.states.low + self.t.states.high) / 2, (self.s.states.low + self.s.states.high) / 2]
        c = np.r_[c, (self.s.inputs.low + self.s.inputs.high) / 2][None, :]
        try:
            with torch.no_grad():
                lb = leaf_bounds(
                    self.z, self.k, self.t, self.s, self._t(c), self._t(np.full((1, n + nh + m), 1e-3)), 0.1, 0.0, 0.0
                )
        except Exception as exc:  # noqa: BLE001 - any failure of the case's code on forms: the estimate, said why
            return "estimate", f"{type(exc).__name__}: {exc}"[:200]  # the console shows newlines as \\x0a
        if not bool(torch.isfinite(lb.mb).all()):
            return "estimate", "its bounds on a small box at the boxes' centre are not finite"
        return "bound", ""

    def box_estimate(self, centre: torch.Tensor, half: torch.Tensor) -> dict[str, torch.Tensor]:
        """The box losses to first order, for cases whose code affine arithmetic does not model: a
        quantity q over the box is q(c) +- sum_i |q(c + h_i e_i) - q(c - h_i e_i)| / 2, exact where q is
        affine over the box; no curvature, relaxation or rounding terms, so a zero here is an estimate."""
        cfg, t, s = self.cfg, self.t, self.s
        n, nh = t.n, s.n
        B, d = centre.shape
        eye = torch.eye(d, dtype=centre.dtype, device=centre.device)
        offsets = torch.cat([torch.zeros_like(eye[:1]), eye, -eye])  # (1 + 2d, d)
        V = (centre[None] + offsets[:, None, :] * half[None]).reshape(-1, d)
        x, xh, uh = V[:, :n], V[:, n : n + nh], V[:, n + nh :]
        _, y, yh = closed_loop_step(t, s, lambda a, b, c: self.k(torch.cat([a, b, c], 1)), x, xh, uh, torch)

        def spread(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            q = q.reshape(1 + 2 * d, B, -1)
            return q[0], ((q[1 : 1 + d] - q[1 + d :]).abs() / 2).sum(0)

        dl, eps = cfg.delta, cfg.epsilon
        z_c, z_r = spread(self.z(torch.cat([x, xh], 1)))
        y_c, y_r = spread(y)
        y_r = y_r + t.lipschitz.u * self.k_rounding  # the deployed float32 K may differ by this much
        yh_c, yh_r = spread(yh)
        e_c, e_r = spread(t.output(y, torch) - s.output(yh, torch))
        zs_c, zs_r = spread(self.z(torch.cat([y, yh], 1)))
        lo, hi = self._t(s.states.low), self._t(s.states.high)
        exempt = ((yh_c + yh_r + dl < lo) | (yh_c - yh_r - dl > hi)).any(dim=1)
        w = (~exempt).detach().double()
        nact = w.sum().clamp(min=1.0)
        room = torch.minimum(y_c - self._t(t.states.low), self._t(t.states.high) - y_c)
        # The certifier's margins with a little room (BOX_ROOM of epsilon, of z's value at the centre) for
        # what the first-order estimate leaves out. A leaf passes when it is out of R (z below -delta on
        # it) or when its margins hold: its loss is the smaller of the two, zero exactly when it passes.
        b = torch.relu(y_r + dl - room).max(dim=1).values
        c = torch.relu(e_c.abs() + e_r - (1 - BOX_ROOM) * (eps - dl)).max(dim=1).values
        room_z = BOX_ROOM * zs_c.detach().abs()[:, 0]
        d_ = torch.relu(dl + self.problem.z_error + room_z - (zs_c - zs_r)[:, 0])
        out = torch.relu(z_c[:, 0] + z_r[:, 0] + dl + room_z)
        per_box = torch.minimum(out, 10 * (b + c) + d_) * w
        return {
            "box": per_box.sum() / nact,
            "box_b": (b * w).sum() / nact,
            "box_c": (c * w).sum() / nact,
            "box_d": (d_ * w).sum() / nact,
        }

    def _batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B = self.cfg.batch
        nce = min(len(self.ce), B // 2)
        i = self.rng.integers(0, len(self.cx), B - nce)
        j = self.rng.integers(0, len(self.uc), B - nce)
        x, xh, uh = self.cx[i], self.cxh[i], self.uc[j]
        # Half of the grid rows are cell centres, half random points inside the same cells.
        half = (B - nce) // 2
        g = self.train_cover.grid.steps
        x, xh = x.copy(), xh.copy()
        x[:half] += self.rng.uniform(-0.5, 0.5, (half, self.t.n)) * g[: self.t.n]
        xh[:half] += self.rng.uniform(-0.5, 0.5, (half, self.s.n)) * g[self.t.n :]
        if nce:
            c = self.ce[self.rng.integers(0, len(self.ce), nce)]  # the boxes' centres
            n, nh = self.t.n, self.s.n
            x, xh, uh = np.r_[x, c[:, :n]], np.r_[xh, c[:, n : n + nh]], np.r_[uh, c[:, n + nh : n + nh + self.s.m]]
        return self._t(x), self._t(xh), self._t(uh)

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.tensor(a, dtype=torch.float64, device=self.device)

    def losses(self) -> dict[str, torch.Tensor]:
        cfg, t, s = self.cfg, self.t, self.s
        x, xh, uh = self._batch()
        Lz, LK = self.z.lipschitz_bound(), self.k.lipschitz_bound()
        r, rj, dl, eps = self.r, self.rho_j, cfg.delta, cfg.epsilon
        kappa = LK * max(r, rj) + self.k_rounding  # as certifier.margins.step_radii
        rho = t.lipschitz.x * r + t.lipschitz.u * kappa
        rhoh = s.lipschitz.x * r + s.lipschitz.u * rj
        m_z = max(4 * cfg.eta, 0.05)
        zc = self.z(torch.cat([x, xh], 1))[:, 0]
        _, y, yh = closed_loop_step(t, s, lambda a, b, c: self.k(torch.cat([a, b, c], 1)), x, xh, uh, torch)
        lo, hi = self._t(s.states.low), self._t(s.states.high)
        exempt = ((yh + float(rhoh) + dl < lo) | (yh - float(rhoh) - dl > hi)).any(dim=1)
        err = (t.output(y, torch) - s.output(yh, torch)).abs().max(dim=1).values
        room = torch.minimum(y - self._t(t.states.low), self._t(t.states.high) - y).min(dim=1).values
        zy = self.z(torch.cat([y, yh], 1))[:, 0]
        active = ((zc + Lz * r) >= -dl).detach() & ~exempt
        good = (err < eps - cfg.gamma).detach() | exempt
        w = active.double()
        nact = w.sum().clamp(min=1.0)
        l_b = (torch.relu(rho + dl + 0.1 * r - room) * w).sum() / nact
        l_c = (torch.relu(err + t.lipschitz.h * rho + s.lipschitz.h * rhoh - (eps - dl) + 0.1 * eps) * w).sum() / nact
        l_d = (torch.relu(m_z / 2 + Lz * torch.maximum(rho, torch.as_tensor(rhoh)) + dl - zy) * w).sum() / nact
        l_match = ((err**2) * w).sum() / nact / eps**2
        l_2 = torch.relu(m_z - zc)[good].mean() if good.any() else zc.sum() * 0
        l_4 = torch.relu(m_z + Lz * r + dl + zc)[~good].mean() if (~good).any() else zc.sum() * 0
        zw = self.z(torch.cat([self._t(self.w_best), self._t(self.s0c)], 1))[:, 0]
        l_1 = torch.relu(m_z + Lz * self.r0 + dl - zw).mean()
        boxes = self._boxes()
        box = self.box_losses(*boxes) if boxes is not None else self._no_box_loss(zc)
        return {"b": l_b, "c": l_c, "d": l_d, "match": l_match, "in": l_2, "out": l_4, "init": l_1, **box} | {
            "Lz": Lz,
            "LK": LK,
        }

    def train_steps(self, count: int, deadline: float = float("inf")) -> dict[str, float]:
        last = {}
        for _ in range(count):
            raise_if_stopped()
            if time.perf_counter() > deadline:
                break
            phase_v = (self.iteration // self.cfg.period) % 2 == 1
            L = self.losses()
            if phase_v:
                loss = L["init"] + L["in"] + L["out"] + L["d"] + 10 * L["box"] + 1e-4 * L["Lz"]
                opt = self.opt_z
            else:
                loss = 10 * (L["c"] + L["b"] + L["box"]) + L["d"]
                loss = loss + 0.1 * L["match"] + 1e-4 * L["LK"]
                opt = self.opt_k
            opt.zero_grad()
            loss.backward()
            opt.step()
            self.iteration += 1
            last = {k: float(v.detach()) for k, v in L.items()} | {"phase": "V" if phase_v else "K"}
        return last

    # ------------------------------------------------------------------------------ rounds

    def exported(self) -> tuple[Network, Network]:
        return float32_network(self.z.export()), float32_network(self.k.export())

    def round_problem(self) -> tuple[Problem, tuple | None]:
        """The certifier's problem with the current (float32) networks, and for adaptive cells the split
        weights measured on them, as the export writes them (so nsr-certify builds the same tree)."""
        z, k = self.exported()
        zb, kb = lipschitz_bounds(z), lipschitz_bounds(k)
        p = self.problem.with_networks(z, k, zb.used, kb.used)
        weights = None
        if p.refine is not None:
            weights = tuple(split_weights(p))
            p = dataclasses.replace(p, refine=dataclasses.replace(p.refine, weights=np.asarray(weights)))
        return p, weights

    def certify_round(
        self, collect: int = 5000, deadline: float = float("inf"), progress: Callable[[str], None] | None = None
    ) -> RoundResult:
        """C2 and C3 as nsr-certify runs them (same bound levels), block by block until ``deadline``
        (perf_counter seconds): a cut round is incomplete and never a pass."""
        t0 = time.perf_counter()
        cfg, t, s = self.cfg, self.t, self.s
        p, weights = self.round_problem()
        slack = self.output_slack(p)
        zb_used, kb_used = p.Lz, p.LK
        self.k_rounding = p.k_error  # what the deployed float32 K may differ by: the losses aim past it
        c2 = check_c2(p, cfg.chunk_size)
        p, c2 = self.refine_initial(p, c2, progress or (lambda s: None))
        failed, pairs, done = 0, 0, 0
        sub = {"b_domain": 0, "c_output": 0, "d_relation": 0}
        last_say = time.perf_counter()
        tasks = self._round_tasks(self.rng.permutation(len(self.round_blocks)))
        fails_of: dict[int, list] = {}  # by block: the round's data do not depend on which worker ran first
        for i, res in self._round_blocks(p, weights, tasks, collect, deadline):
            failed += res.failed_pairs
            pairs += res.pairs - res.exempt
            fails_of[i] = res.failures
            for name in sub:
                sub[name] += res.tally(name).failed
            done += 1
            if progress is not None and time.perf_counter() - last_say > 30:
                last_say = time.perf_counter()
                progress(
                    f"  checking: {done:,} of {len(tasks):,} blocks, {failed:,} of {pairs:,} pairs fail so far, "
                    f"{time.perf_counter() - t0:.0f} s"
                )
        complete = done == len(tasks)
        fails = [f for i in sorted(fails_of) for f in fails_of[i]]
        F = np.concatenate(fails) if fails else np.zeros((0, 2 * (t.n + s.n + s.m)))  # boxes: centres, half-widths
        if len(F) > collect:
            F = F[self.rng.choice(len(F), collect, replace=False)]
        c2f = int(c2.counts["failed"])
        rr = RoundResult(
            self.iteration,
            time.perf_counter() - t0,
            complete and self.round_complete and c2f == 0 and failed == 0 and slack < cfg.epsilon,
            c2f,
            failed,
            pairs,
            slack < cfg.epsilon,
            zb_used,
            kb_used,
            F,
            complete,
            sub,
            weights,
        )
        self.history.append(rr)
        if len(F):
            self.ce = np.concatenate([self.ce, F])[-cfg.counterexamples :]
        if self.best is None or rr.score < self.best[0]:
            self.best = (rr.score, copy.deepcopy(self.z), copy.deepcopy(self.k), len(self.history) - 1)
        return rr

    def output_slack(self, p: Problem) -> float:
        """C0's output slack, as check_c0 computes it: of the root cells on a uniform grid, of the finest
        leaves the refinement allows with adaptive cells (a root cell too wide is split, not a failure)."""
        t, s = self.t, self.s
        if p.refine is not None:
            return self._finest_slack(p)
        return M.output_slack(t.lipschitz, s.lipschitz, self.r, self.rho_j, self.r)

    def _round_tasks(self, order: np.ndarray) -> list[tuple[int, int]]:
        """The round's blocks in ``order``; with adaptive cells the first is split into a probe (one root
        cell, a whole tree) and the rest, so the probe timed in this process commits little of the budget
        (a round adds up its blocks order-free, so how they are cut does not change its verdict). A
        uniform block's cost is bounded by its rows: it is its own probe."""
        blocks = [self.round_blocks[i] for i in order]
        if not blocks or self.problem.refine is None:
            return blocks
        a, b = blocks[0]
        return ([(a, a + 1), (a + 1, b)] if a + 1 < b else [(a, b)]) + blocks[1:]

    def _round_blocks(
        self, p: Problem, weights: tuple | None, tasks: list[tuple[int, int]], collect: int, deadline: float
    ) -> Iterator:
        """``(position, result)`` of the round's ``tasks`` until ``deadline``, in the order they finish.
        The probe (the first task) runs here and is timed; when the rest would take longer than
        POOL_MIN_SECONDS, the networks are exported as a certificate and the rest run on nsr-certify's
        worker pool (``workers``; one on a one-core machine), which rebuilds the problem from those files
        (the certificate nsr-certify will check) and is stopped at the deadline; else they run here."""
        cfg = self.cfg
        if not tasks or time.perf_counter() > deadline:
            return
        t0 = time.perf_counter()
        yield 0, c3_block(p, *tasks[0], cfg.chunk_size, collect=collect)  # adaptive when the config asks
        per_cell = (time.perf_counter() - t0) / max(tasks[0][1] - tasks[0][0], 1)
        rest = tasks[1:]
        if per_cell * sum(b - a for a, b in rest) < POOL_MIN_SECONDS:
            for i, (a, b) in enumerate(rest, 1):
                raise_if_stopped()
                if time.perf_counter() > deadline:
                    return
                yield i, c3_block(p, a, b, cfg.chunk_size, collect=collect)
            return
        from certifier.load import load
        from certifier.run.backends import WorkerSetupError, local_pool
        from certifier.run.engine import payload_of
        from trainer.export import export

        workers = max(1, min(cfg.workers or os.cpu_count() or 1, len(rest)))
        with tempfile.TemporaryDirectory(prefix="nsr-round-") as folder:
            model, manifest = export(self, self.pair, folder, 0.0, weights=weights)
            payload = payload_of(load(model, manifest), p)
            jobs = {i: (a, b, cfg.chunk_size, collect) for i, (a, b) in enumerate(rest, 1)}
            try:
                for item in local_pool(payload, jobs, workers, deadline=deadline):
                    raise_if_stopped()
                    yield item
            except (BrokenProcessPool, WorkerSetupError) as exc:
                raise RoundFailed(
                    f"the round's worker pool failed ({exc}); a worker that could not start says why "
                    "(nsr's code changed on disk since this run started, say)"
                ) from None

    def restore_best(self) -> RoundResult | None:
        """The best round's networks (a copy: restarts may have changed the architecture)."""
        if self.best is None:
            return None
        self.z, self.k = copy.deepcopy(self.best[1]), copy.deepcopy(self.best[2])
        return self.history[self.best[3]]

    # ------------------------------------------------------------------------------ checkpoints

    def save(self, path: Path) -> None:
        state = {
            "config": self.cfg.to_json(),
            "restarts": self.restarts,
            "restart_round": self.restart_round,
            "z": self.z.state_dict(),
            "k": self.k.state_dict(),
            "opt_z": self.opt_z.state_dict(),
            "opt_k": self.opt_k.state_dict(),
            "iteration": self.iteration,
            "ce": self.ce,
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "history": [dataclasses.replace(h, failures=np.zeros((0, 0))) for h in self.history],
            "best": self.best,
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        write_bytes_atomic(path, buf.getvalue())

    def load(self, path: Path) -> None:
        state = torch.load(path, weights_only=False, map_location=self.device)
        self.restarts = state.get("restarts", 0)
        self.restart_round = state.get("restart_round", 0)
        self.init_networks()
        self.z.load_state_dict(state["z"])
        self.k.load_state_dict(state["k"])
        self.opt_z.load_state_dict(state["opt_z"])
        self.opt_k.load_state_dict(state["opt_k"])
        self.iteration = state["iteration"]
        ce = state["ce"]
        if ce.shape[1] == self.ce.shape[1] // 2:  # a checkpoint of before the boxes: centres only
            ce = np.concatenate([ce, np.zeros_like(ce)], axis=1)
        self.ce = ce
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]
        self.best = state["best"]


def narrowed(system: System, box: list[list[float]] | None, key: str = "source_box") -> System:
    """The system on a smaller box (``source_box``, ``target_box``): its initial set cut to the box. The
    box must lie inside the case's (where the dynamics and constants are declared)."""
    if box is None:
        return system
    which = key.split("_")[0]
    if len(box) != system.n:
        raise SettingError(f"{key} has {len(box)} dimensions, the {which} has {system.n}")
    new = Box([b[0] for b in box], [b[1] for b in box])
    if not system.states.contains(new):
        raise SettingError(f"{key} {new} is not inside the case's {which} box {system.states}")
    lo, hi = np.maximum(system.initial.low, new.low), np.minimum(system.initial.high, new.high)
    if np.any(lo > hi):
        raise SettingError(f"{key} {new} does not meet the {which}'s initial set {system.initial}")
    return dataclasses.replace(system, states=new, initial=Box(lo, hi))


def guessed_target_box(cfg: TrainConfig, target: System, source: System) -> list[list[float]] | None:
    """Where no target box is set: the target states the first linear guess's relation reaches from
    the source box (``LinearGuess.target_reach``), widened by a root cell and a tenth of its half-width
    for the successors' room, inside the case's X. None when there is no guess or it saves nothing.
    Only a setting: the certificate names the box, and every check runs on it."""
    g = initial_guess(cfg, target, source, 0)
    reach = None if g is None else g.target_reach((source.states.low, source.states.high))
    if reach is None:
        return None
    lo, hi = reach
    room = cfg.state_step + 0.1 * (hi - lo) / 2
    lo = np.maximum(np.floor((lo - room) * 1000) / 1000, target.states.low)  # outward to 0.001
    hi = np.minimum(np.ceil((hi + room) * 1000) / 1000, target.states.high)
    if np.all(lo <= target.states.low) and np.all(hi >= target.states.high):
        return None
    return [[float(a), float(b)] for a, b in zip(lo, hi)]


GUESS_LAMBDAS = (0.5, 0.3, 0.7)  # the closed loop's contraction per restart of the linear guess


def initial_guess(cfg: TrainConfig, target: System, source: System, restart: int) -> LinearGuess | None:
    """The linear guess for restart ``restart`` (None: random weights), as ``cfg.init`` asks."""
    if cfg.init == "random" or not cfg.skip or restart >= len(GUESS_LAMBDAS):
        return None
    try:
        g = linear_guess(target, source, cfg.epsilon, lam=GUESS_LAMBDAS[restart])
    except (np.linalg.LinAlgError, ValueError):
        g = None
    if g is None or not np.all(np.isfinite(g.gains)) or not np.all(np.isfinite(g.faces)):
        if cfg.init == "linear":
            raise SettingError("init = linear: the linearised pair has no finite Girard-Pappas interface")
        return None
    if cfg.init == "auto" and g.residual > 1e-6 * max(1.0, float(np.abs(g.gains).max())):
        return None  # the linearised systems do not match: the guess would not be a simulation
    return g


ADVICE = {
    "c2": "C2 (initial cells related to a witness): shrink initial_step, or the source box (source_box)",
    "slack": "C0's output slack L_h L_x r + ... of the smallest cells is at least epsilon: shrink state_step "
    "and input_step (or min_state_step and min_input_step with adaptive cells)",
    "b_domain": "C3 (b) successors inside X: widen the target's box in the case, or {finer}",
    "c_output": "C3 (c) outputs within epsilon: {finer}, or raise epsilon",
    "d_relation": "C3 (d) successors related: {finer}, or the source box",
}
FINER = "shrink min_state_step / min_input_step"  # C3's advice with adaptive cells, and without:
FINER_UNSET = (
    "set min_state_step and min_input_step (adaptive cells: failing cells split down to them; "
    "examples/pair_msd.py uses a sixteenth of state_step and input_step)"
)


def advice(tr: Trainer, rr: RoundResult) -> str:
    """What failed in a round, the dominant term of its margin and which setting shrinks it (one line)."""
    if rr.passed:
        return "all checks pass"
    if not rr.complete:
        return "the round was cut by the budget (not a pass): raise max_minutes, or shrink the source box"
    t, s = tr.t, tr.s
    kappa = rr.LK * max(tr.r, tr.rho_j)
    terms = {
        "L_h L_x r (target cell radius)": t.lipschitz.h * t.lipschitz.x * tr.r,
        "L_h L_u L_K r (K's variation over a cell)": t.lipschitz.h * t.lipschitz.u * kappa,
        "L_h^ (L_x^ r + L_u^ rho) (source cell radius)": s.lipschitz.h
        * (s.lipschitz.x * tr.r + s.lipschitz.u * tr.rho_j),
    }
    dom = max(terms, key=terms.get)
    if rr.c2_failed:
        what = f"{rr.c2_failed} initial cells fail: {ADVICE['c2']}"
    elif not rr.slack_ok:
        what = ADVICE["slack"]
    else:
        name = max(rr.sub_failed, key=rr.sub_failed.get) if rr.sub_failed else "c_output"
        finer = FINER if tr.cfg.min_state_step is not None else FINER_UNSET
        what = f"{rr.sub_failed.get(name, 0):,} pairs fail {ADVICE[name].format(finer=finer)}"
    return f"{what}; dominant root-cell term {dom} = {terms[dom]:.3g} (epsilon {tr.cfg.epsilon:g})"


def train(
    cfg: TrainConfig,
    pair: Pair,
    on_round: Callable[[RoundResult, dict], None] | None = None,
    resume: Path | None = None,
    checkpoint: Path | None = None,
    say: Callable[[str], None] = lambda s: None,
    deadline: float | None = None,
    reserve: float | None = None,
) -> Trainer:
    """Run rounds until an in-process PASS, ``max_rounds`` or the budget; keep the best attempt.

    ``deadline`` (perf_counter seconds; default: now + max_minutes) bounds everything here, checks
    included; ``reserve`` seconds before it are left for the export. On Ctrl-C (KeyboardInterrupt) the
    loop stops, ``interrupted`` is set, and the best attempt and a checkpoint are still there."""
    start = time.perf_counter()
    if deadline is None:
        deadline = start + cfg.max_minutes * 60
    if reserve is None:
        reserve = min(30.0, 0.1 * cfg.max_minutes * 60)
    work_until = deadline - reserve
    tr = Trainer(cfg, pair)
    tr.interrupted = False
    tr.failed = None
    if tr.coordinates is not None:
        pi = np.array(tr.coordinates.inverse)[: tr.t.n, : tr.s.n]
        say(
            f"C3's root cells (nsr-certify's cover): {tr.tcover.candidates:,} boxes of xi = (x_hat, x - Pi x_hat), "
            f"Pi = {pi.tolist()}; training cells are boxes of (x, x_hat), below"
        )
    say(
        f"T-cover: {tr.train_cover.candidates:,} candidate cells, {len(tr.cx):,} held for training"
        + (" (a sample of the cover)" if tr.cover_sampled else "")
        + f"; {len(tr.uc):,} input cells"
    )
    say(
        "start: "
        + (
            f"the linear (Girard-Pappas) guess, lambda {tr.guess.lam:g}, {len(tr.guess.bounds)} relation faces"
            if tr.guess is not None
            else "random weights"
        )
    )
    saturation = tr.guess_saturation()
    if saturation:
        say(saturation)
    say(
        {
            "bound": "failing leaves train as boxes, bounded as nsr-certify's closed-loop level bounds them",
            "estimate": "failing leaves train as boxes, to first order (an estimate: the case's code does not run "
            f"on affine forms: {tr.box_bound_why})",
            "off": "uniform cells (no minimum steps): failing cells train at their centres with the Lipschitz "
            "radii nsr-certify checks them with",
        }[tr.box_bound]
    )
    if cfg.sources.get("target_box") == "trainer":
        say(
            f"target box {cfg.target_box} (trainer: where the guess's relation reaches from the source box, "
            "plus a root cell and 10%; set target_box to choose another)"
        )
    if not tr.round_complete:
        say(
            f"in-process rounds check {len(tr.round_blocks):,} sampled blocks of the cover (they can never report a PASS)"
        )
    if resume is not None:
        tr.load(resume)
    rounds = len(tr.history)
    try:
        first = tr.guess is not None and resume is None
        while True:
            # A guess is checked as it is before any step (it may certify already).
            last = {"phase": "guess"} if first else tr.train_steps(cfg.round_every, work_until)
            first = False
            raise_if_stopped()
            rr = tr.certify_round(deadline=work_until, progress=say)
            rounds += 1
            if checkpoint is not None:
                tr.save(checkpoint)
            if on_round:
                on_round(rr, last)
            say("  " + advice(tr, rr))
            if rr.passed or rounds >= cfg.max_rounds or time.perf_counter() >= work_until:
                break
            why = tr.collapsed()
            if why is not None:
                say(f"  collapse: {why}; restarting from another guess")
                tr.restart()
                first = tr.guess is not None
    except RoundFailed as exc:
        tr.failed = str(exc)
        say(f"round failed: {exc}; writing the best attempt so far and a checkpoint")
        if checkpoint is not None:
            tr.save(checkpoint)
    except (KeyboardInterrupt, Terminated) as exc:  # Ctrl-C, or SIGTERM (a CI job's timeout, a supervisor)
        tr.interrupted, tr.stopped_by = True, type(exc)
        say(
            ("interrupted" if isinstance(exc, KeyboardInterrupt) else "terminated")
            + ": writing the best attempt so far and a checkpoint"
        )
        if checkpoint is not None:
            tr.save(checkpoint)
    tr.restore_best()
    return tr
