"""The covers of the spec, streamed in blocks and never materialised whole.

A grid over a box shrinks the requested step per dimension so the cells tile the box exactly
(``counts = ceil(width / step)``); cell centres lie inside the box, the half-width r of a cell is the
largest per-dimension half-width (the spec's scalar r).

The T-cover keeps the cells of the X x Xh grid that may meet T = {||h(x) - hh(xh)|| <= eps}:
``||h(x_i) - hh(xh_i)|| <= eps + (L_h + L_hh) r``. When both outputs are coordinate projections, only
a window of target output coordinates around the source's is enumerated (``mode = "projection"``);
otherwise the full product grid is filtered block by block (``mode = "filter"``). The kept cells are
the same either way (a test checks it); only the work differs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cases.system import Box, System
from certifier import margins as M


@dataclass(frozen=True)
class AxisGrid:
    """A grid of cells tiling a box: ``counts`` cells per dimension of width ``steps``."""

    low: np.ndarray
    steps: np.ndarray
    counts: np.ndarray

    @staticmethod
    def over(box: Box, step: float) -> AxisGrid:
        width = box.width
        counts = np.maximum(1, np.ceil(width / step - 1e-9)).astype(np.int64)
        return AxisGrid(box.low.copy(), width / counts, counts)

    @property
    def size(self) -> int:
        return math.prod(int(c) for c in self.counts)  # Python ints: no overflow on huge grids

    @property
    def radius(self) -> float:
        """The largest half-width, widened by a few ulps of the box's magnitude: cell centres are
        computed in float64, and the cells around the computed centres must still cover the box."""
        mag = float(np.max(np.maximum(np.abs(self.low), np.abs(self.low + self.steps * self.counts))))
        r = float(np.max(self.steps)) / 2.0 * (1.0 + 4 * M.EPS) + 4 * M.EPS * mag
        return float(np.nextafter(r, np.inf))

    def centres(self, idx: np.ndarray) -> np.ndarray:
        return self.low + (idx + 0.5) * self.steps

    def split_dims(self) -> np.ndarray:
        """The dimensions a finer grid halves: those of positive width (a zero-width one stays one cell)."""
        return self.steps > 0

    def finer(self, level: int) -> AxisGrid:
        """The grid of ``level`` halvings of every positive step: cell i of this grid is exactly the union
        of the finer cells 2^level i + j, 0 <= j < 2^level along each halved dimension. Exact in binary
        while the steps stay normal floats, which ``formats.manifest.MIN_STEP`` (checked on every
        manifest step and box) and ``certifier.problem.initial_levels`` keep them."""
        div = np.where(self.split_dims(), 2.0**level, 1.0)
        out = AxisGrid(self.low, self.steps / div, self.counts * div.astype(np.int64))
        if not np.array_equal(out.steps * div, self.steps):
            raise ValueError("a finer grid's steps are not exact (subnormal widths)")
        return out

    def all_centres(self) -> np.ndarray:
        idx = np.stack(np.unravel_index(np.arange(self.size), tuple(self.counts)), axis=-1)
        return self.centres(idx)

    def to_json(self) -> dict:
        return {"counts": self.counts.tolist(), "steps": self.steps.tolist(), "half_width": self.radius}


class TCover:
    """Blocks of T-cover cells: ``cells(block)`` gives (multi-indices, target centres, source centres)."""

    def __init__(self, target: System, source: System, state_step: float, epsilon: float) -> None:
        self.target, self.source = target, source
        self.n, self.nh = target.n, source.n
        self.grid = AxisGrid.over(
            Box(np.r_[target.states.low, source.states.low], np.r_[target.states.high, source.states.high]), state_step
        )
        self.r = self.grid.radius
        self.window = M.keep_window(epsilon, target.lipschitz, source.lipschitz, self.r)
        ct, cs = target.output_coords, source.output_coords
        self.mode = "projection" if ct is not None and cs is not None else "filter"
        if self.mode == "projection":
            self.out_t = list(ct)  # target dims enumerated in a window
            self.out_s = [self.n + c for c in cs]  # the source dims they follow
            self.free = [d for d in range(self.n + self.nh) if d not in self.out_t]
            # Enumerate a little wider than the keep window (its rounding allowance; outputs are
            # coordinates here, so their magnitude is at most the box's): keep() decides exactly.
            mag = float(np.max(np.abs(np.r_[self.grid.low, self.grid.low + self.grid.steps * self.grid.counts])))
            slack = (2 * M.CASE_ULPS + M.ARITH_ULPS) * M.EPS * (4 * mag + self.window) * 2
            self.enum_window = self.window + slack
            self.widths = [self._window_cells(d) for d in self.out_t]
        else:
            self.out_t, self.out_s, self.widths = [], [], []
            self.free = list(range(self.n + self.nh))
        self.base_counts = tuple(int(self.grid.counts[d]) for d in self.free)
        self.base_size = math.prod(self.base_counts)
        self.per_base = math.prod(self.widths)

    def _window_cells(self, d: int) -> int:
        """How many cells of target dimension ``d`` a window is enumerated over: those a window of
        half-width ``enum_window`` can meet (plus one either side), never more than the dimension has
        (``cells`` then starts the window inside the grid). A box of width 0 there has one cell of width
        0: its window is that cell (nothing to divide by)."""
        count, step = int(self.grid.counts[d]), float(self.grid.steps[d])
        if step == 0.0:
            return count
        cells = 2 * self.enum_window / step
        return count if not cells < count else min(count, int(math.floor(cells)) + 3)

    @property
    def candidates(self) -> int:
        """Cells enumerated before the exact filter (an upper bound on the cover's size)."""
        return self.base_size * self.per_base

    def blocks(self, chunk: int) -> list[tuple[int, int]]:
        if self.base_size >= 2**62:
            raise OverflowError(f"the cover has {self.candidates:.3g} candidate cells: too many to enumerate")
        per = max(1, chunk // self.per_base)
        return [(s, min(s + per, self.base_size)) for s in range(0, self.base_size, per)]

    def cells(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        base = np.stack(np.unravel_index(np.arange(start, stop, dtype=np.int64), self.base_counts), axis=-1)
        m = base.shape[0]
        idx = np.zeros((m, self.n + self.nh), dtype=np.int64)
        idx[:, self.free] = base
        if self.mode == "projection":
            offsets = np.stack(np.meshgrid(*[np.arange(w) for w in self.widths], indexing="ij"), -1).reshape(
                -1, len(self.widths)
            )
            idx = np.repeat(idx, offsets.shape[0], axis=0)
            for k, (dt, ds) in enumerate(zip(self.out_t, self.out_s)):
                count = int(self.grid.counts[dt])
                if self.grid.steps[dt] == 0.0:  # one cell of width 0: the window is it
                    first = np.zeros(len(idx), dtype=np.int64)
                else:
                    src_c = self.grid.low[ds] + (idx[:, ds] + 0.5) * self.grid.steps[ds]
                    start = np.floor((src_c - self.enum_window - self.grid.low[dt]) / self.grid.steps[dt] - 0.5) - 1
                    # A window starting before the grid starts at its first cell instead: it is at most
                    # ``count`` cells wide, so it still holds every cell of the window it replaces that
                    # exists (more candidates at most; keep() decides exactly).
                    first = np.clip(start, 0, count).astype(np.int64)
                idx[:, dt] = first + np.tile(offsets[:, k], m)
            ok = np.all((idx[:, self.out_t] >= 0) & (idx[:, self.out_t] < self.grid.counts[self.out_t]), axis=1)
            idx = idx[ok]
        c = self.grid.centres(idx)
        x, xh = c[:, : self.n], c[:, self.n :]
        keep = self.keep(x, xh)
        return idx[keep], x[keep], xh[keep]

    def keep(self, x: np.ndarray, xh: np.ndarray) -> np.ndarray:
        """Cells that may meet T, with a rounding allowance; non-finite outputs are kept (and fail C3)."""
        hx, hxh = self.target.output(x, np), self.source.output(xh, np)
        d = np.max(np.abs(hx - hxh), axis=1)
        allow = M.case_rounding(hx, x) + M.case_rounding(hxh, xh)
        allow = allow + M.arithmetic(d, self.window, np.max(np.abs(hx), axis=1), np.max(np.abs(hxh), axis=1))
        return ~(d > self.window + allow) | ~np.isfinite(d)

    def to_json(self) -> dict:
        return {
            "mode": self.mode,
            "grid": self.grid.to_json(),
            "half_width": self.r,
            "keep_window": self.window,
            "candidates": self.candidates,
        }


class CoordinateCover:
    """The root cells in relation coordinates (spec v1.6): the grid over Xi (``certifier.cover.coordinates``),
    keeping every cell whose parallelepiped's bounding box meets X x X_hat (a cell that misses it holds
    no point of R); whether a cell may meet T is decided per cell by C3 (``certifier.cover.refine``), on its
    bounding box and on its form. ``cells`` gives (multi-indices, target and source centres of the
    clipped bounding boxes), the interface of :class:`TCover`."""

    mode = "coordinates"

    def __init__(self, frame, state_step: float) -> None:
        self.frame = frame
        self.grid = AxisGrid.over(frame.root, state_step)
        self.n, self.nh = frame.n, frame.nh
        hw = np.full(self.grid.steps.size, self.grid.radius)
        self.r = float(np.max(frame.half_widths(hw)))  # any leaf's bounding box is at most this wide

    @property
    def candidates(self) -> int:
        return self.grid.size

    def blocks(self, chunk: int) -> list[tuple[int, int]]:
        if self.grid.size >= 2**62:
            raise OverflowError(f"the cover has {self.candidates:.3g} candidate cells: too many to enumerate")
        return [(s, min(s + chunk, self.grid.size)) for s in range(0, self.grid.size, max(1, chunk))]

    def cells(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        idx = np.stack(np.unravel_index(np.arange(start, stop, dtype=np.int64), tuple(self.grid.counts)), axis=-1)
        hw = np.full((len(idx), self.grid.steps.size), self.grid.radius)
        c, _, empty = self.frame.clipped(*self.frame.boxes(self.grid.centres(idx), hw))
        keep = ~empty
        return idx[keep], c[keep, : self.n], c[keep, self.n :]

    def to_json(self) -> dict:
        return {
            "mode": self.mode,
            "grid": self.grid.to_json(),
            "half_width": self.r,
            "candidates": self.candidates,
            "coordinates": self.frame.to_json(),
        }


def t_cover(target: System, source: System, grid, epsilon: float, refine: bool = True):
    """The cover C3 runs on: in relation coordinates when the manifest's ``grid`` names them and cells are
    adaptive (``--refine off`` checks the uniform grid over X x X_hat of spec v1.1, which does not use
    them), else the T-cover over X x X_hat."""
    if refine and getattr(grid, "coordinates", None) is not None:
        from certifier.cover.coordinates import Frame

        return CoordinateCover(
            Frame.of(grid.coordinates, target.states, source.states, grid.state_step), grid.state_step
        )
    return TCover(target, source, grid.state_step, epsilon)


@dataclass(frozen=True)
class Grids:
    """The discretisation as grids, nothing enumerated: built once, right after loading, and used by C0,
    the cost estimate, the paper's conditions and the problem the grid checks run on."""

    state: AxisGrid  # over X x Xh (the T-cover's grid)
    inputs: AxisGrid  # over Uh
    initial: AxisGrid  # over Xh0
    witness: AxisGrid | None  # over X0, when the witnesses are a grid
    witness_points: np.ndarray | None

    @staticmethod
    def over(states: Box, source_states: Box, inputs: Box, source_initial: Box, initial: Box, grid) -> Grids:
        """``grid`` is a ``formats.manifest.Grid`` (or anything with its step fields)."""
        joint = Box(np.r_[states.low, source_states.low], np.r_[states.high, source_states.high])
        points = None if grid.witness_points is None else np.asarray(grid.witness_points, dtype=np.float64)
        return Grids(
            AxisGrid.over(joint, grid.state_step),
            AxisGrid.over(inputs, grid.input_step),
            AxisGrid.over(source_initial, grid.initial_step),
            None if grid.witness_step is None else AxisGrid.over(initial, grid.witness_step),
            points,
        )

    @staticmethod
    def of_manifest(m) -> Grids:
        return Grids.over(m.target.states, m.source.states, m.source.inputs, m.source.initial, m.target.initial, m.grid)

    @property
    def r(self) -> float:
        return self.state.radius

    @property
    def rho(self) -> float:
        return self.inputs.radius

    @property
    def r0(self) -> float:
        return self.initial.radius

    @property
    def witness_count(self) -> int:
        return (0 if self.witness_points is None else len(self.witness_points)) + (
            0 if self.witness is None else self.witness.size
        )

    def witnesses(self) -> np.ndarray:
        parts = [
            a
            for a in (self.witness_points, None if self.witness is None else self.witness.all_centres())
            if a is not None
        ]
        return np.concatenate(parts) if len(parts) > 1 else parts[0]


def witnesses(initial: Box, step: float | None, points) -> np.ndarray:
    """The witness set: explicit points, or the centres of a grid over X0 (or both)."""
    parts = []
    if points is not None:
        parts.append(np.asarray(points, dtype=np.float64))
    if step is not None:
        parts.append(AxisGrid.over(initial, step).all_centres())
    return np.concatenate(parts) if len(parts) > 1 else parts[0]
