"""Training settings: built-in values, then the case's ``Pair.defaults``, the preset, a TOML file and flags.

Every setting remembers where its value came from (``TrainConfig.sources``: built-in, case, trainer,
preset, file or flag), and nsr-train prints it at start-up. A key the trainer does not know, in the
case's defaults or in the file, is refused with one line naming where it was found.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged (a conditional dependency)
    import tomli as tomllib

from formats.errors import FormatError


class SettingError(ValueError):
    """Settings that cannot work (exit 2 from nsr-train): no CUDA for --device cuda, an empty cover."""


@dataclass
class TrainConfig:
    case: str = "demo"
    constants: str | None = None
    epsilon: float = 0.05
    delta: float = 1e-6
    state_step: float = 0.01
    input_step: float = 0.01
    initial_step: float = 0.01
    # The witnesses' grid over X0 (None: the initial step). When C2 fails only for its cells' width,
    # nsr-train halves initial_step and keeps the witnesses on the step they had (Trainer.refine_initial).
    witness_step: float | None = None
    min_state_step: float | None = None  # adaptive cells: the certifier may split root cells down to these
    min_input_step: float | None = None
    # Adaptive initial cells: C2 may halve an initial cell that fails only for its width down to this.
    min_initial_step: float | None = None
    # The cells C3 splits: "none", boxes of (x, x_hat); "error", boxes of the error coordinates
    # xi = (x_hat, x - Pi x_hat) (spec v1.6 relation coordinates; Pi from the linearised pair's matching
    # equations, trainer/guess.py), which a relation thin along the output error fills with far fewer
    # leaves; needs adaptive cells (min_state_step). "auto": error with adaptive cells where the finest
    # leaves keep C0's output slack in them, else none.
    coordinates: str = "auto"
    # The source box to certify, [[low, high], ...] per source state (None: the case's own Xh). The
    # source's initial set is cut to it; the claim (the manifest's boxes) names the box certified.
    source_box: list[list[float]] | None = None
    target_box: list[list[float]] | None = None  # the same for the target's X (room for the relation)
    eta: float = 0.05  # the paper's robustness parameter: logit margins are scaled from it
    gamma: float = 0.02  # the paper's output margin (n_cond2 / n_cond3 threshold: eps - gamma)
    z_hidden: list[int] = field(default_factory=lambda: [16, 16])
    k_hidden: list[int] = field(default_factory=lambda: [32, 32])
    skip: bool = True
    # The starting point: "random", or "linear" (the Girard-Pappas interface of the pair linearised at
    # the box centre, z the polytope of the error coordinates; trainer/guess.py); "auto": linear where
    # the linearisation can be solved, random otherwise.
    init: str = "auto"
    period: int = 200  # Algorithm 1's N: iterations per network before switching
    lr: float = 2e-3
    batch: int = 4096
    seed: int = 0
    max_minutes: float = 9.0  # the whole run: training, in-process checks and the export
    max_rounds: int = 40
    round_every: int = 400  # iterations between certification rounds
    counterexamples: int = 20000  # kept at most
    chunk_size: int = 16384
    # In-process rounds: a round whose blocks would take more than a few seconds runs them on this many
    # worker processes, as nsr-certify does (0: every core).
    workers: int = 0
    device: str = "auto"  # auto: CUDA when present, never required

    def to_json(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def sources(self) -> dict[str, str]:
        """Where each setting came from (set by ``load_config``; built-in when not)."""
        return getattr(self, "_sources", {})


SOURCES = ("built-in", "case", "trainer", "preset", "file", "flag")

PRESETS = {
    "default": {},
    "paper": {"z_hidden": [20] * 5, "k_hidden": [200] * 5, "period": 500, "skip": False},
}

# The trainer's own settings for some built-in cases, applied over the case's defaults (and printed as
# "trainer"): the paper's cases' published grids need 10^13+ cells, so the trainer attempts coarser ones
# a 2-core machine can run (docs/reproduction.md); their outcome is reported as it is.
CASE_DEFAULTS: dict[str, dict] = {
    "linear": {"z_hidden": [8], "k_hidden": [8]},
    "vehicle": {"epsilon": 0.02, "state_step": 0.25, "input_step": 0.25, "initial_step": 0.25, "max_minutes": 5.0},
    "double-pendulum": {
        "epsilon": 0.05,
        "state_step": 0.05,
        "input_step": 0.1,
        "initial_step": 0.05,
        "max_minutes": 5.0,
    },
    # pendulum: none. Its whole Xh = [-0.5, 0.5]^2 certifies in relation coordinates (coordinates = auto) in
    # under a minute on 2 cores; in (x, x_hat) it took half an hour (README "Figures"), and this table
    # held the box [-0.25, 0.25]^2 and a 20-minute budget.
}

_NUMBERS = {f.name for f in dataclasses.fields(TrainConfig) if f.type in ("float", "int", "float | None", "int | None")}
_INT_LISTS = {"z_hidden", "k_hidden"}


def _check(where: str, key: str, val, prefix: str = ""):
    """One value from a case's defaults or a file: a known key of the right type (FormatError if not,
    naming the field as ``prefix`` + key)."""
    if key not in {f.name for f in dataclasses.fields(TrainConfig)}:
        raise FormatError(where, prefix + key, "is not a training setting")
    if key in _NUMBERS and val is not None and (isinstance(val, bool) or not isinstance(val, (int, float))):
        raise FormatError(where, key, f"must be a number, got {val!r}")
    if key in _INT_LISTS and not (
        isinstance(val, list) and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in val)
    ):
        raise FormatError(where, key, f"must be a list of positive integers, got {val!r}")
    if key in ("source_box", "target_box") and val is not None:
        val = parse_box(val, where, key)
    return val


def parse_box(val, where: str = "flags", key: str = "source_box") -> list[list[float]]:
    """A box as [[low, high], ...]; from a string "LO:HI,LO:HI" or one number H ([-H, H] in every dimension
    is written as the list of its one pair, widened to the source's dimension when the case is known)."""
    if isinstance(val, str):
        try:
            if ":" not in val:
                h = float(val)
                val = [[-h, h]]
            else:
                val = [[float(a) for a in part.split(":")] for part in val.split(",")]
        except ValueError:
            raise FormatError(where, key, f"must be H or LO:HI,LO:HI,..., got {val!r}") from None
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        val = [[-float(val), float(val)]]
    ok = isinstance(val, list) and len(val) > 0
    ok = ok and all(
        isinstance(p, (list, tuple))
        and len(p) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
        and p[0] <= p[1]
        for p in val
    )
    if not ok:
        raise FormatError(where, key, f"must be a list of [low, high] pairs with low <= high, got {val!r}")
    return [[float(p[0]), float(p[1])] for p in val]


def read_file(config_file: str) -> dict:
    path = Path(config_file)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FormatError(path.name, None, f"cannot be read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(path.name, None, f"is not valid TOML ({exc})") from None
    return {key: _check(path.name, key, val) for key, val in data.items()}


def load_config(case: str | None, config_file: str | None, preset: str, overrides: dict, pair=None) -> TrainConfig:
    """Built-in values, then the case's ``Pair.defaults``, the trainer's table for the case, the preset,
    the TOML file and the flags that were given (``overrides``, None: not given). ``pair`` is the loaded
    case (loaded here from the case name and constants when not given)."""
    file_values = read_file(config_file) if config_file else {}
    name = case or file_values.get("case") or "demo"
    constants = overrides.get("constants") or file_values.get("constants")
    if pair is None:
        import cases

        try:
            pair = cases.load(name, constants)
        except cases.CaseError as exc:  # the CASE argument names nothing usable: bad input, as in every command
            raise FormatError("case", None, str(exc)) from None
    where = Path(pair.source_file).name if pair.source_file else pair.name
    layers = [
        ("case", {k: _check(where, k, v, "defaults.") for k, v in pair.defaults.items()}),
        ("trainer", CASE_DEFAULTS.get(pair.name, CASE_DEFAULTS.get(name, {}))),
        ("preset", PRESETS[preset]),
        ("file", file_values),
        ("flag", {k: v for k, v in overrides.items() if v is not None}),
    ]
    values: dict = {}
    sources = {f.name: "built-in" for f in dataclasses.fields(TrainConfig)}
    for label, layer in layers:
        for key, val in layer.items():
            if label == "flag" and key in ("source_box", "target_box"):
                val = parse_box(val, "--" + key.replace("_", "-"), key)
            values[key] = val
            sources[key] = label
    values["case"] = name
    sources["case"] = "flag" if case else ("file" if "case" in file_values else "built-in")
    cfg = dataclasses.replace(TrainConfig(), **values)
    if cfg.source_box is not None and len(cfg.source_box) == 1 and pair.source.n > 1:
        cfg.source_box = cfg.source_box * pair.source.n
    if cfg.target_box is not None and len(cfg.target_box) == 1 and pair.target.n > 1:
        cfg.target_box = cfg.target_box * pair.target.n
    object.__setattr__(cfg, "_sources", sources)
    origin = config_file or "flags"
    for key in ("min_state_step", "min_input_step", "min_initial_step", "witness_step"):
        val = getattr(cfg, key)
        if val is not None and (isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0):
            raise SettingError(f"{key} must be a number > 0, got {val!r}")
    for key in ("epsilon", "state_step", "input_step", "initial_step", "lr", "max_minutes"):
        if not getattr(cfg, key) > 0:
            raise FormatError(origin, key, f"must be > 0, got {getattr(cfg, key)}")
    if cfg.init not in ("auto", "linear", "random"):
        raise FormatError(origin, "init", f"must be auto, linear or random, got {cfg.init!r}")
    if cfg.coordinates not in ("auto", "none", "error"):
        raise FormatError(origin, "coordinates", f"must be auto, none or error, got {cfg.coordinates!r}")
    if cfg.coordinates == "error" and cfg.min_state_step is None:
        raise SettingError(
            f"coordinates = {cfg.coordinates}: cells in relation coordinates are adaptive cells; set min_state_step"
        )
    return cfg


def describe(cfg: TrainConfig) -> list[str]:
    """The start-up lines: each setting that shapes the certificate or the run, with where it came from."""
    keys = (
        "epsilon",
        "state_step",
        "input_step",
        "initial_step",
        "witness_step",
        "min_state_step",
        "min_input_step",
        "min_initial_step",
        "coordinates",
        "source_box",
        "target_box",
        "eta",
        "gamma",
        "init",
        "z_hidden",
        "k_hidden",
        "seed",
        "max_minutes",
        "max_rounds",
    )
    return [f"  {k} = {getattr(cfg, k)!r} ({cfg.sources.get(k, 'built-in')})" for k in keys]
