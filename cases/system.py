"""Systems and pairs: the objects users write their own cases against.

A system is a discrete-time control system S = (X, X0, U, f, h) whose dynamics are written once with
the array module passed in (``xp`` is ``numpy`` or ``torch``), batch-first: states ``(N, n)``, inputs
``(N, m)``, outputs ``(N, l)``. The certifier runs them under numpy, the trainer under torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ArrayModule = Any
StepFn = Callable[[Any, Any, ArrayModule], Any]
OutputFn = Callable[[Any, ArrayModule], Any]
ControllerFn = Callable[[Any, ArrayModule], Any]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``{v : low <= v <= high}`` (closed), stored as float64 arrays."""

    low: np.ndarray
    high: np.ndarray

    def __init__(self, low: Any, high: Any) -> None:
        lo = np.atleast_1d(np.asarray(low, dtype=np.float64)).copy()
        hi = np.atleast_1d(np.asarray(high, dtype=np.float64)).copy()
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError(f"box bounds must be 1-D of equal length, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box bounds must be finite")
        if np.any(lo > hi):
            raise ValueError(f"box low must be <= high, got low={lo.tolist()} high={hi.tolist()}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "low", lo)
        object.__setattr__(self, "high", hi)

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    @property
    def width(self) -> np.ndarray:
        return self.high - self.low

    def contains(self, other: Box) -> bool:
        """True when ``other`` lies inside this box."""
        return bool(np.all(other.low >= self.low) and np.all(other.high <= self.high))

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Uniform samples, shape ``(count, dim)``."""
        return rng.uniform(self.low, self.high, size=(count, self.dim))

    def enlarged(self, margin: float) -> Box:
        return Box(self.low - margin, self.high + margin)

    def to_json(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Box) and np.array_equal(self.low, other.low) and np.array_equal(self.high, other.high)

    def __hash__(self) -> int:
        return hash((tuple(self.low.tolist()), tuple(self.high.tolist())))

    def __repr__(self) -> str:
        return f"Box(low={self.low.tolist()}, high={self.high.tolist()})"


CONSTANT_SETS = "sound (audited, the default) or paper (the paper's declared values, where a case has them)"


@dataclass(frozen=True)
class Lipschitz:
    """Declared infinity-norm Lipschitz constants.

    ``||f(x,u) - f(x',u')|| <= x ||x - x'|| + u ||u - u'||`` on ``X x U`` and
    ``||h(x) - h(x')|| <= h ||x - x'||`` everywhere (outputs are compared at successor points that may
    lie just outside the boxes, so output constants must hold globally).
    """

    x: float
    u: float
    h: float

    def to_json(self) -> dict:
        return {"x": self.x, "u": self.u, "h": self.h}


@dataclass(frozen=True)
class Projection:
    """The output map ``x -> x[:, coords]``, as a type: the certifier may enumerate only the cells near
    the relation for it, because the coordinates and the function cannot disagree (both come from
    ``coords``). A hand-written ``output_fn`` always gets the full, filtered cover."""

    coords: tuple[int, ...]

    def __post_init__(self) -> None:
        coords = tuple(int(c) for c in self.coords)
        object.__setattr__(self, "coords", coords)

    def __call__(self, x: Any, xp: ArrayModule) -> Any:
        return x[:, list(self.coords)]


@dataclass(frozen=True)
class System:
    """One discrete-time control system with declared Lipschitz constants.

    ``output_fn`` is a function ``(x, xp) -> y`` or a :class:`Projection`; for a projection the
    certifier enumerates only the cells near the relation instead of filtering a full grid.
    """

    name: str
    states: Box
    initial: Box
    inputs: Box
    step_fn: StepFn
    output_fn: OutputFn | Projection
    lipschitz: Lipschitz
    output_dim: int
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.initial.dim != self.states.dim:
            raise ValueError(f"{self.name}: initial set has dim {self.initial.dim}, states {self.states.dim}")
        if not self.states.contains(self.initial):
            raise ValueError(f"{self.name}: initial set must lie inside the state set")
        if isinstance(self.output_fn, Projection):
            c = self.output_fn.coords
            if len(c) != self.output_dim:
                raise ValueError(
                    f"{self.name}: the projection has {len(c)} coordinates, output_dim is {self.output_dim}"
                )
            if len(set(c)) != len(c) or not all(0 <= i < self.n for i in c):
                raise ValueError(f"{self.name}: projection coordinates {c} must be distinct and in 0..{self.n - 1}")

    @property
    def output_coords(self) -> tuple[int, ...] | None:
        """The projected coordinates when the output is a :class:`Projection` (derived, never declared)."""
        return self.output_fn.coords if isinstance(self.output_fn, Projection) else None

    @property
    def n(self) -> int:
        return self.states.dim

    @property
    def m(self) -> int:
        return self.inputs.dim

    @property
    def l(self) -> int:  # noqa: E743 - the paper's name for the output dimension
        return self.output_dim

    def step(self, x: Any, u: Any, xp: ArrayModule = np) -> Any:
        """Successor states ``f(x, u)``: ``(N, n), (N, m) -> (N, n)``. Under numpy the case sees read-only
        blocks of exactly ``EVAL_ROWS`` rows (:func:`in_blocks`): dynamics that wrote into their inputs
        would move the certifier's cell centres, and a function of its batch is not a function of x."""
        if xp is np:
            return in_blocks(self.step_fn, x, u)
        return self.step_fn(x, u, xp)

    def output(self, x: Any, xp: ArrayModule = np) -> Any:
        """Outputs ``h(x)``: ``(N, n) -> (N, l)`` (read-only blocks under numpy, as for ``step``)."""
        if xp is np:
            return in_blocks(self.output_fn, x)
        return self.output_fn(x, xp)


EVAL_ROWS = 1024  # every numpy call of a case's function sees this many rows


def in_blocks(fn, *arrays: Any) -> np.ndarray:
    """``fn(*arrays, np)`` computed in calls of exactly EVAL_ROWS rows (the last block padded with copies
    of its first row, the padding cut off), on read-only views. Every evaluation of the case under numpy
    (the checks' centres, the audits, the simulator) then looks the same to the case: its value at a row
    cannot depend on which or how many other rows share the call (spec v1.4, "What a PASS assumes")."""
    arrays = tuple(np.asarray(a) for a in arrays)
    n = arrays[0].shape[0] if arrays[0].ndim else 0
    if n == EVAL_ROWS or n == 0:
        return np.asarray(fn(*(_read_only(a) for a in arrays), np))
    parts = []
    for i in range(0, n, EVAL_ROWS):
        block = tuple(a[i : i + EVAL_ROWS] for a in arrays)
        short = EVAL_ROWS - block[0].shape[0]
        if short:
            block = tuple(np.concatenate([b, np.repeat(b[:1], short, axis=0)]) for b in block)
        parts.append(np.asarray(fn(*(_read_only(b) for b in block), np))[: EVAL_ROWS - short])
    return np.concatenate(parts)


def _read_only(a: Any) -> np.ndarray:
    v = np.asarray(a).view()
    v.flags.writeable = False
    return v


def closed_loop_step(target: System, source: System, interface, x: Any, xh: Any, uh: Any, xp: ArrayModule = np):
    """One step of both systems under the interface, the one place it is written (the checks, the
    trainer and the simulator use it): u = K(x, xh, uh), y = f(x, u), yh = fh(xh, uh).
    ``interface(x, xh, uh)`` is K in whatever form the caller has (a network, onnxruntime, torch)."""
    u = interface(x, xh, uh)
    return u, target.step(x, u, xp), source.step(xh, uh, xp)


def projection(coords: tuple[int, ...]) -> Projection:
    """The output map ``x -> x[:, coords]`` (Lipschitz constant 1 in the infinity norm)."""
    return Projection(tuple(coords))


@dataclass(frozen=True)
class Pair:
    """A source system (simulator, simple model) and a target system (the real one).

    ``defaults`` holds per-case settings for training and certification (epsilon, grid steps, ...);
    ``constants`` names the constant set in use (``"sound"`` or ``"paper"``).
    """

    name: str
    source: System
    target: System
    source_controller: ControllerFn
    defaults: dict = field(default_factory=dict)
    constants: str = "sound"
    constant_sets: tuple[str, ...] = ("sound",)
    source_file: str = ""
    reference: str = ""

    def __post_init__(self) -> None:
        if self.source.l != self.target.l:
            raise ValueError(f"{self.name}: source and target output dims differ")
