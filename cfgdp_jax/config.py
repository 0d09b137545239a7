"""Configuration: frozen dataclasses, presets (`tiny`, `cpu`, `paper`) and `key=value` overrides.

A config is a tree of frozen dataclasses. `get_config(name, overrides)` returns the preset with
overrides applied and validated. An override names a field by its dotted path
(`sim.image_height=96`) or, when the name is unique over all sections, by its bare name
(`image_height=96`). Values are parsed by the field's annotated type. Every problem raises
`ConfigError`, whose message names the field; the CLI turns it into exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Iterable, Mapping


class ConfigError(ValueError):
    """A bad setting. The message names the field (or file) at fault."""


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimConfig:
    """The screwing task (DESIGN section 2)."""

    image_height: int = 64  # camera resolution; `paper` uses 240x320 like the real cameras
    image_width: int = 64
    cycles: int = 2  # K, required screwing cycles
    control_hz: int = 10
    substeps: int = 10  # physics steps per control step (physics dt = 1 / (control_hz * substeps))
    max_steps: int = 600  # timeout: 60 s at 10 Hz
    rest_steps: int = 10  # done after resting this many control steps in the end-zone (1 s)
    speed_spread: float = 0.1  # demo speed factor drawn from U[1 - s, 1 + s]
    max_pause_steps: int = 3  # longest random pause the demonstrator inserts between phases
    workpiece_xy_range: float = 0.04  # m, workpiece x and y drawn from U[-r, r] around nominal
    workpiece_yaw_range_deg: float = 15.0
    solver_iterations: int = 2  # Newton iterations (MJX)
    ls_iterations: int = 4  # line-search iterations (MJX)

    def validate(self) -> None:
        _positive(self, "image_height", "image_width", "cycles", "control_hz", "substeps",
                  "max_steps", "rest_steps", "solver_iterations", "ls_iterations")
        if not 0.0 <= self.speed_spread < 0.5:
            raise ConfigError(f"sim.speed_spread={self.speed_spread}: must be in [0, 0.5)")
        if self.max_pause_steps < 0:
            raise ConfigError(f"sim.max_pause_steps={self.max_pause_steps}: must be >= 0")
        if self.workpiece_xy_range < 0 or self.workpiece_yaw_range_deg < 0:
            raise ConfigError("sim.workpiece_xy_range / sim.workpiece_yaw_range_deg: must be >= 0")


@dataclass(frozen=True)
class DataConfig:
    """The demonstration dataset (DESIGN section 3)."""

    num_episodes: int = 200
    val_fraction: float = 0.2  # 80/20 train/validation split by episode
    seed: int = 0  # episode i is generated from PRNGKey(seed) folded with i
    split_seed: int = 0  # fixed seed of the train/validation permutation
    image_format: str = "jpeg"  # jpeg or png
    jpeg_quality: int = 90
    batch_envs: int = 100  # episodes simulated together (vmapped) when writing demos

    def validate(self) -> None:
        _positive(self, "num_episodes", "jpeg_quality", "batch_envs")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction={self.val_fraction}: must be in [0, 1)")
        if self.image_format not in ("jpeg", "png"):
            raise ConfigError(f"data.image_format={self.image_format!r}: must be 'jpeg' or 'png'")
        if self.jpeg_quality > 100:
            raise ConfigError(f"data.jpeg_quality={self.jpeg_quality}: must be in [1, 100]")


@dataclass(frozen=True)
class Config:
    name: str = "cpu"
    sim: SimConfig = field(default_factory=SimConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v) and hasattr(v, "validate"):
                v.validate()


# ----------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------


def _preset_cpu() -> Config:
    return Config(name="cpu")


def _preset_tiny() -> Config:
    # Same task and image size as `cpu`, so `tiny` trains on the default demos; only models and
    # training lengths shrink (in their sections).
    return Config(name="tiny")


def _preset_paper() -> Config:
    return Config(name="paper", sim=SimConfig(image_height=240, image_width=320))


PRESETS = {"tiny": _preset_tiny, "cpu": _preset_cpu, "paper": _preset_paper}


def get_config(name: str = "cpu", overrides: Iterable[str] | Mapping[str, Any] = ()) -> Config:
    """The preset `name` with `key=value` overrides applied, validated."""
    if name not in PRESETS:
        raise ConfigError(f"config {name!r}: unknown preset (choose from {', '.join(PRESETS)})")
    cfg = apply_overrides(PRESETS[name](), overrides)
    cfg.validate()
    return cfg


# ----------------------------------------------------------------------------------------------
# Overrides, (de)serialisation
# ----------------------------------------------------------------------------------------------


def _positive(obj: Any, *names: str) -> None:
    section = _SECTION_NAMES.get(type(obj).__name__, type(obj).__name__)
    for n in names:
        v = getattr(obj, n)
        if v <= 0:
            raise ConfigError(f"{section}.{n}={v}: must be > 0")


_SECTION_NAMES = {"SimConfig": "sim", "DataConfig": "data"}


def register_section_name(cls_name: str, section: str) -> None:
    """Used by sections defined elsewhere so that error messages carry the dotted path."""
    _SECTION_NAMES[cls_name] = section


def _leaf_paths(cfg: Any, prefix: str = "") -> dict[str, tuple[Any, dataclasses.Field]]:
    out: dict[str, tuple[Any, dataclasses.Field]] = {}
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        path = f"{prefix}{f.name}"
        if is_dataclass(v):
            out.update(_leaf_paths(v, path + "."))
        else:
            out[path] = (hints[f.name], f)
    return out


def _parse(path: str, typ: Any, raw: Any) -> Any:
    if not isinstance(raw, str):
        return raw
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = raw.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        if typ is str:
            return raw
        if origin is typing.Union or str(origin) == "types.UnionType":
            args = [a for a in typing.get_args(typ) if a is not type(None)]
            if raw.strip().lower() in ("none", "null", ""):
                return None
            return _parse(path, args[0], raw)
        if origin is tuple:
            (elem, *_rest) = typing.get_args(typ)
            parts = [p for p in raw.replace("(", "").replace(")", "").split(",") if p.strip()]
            return tuple(_parse(path, elem, p.strip()) for p in parts)
    except ValueError:
        raise ConfigError(f"{path}={raw!r}: not a valid {getattr(typ, '__name__', typ)}") from None
    raise ConfigError(f"{path}: cannot parse a value of type {typ} from the command line")


def apply_overrides(cfg: Config, overrides: Iterable[str] | Mapping[str, Any]) -> Config:
    """Return `cfg` with overrides (`"a.b=v"` strings or a mapping) applied; unknown keys raise."""
    items: list[tuple[str, Any]] = []
    if isinstance(overrides, Mapping):
        items = list(overrides.items())
    else:
        for ov in overrides:
            if "=" not in ov:
                raise ConfigError(f"override {ov!r}: expected key=value")
            k, v = ov.split("=", 1)
            items.append((k.strip(), v))
    leaves = _leaf_paths(cfg)
    for key, raw in items:
        if key in leaves:
            path = key
        else:
            matches = [p for p in leaves if p.rsplit(".", 1)[-1] == key]
            if len(matches) == 1:
                path = matches[0]
            elif not matches:
                raise ConfigError(f"{key}: unknown config field")
            else:
                raise ConfigError(f"{key}: ambiguous config field, say one of {', '.join(matches)}")
        typ, _ = leaves[path]
        cfg = _replace_path(cfg, path.split("."), _parse(path, typ, raw))
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    if len(parts) == 1:
        return replace(obj, **{parts[0]: value})
    child = getattr(obj, parts[0])
    return replace(obj, **{parts[0]: _replace_path(child, parts[1:], value)})


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(d: Mapping[str, Any], cls: type = Config) -> Any:
    """Rebuild a config from `to_dict` output (e.g. a run's config.json). Unknown keys raise."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}")
    kwargs = {}
    for k, v in d.items():
        t = hints[k]
        if isinstance(t, type) and is_dataclass(t):
            kwargs[k] = from_dict(v, t)
        elif typing.get_origin(t) is tuple and isinstance(v, list):
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)
