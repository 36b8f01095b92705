"""Training settings: per-case defaults, overridable by a TOML file and by flags."""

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
    min_state_step: float | None = None  # adaptive cells: the certifier may split root cells down to these
    min_input_step: float | None = None
    eta: float = 0.05  # the paper's robustness parameter: logit margins are scaled from it
    gamma: float = 0.02  # the paper's output margin (n_cond2 / n_cond3 threshold: eps - gamma)
    z_hidden: list[int] = field(default_factory=lambda: [16, 16])
    k_hidden: list[int] = field(default_factory=lambda: [32, 32])
    skip: bool = True
    period: int = 200  # Algorithm 1's N: iterations per network before switching
    lr: float = 2e-3
    batch: int = 4096
    seed: int = 0
    max_minutes: float = 9.0
    max_rounds: int = 40
    round_every: int = 400  # iterations between certification rounds
    counterexamples: int = 20000  # kept at most
    chunk_size: int = 16384
    device: str = "auto"  # auto: CUDA when present, never required

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    "default": {},
    "paper": {"z_hidden": [20] * 5, "k_hidden": [200] * 5, "period": 500, "skip": False},
}

CASE_DEFAULTS: dict[str, dict] = {
    "demo": {},
    "linear": {
        "epsilon": 0.1,
        "state_step": 0.02,
        "input_step": 0.02,
        "initial_step": 0.02,
        "z_hidden": [8],
        "k_hidden": [8],
    },
    # The paper's cases at settings a 2-core machine can attempt (see docs/reproduction.md): the
    # published grids need 10^13+ cells. Their outcome is reported as it is.
    "vehicle": {"epsilon": 0.02, "state_step": 0.25, "input_step": 0.25, "initial_step": 0.25, "max_minutes": 5.0},
    "double-pendulum": {
        "epsilon": 0.05,
        "state_step": 0.05,
        "input_step": 0.1,
        "initial_step": 0.05,
        "max_minutes": 5.0,
    },
}


def load_config(case: str | None, config_file: str | None, preset: str, overrides: dict) -> TrainConfig:
    """Case defaults, then the preset, then the TOML file, then the flags that were given."""
    base = TrainConfig()
    values: dict = {}
    name = case or "demo"
    values.update(CASE_DEFAULTS.get(name, {}))
    values.update(PRESETS[preset])
    if config_file:
        path = Path(config_file)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise FormatError(path.name, None, f"cannot be read ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise FormatError(path.name, None, f"is not valid TOML ({exc})") from None
        known = {f.name: f for f in dataclasses.fields(TrainConfig)}
        for key, val in data.items():
            if key not in known:
                raise FormatError(path.name, key, "is not a training setting")
            default = getattr(base, key)
            if isinstance(default, (int, float)) and not isinstance(default, bool):
                if isinstance(val, bool) or not isinstance(val, (int, float)):
                    raise FormatError(path.name, key, f"must be a number, got {val!r}")
            values[key] = val
        values.setdefault("case", data.get("case", name))
    values.update({k: v for k, v in overrides.items() if v is not None})
    values["case"] = case or values.get("case", "demo")
    cfg = dataclasses.replace(base, **values)
    for key in ("min_state_step", "min_input_step"):
        val = getattr(cfg, key)
        if val is not None and (isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0):
            raise SettingError(f"{key} must be a number > 0, got {val!r}")
    for key in ("epsilon", "state_step", "input_step", "initial_step", "lr", "max_minutes"):
        if not getattr(cfg, key) > 0:
            raise FormatError(config_file or "flags", key, f"must be > 0, got {getattr(cfg, key)}")
    return cfg
