"""The problem the grid checks run on: covers, centres, networks and rounding bounds, built once from a
loaded certificate (``plan``), from a manifest and a pair (``build_problem``, what a worker rebuilds from
the shipped files), or from systems and steps (``Problem.over``, the trainer's rounds).

It sits below the checks, the engine and the backends (each imports it, it imports none of them), so
the certifier's modules import in one direction: problem -> refine -> bounds and relaxations.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cases.system import System
from certifier.bounds.lipschitz import Bounds
from certifier.bounds.rounding import Rounding, network_rounding
from certifier.cover.grids import AxisGrid, CoordinateCover, Grids, TCover, t_cover
from certifier.cover.refine import Refinement, split_weights
from certifier.load import Loaded, with_spec
from formats.manifest import MAX_LEVELS, MIN_STEP
from formats.network import Network


@dataclass
class Problem:
    """Everything the grid checks need, built from the loaded files once C1 has passed."""

    target: System
    source: System
    z: Network
    k: Network
    Lz: float
    LK: float
    eps: float
    delta: float
    tcover: TCover | CoordinateCover
    ugrid: AxisGrid
    ucentres: np.ndarray
    rho: float
    s0grid: AxisGrid
    r0: float
    witnesses: np.ndarray
    rounding: Rounding
    refine: Refinement | None = None  # adaptive cells (None: the uniform grid, as in spec v1.1)
    c2_levels: int = 0  # adaptive initial cells: C2 may halve an initial cell this many times (spec v1.5)

    @property
    def z_error(self) -> float:
        return self.rounding.z_error

    @property
    def k_error(self) -> float:
        return self.rounding.k_error

    @staticmethod
    def over(
        target: System,
        source: System,
        z: Network,
        k: Network,
        Lz: float,
        LK: float,
        eps: float,
        delta: float,
        state_step: float,
        input_step: float,
        initial_step: float,
        witness_step: float | None,
        witness_points=None,
        min_state_step: float | None = None,
        min_input_step: float | None = None,
        min_initial_step: float | None = None,
        coordinates=None,
    ) -> Problem:
        """The covers of the spec for these systems and steps (used by the certifier and the trainer),
        and the networks' rounding bounds on the boxes the checks use (FormatError when out of range).
        With a minimum step, C3 refines the root cells adaptively (weights 1 until measured), in the
        relation coordinates ``coordinates`` (a manifest ``Coordinates``) when given."""
        from formats.manifest import Grid

        grid = Grid(
            state_step,
            input_step,
            initial_step,
            witness_step,
            witness_points,
            min_state_step,
            min_input_step,
            min_initial_step=min_initial_step,
            coordinates=coordinates,
        )
        grids = Grids.over(target.states, source.states, source.inputs, source.initial, target.initial, grid)
        adaptive = min_state_step is not None or min_input_step is not None or min_initial_step is not None
        return Problem.on(target, source, z, k, Lz, LK, eps, delta, grids, state_step, grid if adaptive else None)

    @staticmethod
    def on(
        target,
        source,
        z,
        k,
        Lz: float,
        LK: float,
        eps: float,
        delta: float,
        grids: Grids,
        state_step: float,
        refine_grid=None,
        bounds: str = "closed-loop",
    ) -> Problem:
        """The problem on grids already built (``Grids``): the T-cover, the centres, the rounding bounds.
        With ``refine_grid`` (a manifest ``Grid``), C3 refines the root cells adaptively."""
        if refine_grid is not None:
            tcover = t_cover(target, source, refine_grid, eps)
        else:
            tcover = TCover(target, source, state_step, eps)
        refine = None
        if refine_grid is not None:
            frame = getattr(tcover, "frame", None)
            refine = Refinement.of(tcover.grid, grids.inputs, target.n, source.n, refine_grid, bounds, frame)
        p = Problem(
            target=target,
            source=source,
            z=z,
            k=k,
            Lz=Lz,
            LK=LK,
            eps=eps,
            delta=delta,
            tcover=tcover,
            ugrid=grids.inputs,
            ucentres=grids.inputs.all_centres(),
            rho=grids.rho,
            s0grid=grids.initial,
            r0=grids.r0,
            witnesses=grids.witnesses(),
            rounding=network_rounding(z, k, target, source, _source_reach(source, tcover.r, grids.rho, delta)),
            refine=refine,
            c2_levels=0 if refine_grid is None else initial_levels(grids.initial, refine_grid.min_initial_step),
        )
        return p if refine is None else dataclasses.replace(p, refine=refine.for_problem(p))

    def with_networks(self, z: Network, k: Network, Lz: float, LK: float) -> Problem:
        """The same covers with other networks (the trainer's rounds); rounding bounds recomputed."""
        reach = _source_reach(self.source, self.tcover.r, self.rho, self.delta)
        rounding = network_rounding(z, k, self.target, self.source, reach)
        p = dataclasses.replace(self, z=z, k=k, Lz=Lz, LK=LK, rounding=rounding)
        return p if p.refine is None else dataclasses.replace(p, refine=p.refine.for_problem(p))

    def zval(self, x: np.ndarray, xh: np.ndarray) -> np.ndarray:
        return self.z.forward(np.concatenate([x, xh], axis=1))[:, 0]

    def interface(self, x: np.ndarray, xh: np.ndarray, uh: np.ndarray) -> np.ndarray:
        """K in float64, as the checks evaluate it."""
        return self.k.forward(np.concatenate([x, xh, uh], axis=1))


def initial_levels(grid: AxisGrid, min_step: float | None) -> int:
    """How many times C2 may halve the initial cells: while the widest step stays at least ``min_step``
    and every halved step stays at least ``MIN_STEP`` (a normal float with room: the children then tile
    their parent exactly)."""
    along = grid.split_dims()
    if min_step is None or not np.any(along):
        return 0
    widest, narrowest, levels = float(np.max(grid.steps)), float(np.min(grid.steps[along])), 0
    while (
        levels < MAX_LEVELS and widest / 2.0 ** (levels + 1) >= min_step and narrowest / 2.0 ** (levels + 1) >= MIN_STEP
    ):
        levels += 1
    return levels


def _source_reach(source: System, r: float, rho: float, delta: float) -> float:
    """How far outside Xh a source successor that is not exempt, and its box, can reach: 2 rho_hat + 2 delta
    (with room for rounding). z is compared there, so its rounding bound must cover it."""
    rhoh = source.lipschitz.x * r + source.lipschitz.u * rho
    return 2.0 * (rhoh + delta) * (1 + 1e-6) + 1e-9 * (
        1.0 + float(np.max(np.abs(source.states.high - source.states.low)))
    )


def build_problem(
    m, pair, z: Network, k: Network, Lz: float, LK: float, refine: bool, bounds: str = "closed-loop", grids=None
) -> Problem:
    """The manifest's problem (covers, centres, rounding bounds) for the pair and networks; ``grids``:
    those already built from this manifest (else built here)."""
    target, source = with_spec(pair.target, m.target), with_spec(pair.source, m.source)
    grids = Grids.of_manifest(m) if grids is None else grids
    return Problem.on(
        target, source, z, k, Lz, LK, m.epsilon, m.delta, grids, m.grid.state_step, m.grid if refine else None, bounds
    )


def plan(loaded: Loaded, zb: Bounds, kb: Bounds, refine: bool, bounds: str = "closed-loop") -> Problem:
    """The loaded certificate's problem, on the grids built at loading."""
    return build_problem(
        loaded.manifest, loaded.pair, loaded.z, loaded.k, zb.used, kb.used, refine, bounds, grids=loaded.grids
    )


def block_cells(p: Problem, chunk: int) -> int:
    """T-cover cells per block: ``chunk`` on the uniform grid (each cell costs one row per input cell,
    batched inside the block); with refinement, about ``chunk`` root pairs (a root costs a whole tree,
    and blocks are what workers share). Results do not depend on it (blocks add up order-free)."""
    return chunk if p.refine is None else max(1, chunk // max(1, len(p.ucentres)))


def write_split_weights(model, manifest, bounds: str = "closed-loop") -> list[float]:
    """Measure the split weights of a certificate on disk (with the bounds of level ``bounds``) and write
    them into its manifest's ``grid.split_weights`` (atomically), as nsr-train's export does."""
    import json
    from pathlib import Path

    from certifier.bounds.lipschitz import lipschitz_bounds
    from certifier.load import load
    from formats.files import write_json_atomic

    loaded = load(model, manifest)
    weights = split_weights(plan(loaded, lipschitz_bounds(loaded.z), lipschitz_bounds(loaded.k), True, bounds))
    doc = json.loads(Path(manifest).read_text())
    doc["grid"]["split_weights"] = weights
    write_json_atomic(Path(manifest), doc)
    return weights
