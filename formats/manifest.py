"""``manifest.json``: what a certificate claims and how it was discretised.

Read with validation: every error names the file and the field by path, e.g.
``manifest.json: grid.state_step must be > 0, got -0.1``. See docs/formats.md for the schema.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cases.system import Box, Lipschitz
from formats.errors import FormatError
from formats.files import write_json_atomic
from formats.network import RANGE_LIMIT
from formats.versions import MANIFEST_FORMAT, MANIFEST_VERSION, check_version

# delta must be at least this: it is the margin for what the derived rounding allowances do not cover
# (docs/certificate-spec.md, repair 13). A delta of 0 would let a comparison that rounding decided pass.
DELTA_FLOOR = 1e-9


@dataclass(frozen=True)
class SystemSpec:
    """The boxes and declared constants of one system, as the certificate uses them."""

    states: Box
    initial: Box
    inputs: Box
    lipschitz: Lipschitz

    def to_json(self) -> dict:
        return {
            "states": self.states.to_json(),
            "initial": self.initial.to_json(),
            "inputs": self.inputs.to_json(),
            "lipschitz": self.lipschitz.to_json(),
        }


@dataclass(frozen=True)
class Coordinates:
    """Relation coordinates (format 1.4): the cover's cells are boxes in xi = M v, v = (x, x_hat), and a
    leaf is the parallelepiped P (xi box) in v. Refused unless M P = I exactly in rational arithmetic of
    the float64 entries (then P M = I too: M is invertible and P is its exact inverse)."""

    matrix: tuple[tuple[float, ...], ...]
    inverse: tuple[tuple[float, ...], ...]

    def to_json(self) -> dict:
        return {"matrix": [list(r) for r in self.matrix], "inverse": [list(r) for r in self.inverse]}


@dataclass(frozen=True)
class Grid:
    """The discretisation: cover steps and the witness set (a grid step over X0, or points)."""

    state_step: float
    input_step: float
    initial_step: float
    witness_step: float | None = None
    witness_points: tuple[tuple[float, ...], ...] | None = None
    # Adaptive refinement (format 1.2): the smallest cells a root cell may be split into, and the weight
    # of each dimension (x, then x_hat, then u_hat) when choosing where to split. None: the root steps
    # (no splitting) and weight 1 everywhere.
    min_state_step: float | None = None
    min_input_step: float | None = None
    split_weights: tuple[float, ...] | None = None
    # Adaptive initial cells (format 1.3): the narrowest C2 may split an initial cell into. None: no split.
    min_initial_step: float | None = None
    # Relation coordinates (format 1.4): cells are boxes in xi = M (x, x_hat). None: cells in (x, x_hat).
    coordinates: Coordinates | None = None

    @property
    def finest_state_step(self) -> float:
        return self.state_step if self.min_state_step is None else self.min_state_step

    @property
    def finest_input_step(self) -> float:
        return self.input_step if self.min_input_step is None else self.min_input_step

    def to_json(self) -> dict:
        w: dict[str, Any] = {}
        if self.witness_step is not None:
            w["step"] = self.witness_step
        if self.witness_points is not None:
            w["points"] = [list(p) for p in self.witness_points]
        out: dict[str, Any] = {
            "state_step": self.state_step,
            "input_step": self.input_step,
            "initial_step": self.initial_step,
            "witnesses": w,
        }
        for key in ("min_state_step", "min_input_step", "min_initial_step"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.split_weights is not None:
            out["split_weights"] = list(self.split_weights)
        if self.coordinates is not None:
            out["coordinates"] = self.coordinates.to_json()
        return out


@dataclass(frozen=True)
class Manifest:
    case: str
    constants: str
    source_sha256: str
    target: SystemSpec
    source: SystemSpec
    epsilon: float
    delta: float
    grid: Grid
    model_sha256: str
    model_file: str = "model.onnx"
    training: dict = field(default_factory=dict)
    claims: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    format_version: str = MANIFEST_VERSION

    def to_json(self) -> dict:
        return {
            "format": MANIFEST_FORMAT,
            "format_version": self.format_version,
            "pair": {"case": self.case, "constants": self.constants, "source_sha256": self.source_sha256},
            "systems": {"target": self.target.to_json(), "source": self.source.to_json()},
            "epsilon": self.epsilon,
            "delta": self.delta,
            "grid": self.grid.to_json(),
            "model": {"file": self.model_file, "sha256": self.model_sha256},
            "training": self.training,
            "claims": self.claims,
            "provenance": self.provenance,
        }


class _Fields:
    """Typed access to a JSON object with errors that name the field path."""

    def __init__(self, file: str, obj: Any, path: str = "") -> None:
        self.file, self.obj, self.path = file, obj, path
        if not isinstance(obj, dict):
            raise FormatError(file, path or "(top level)", f"must be an object, got {type(obj).__name__}")

    def _p(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.obj

    def raw(self, key: str, optional: bool = False) -> Any:
        if key not in self.obj:
            if optional:
                return None
            raise FormatError(self.file, self._p(key), "is missing")
        return self.obj[key]

    def sub(self, key: str, optional: bool = False) -> _Fields | None:
        v = self.raw(key, optional)
        if v is None and optional:
            return None
        return _Fields(self.file, v, self._p(key))

    def string(self, key: str, optional: bool = False) -> str | None:
        v = self.raw(key, optional)
        if v is None and optional:
            return None
        if not isinstance(v, str):
            raise FormatError(self.file, self._p(key), f"must be a string, got {json.dumps(v)}")
        return v

    def number(self, key: str, *, positive: bool = False, nonneg: bool = False, optional: bool = False):
        v = self.raw(key, optional)
        if v is None and optional:
            return None
        if not _finite_number(v):
            raise FormatError(self.file, self._p(key), f"must be a finite number, got {_show(v)}")
        if positive and not v > 0:
            raise FormatError(self.file, self._p(key), f"must be > 0, got {v}")
        if nonneg and not v >= 0:
            raise FormatError(self.file, self._p(key), f"must be >= 0, got {v}")
        return float(v)

    def vector(self, key: str) -> np.ndarray:
        v = self.raw(key)
        if not isinstance(v, list) or not v or not all(_finite_number(a) for a in v):
            raise FormatError(self.file, self._p(key), f"must be a non-empty list of finite numbers, got {_show(v)}")
        return np.asarray(v, dtype=np.float64)

    def box(self, key: str) -> Box:
        b = self.sub(key)
        assert b is not None
        lo, hi = b.vector("low"), b.vector("high")
        if lo.shape != hi.shape:
            raise FormatError(self.file, b._p("high"), f"has {hi.size} entries but low has {lo.size}")
        bad = np.nonzero(lo > hi)[0]
        if bad.size:
            i = int(bad[0])
            raise FormatError(self.file, f"{b._p('low')}[{i}]", f"= {lo[i]} is above high[{i}] = {hi[i]}")
        with np.errstate(over="ignore"):
            wide = np.nonzero(~np.isfinite(hi - lo) | (np.maximum(np.abs(lo), np.abs(hi)) >= MAX_COORDINATE))[0]
        if wide.size:
            i = int(wide[0])
            raise FormatError(
                self.file,
                b.path,
                f"coordinate {i} reaches beyond +-{MAX_COORDINATE:.6g} (half the float32 range: the networks run "
                "in float32 on these states and inputs)",
            )
        return Box(lo, hi)


# Box coordinates at or beyond half the float32 range are refused: the networks are evaluated in float32 on
# the boxes, and a coordinate that large rounds to infinity (or leaves no room for the rounding on top).
# Below it, rounding to float32 is finite and errs by at most u |x| + tiny. (It also keeps float64
# arithmetic on coordinates, squares and products included, far from overflow.)
MAX_COORDINATE = RANGE_LIMIT
MAX_CELLS_PER_DIMENSION = 2**40  # cell indices stay exact integers in int64 and float64


def _finite_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer too large for a float
        return False


def _show(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _weights(grid: _Fields) -> tuple[float, ...] | None:
    v = grid.raw("split_weights", optional=True)
    if v is None:
        return None
    if not isinstance(v, list) or not v or not all(_finite_number(a) and a > 0 for a in v):
        raise FormatError(
            grid.file, "grid.split_weights", f"must be a non-empty list of finite numbers > 0, got {_show(v)}"
        )
    return tuple(float(a) for a in v)


COORDINATE_ENTRY_LIMIT = 2.0**30  # |entries| of grid.coordinates' matrices: far from overflow in any product


def _matrix(grid: _Fields, key: str, dim: int) -> tuple[tuple[float, ...], ...]:
    field_ = f"grid.coordinates.{key}"
    v = grid.raw(key)
    if not isinstance(v, list) or len(v) != dim or not all(isinstance(r, list) and len(r) == dim for r in v):
        raise FormatError(
            grid.file, field_, f"must be a {dim} x {dim} list of number lists (x, then x_hat), got {_show(v)}"
        )
    for i, row in enumerate(v):
        for j, a in enumerate(row):
            if not _finite_number(a) or not (a == 0 or 2.0**-30 <= abs(float(a)) <= COORDINATE_ENTRY_LIMIT):
                raise FormatError(
                    grid.file,
                    f"{field_}[{i}][{j}]",
                    f"must be 0 or a number of magnitude in [2**-30, 2**30], got {_show(a)}",
                )
    return tuple(tuple(float(a) for a in row) for row in v)


def _coordinates(file: str, grid: _Fields, target: SystemSpec, source: SystemSpec) -> Coordinates | None:
    """``grid.coordinates``, checked: square matrices over (x, x_hat), M P = I exactly (rational
    arithmetic on the float64 entries: no error analysis of an approximate inverse is needed), and no
    coordinate of xi constant on X x X_hat (a cell of width 0 there would hold only a hyperplane)."""
    c = grid.sub("coordinates", optional=True)
    if c is None:
        return None
    dim = target.states.dim + source.states.dim
    M, P = _matrix(c, "matrix", dim), _matrix(c, "inverse", dim)
    Mf = [[Fraction(a) for a in row] for row in M]
    Pf = [[Fraction(a) for a in row] for row in P]
    for i in range(dim):
        for j in range(dim):
            s = sum(Mf[i][k] * Pf[k][j] for k in range(dim))
            if s != (1 if i == j else 0):
                raise FormatError(
                    file,
                    "grid.coordinates.inverse",
                    f"is not the exact inverse of grid.coordinates.matrix: (matrix inverse)[{i}][{j}] = {float(s)!r} "
                    f"(exactly {s}), not {1 if i == j else 0}",
                )
    width = np.r_[target.states.width, source.states.width]
    for i, row in enumerate(M):
        if not any(a != 0 and w > 0 for a, w in zip(row, width)):
            raise FormatError(
                file, f"grid.coordinates.matrix[{i}]", "is constant on X x X_hat (a coordinate of width 0): refused"
            )
    return Coordinates(M, P)


MAX_LEVELS = 30  # halvings of a root cell along one dimension, at most
# The narrowest step or box width nsr grids: every cell width derived from it (a box width over a cell
# count, halved up to MAX_LEVELS times) stays a normal float64 with 2^53 to spare, so halving is exact
# and a centre's rounding is relative (subnormal widths broke the tiling of adaptive initial cells).
MIN_STEP = 2.0**-900


def _check_steps(file: str, m: Manifest) -> None:
    """Each step against the boxes it divides: the cell count along every dimension, in Python ints."""
    g = m.grid
    for key, fine, coarse in (
        ("grid.min_state_step", g.min_state_step, g.state_step),
        ("grid.min_input_step", g.min_input_step, g.input_step),
        ("grid.min_initial_step", g.min_initial_step, g.initial_step),
    ):
        if fine is None:
            continue
        if fine > coarse:
            raise FormatError(file, key, f"= {fine!r} is above the root step {coarse!r}")
        if coarse / fine > 2.0**MAX_LEVELS:
            raise FormatError(file, key, f"= {fine!r} is more than 2**{MAX_LEVELS} times finer than the root step")
    dims = m.target.states.dim + m.source.states.dim + m.source.inputs.dim
    if g.split_weights is not None and len(g.split_weights) != dims:
        raise FormatError(
            file,
            "grid.split_weights",
            f"has {len(g.split_weights)} entries, needs one per dimension of x, x_hat and u_hat ({dims})",
        )
    steps = [
        ("grid.min_state_step", g.min_state_step, [("systems.target.states", m.target.states)]),
        ("grid.min_input_step", g.min_input_step, [("systems.source.inputs", m.source.inputs)]),
        ("grid.min_initial_step", g.min_initial_step, [("systems.source.initial", m.source.initial)]),
        (
            "grid.state_step",
            g.state_step,
            [("systems.target.states", m.target.states), ("systems.source.states", m.source.states)],
        ),
        ("grid.input_step", g.input_step, [("systems.source.inputs", m.source.inputs)]),
        ("grid.initial_step", g.initial_step, [("systems.source.initial", m.source.initial)]),
        ("grid.witnesses.step", g.witness_step, [("systems.target.initial", m.target.initial)]),
    ]
    for field_, step, boxes in steps:
        if step is None:
            continue
        if step < MIN_STEP:
            raise FormatError(file, field_, f"= {step!r} is below 2**-900 (cells that narrow are not gridded exactly)")
        for name, box in boxes:
            for i, width in enumerate((box.high - box.low).tolist()):
                if 0 < width < MIN_STEP:
                    raise FormatError(
                        file, f"{name}", f"coordinate {i} has width {width!r}, positive and below 2**-900"
                    )
                cells = math.ceil(width / step) if width / step < float(MAX_CELLS_PER_DIMENSION) else None
                if cells is None:
                    raise FormatError(
                        file,
                        field_,
                        f"= {step!r} divides {name} coordinate {i} (width {width!r}) into more than 2**40 cells",
                    )


def _system(f: _Fields) -> SystemSpec:
    lip = f.sub("lipschitz")
    assert lip is not None
    spec = SystemSpec(
        states=f.box("states"),
        initial=f.box("initial"),
        inputs=f.box("inputs"),
        lipschitz=Lipschitz(lip.number("x", nonneg=True), lip.number("u", nonneg=True), lip.number("h", nonneg=True)),
    )
    if spec.initial.dim != spec.states.dim:
        raise FormatError(f.file, f"{f.path}.initial", f"has dimension {spec.initial.dim}, states {spec.states.dim}")
    return spec


def _hex(f: _Fields, key: str) -> str:
    v = f.string(key)
    assert v is not None
    if len(v) != 64 or any(c not in "0123456789abcdef" for c in v):
        raise FormatError(f.file, f"{f.path}.{key}", f"must be a lowercase hex sha256 (64 digits), got {v!r}")
    return v


def _delta(top: _Fields) -> float:
    d = top.number("delta", nonneg=True)
    if not d >= DELTA_FLOOR:
        raise FormatError(top.file, "delta", f"must be >= {DELTA_FLOOR:g} (the documented floor), got {d!r}")
    return d


def parse_manifest(obj: Any, file: str = "manifest.json") -> Manifest:
    """Validate a decoded JSON document and build a Manifest."""
    top = _Fields(file, obj)
    check_version(file, top.raw("format"), top.raw("format_version"), MANIFEST_FORMAT, MANIFEST_VERSION)
    pair = top.sub("pair")
    systems = top.sub("systems")
    grid = top.sub("grid")
    model = top.sub("model")
    assert pair and systems and grid and model
    wit = grid.sub("witnesses")
    assert wit is not None
    wstep = wit.number("step", positive=True, optional=True)
    wpoints = None
    if wit.has("points"):
        pts = wit.raw("points")
        if not isinstance(pts, list) or not pts:
            raise FormatError(file, "grid.witnesses.points", "must be a non-empty list of points")
        try:
            arr = np.asarray(pts, dtype=np.float64)
        except (TypeError, ValueError):
            raise FormatError(file, "grid.witnesses.points", "must be a list of equal-length number lists") from None
        if arr.ndim != 2 or not np.all(np.isfinite(arr)):
            raise FormatError(file, "grid.witnesses.points", "must be a list of equal-length finite number lists")
        wpoints = tuple(tuple(float(v) for v in row) for row in arr)
    if wstep is None and wpoints is None:
        raise FormatError(file, "grid.witnesses", "needs 'step' (a grid over X0) or 'points'")
    training = top.raw("training", optional=True) or {}
    claims = top.raw("claims", optional=True) or {}
    provenance = top.raw("provenance", optional=True) or {}
    for key, val in (("training", training), ("claims", claims), ("provenance", provenance)):
        if not isinstance(val, dict):
            raise FormatError(file, key, "must be an object")
    for key, val in claims.items():
        if val is not None and not _finite_number(val):
            raise FormatError(file, f"claims.{key}", f"must be a finite number, got {_show(val)}")
    for key in ("eta", "gamma"):  # the paper's conditions in the report use them
        if training.get(key) is not None and not _finite_number(training[key]):
            raise FormatError(file, f"training.{key}", f"must be a finite number or null, got {_show(training[key])}")
    target, source = _system(systems.sub("target")), _system(systems.sub("source"))  # type: ignore[arg-type]
    manifest = Manifest(
        case=pair.string("case") or "",
        constants=pair.string("constants") or "",
        source_sha256=_hex(pair, "source_sha256"),
        target=target,
        source=source,
        epsilon=top.number("epsilon", positive=True),
        delta=_delta(top),
        grid=Grid(
            state_step=grid.number("state_step", positive=True),
            input_step=grid.number("input_step", positive=True),
            initial_step=grid.number("initial_step", positive=True),
            witness_step=wstep,
            witness_points=wpoints,
            min_state_step=grid.number("min_state_step", positive=True, optional=True),
            min_input_step=grid.number("min_input_step", positive=True, optional=True),
            split_weights=_weights(grid),
            min_initial_step=grid.number("min_initial_step", positive=True, optional=True),
            coordinates=_coordinates(file, grid, target, source),
        ),
        model_sha256=_hex(model, "sha256"),
        model_file=model.string("file", optional=True) or "model.onnx",
        training=training,
        claims=claims,
        provenance=provenance,
        format_version=str(top.raw("format_version")),
    )
    _check_steps(file, manifest)
    return manifest


def read_manifest(path: str | Path) -> Manifest:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FormatError(path.name, None, f"cannot be read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise FormatError(path.name, None, "is not UTF-8 text") from None
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise FormatError(path.name, None, f"is not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise FormatError(path.name, None, "nests its JSON too deeply to be a manifest") from None
    except _DuplicateKey as exc:
        raise FormatError(
            path.name, None, f"names the key {exc.args[0]!r} twice in one object (which one counts is ambiguous)"
        ) from None
    return parse_manifest(obj, path.name)


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def write_manifest(path: str | Path, manifest: Manifest) -> None:
    write_json_atomic(path, manifest.to_json())
