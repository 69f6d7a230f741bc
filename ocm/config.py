"""Experiment configuration: one frozen pydantic model composed of the component models, read
from TOML, with error messages that name the key path, the value and the allowed range.

Sections that tools and docs rely on: ``[plant]`` (the simulated truth), ``[plant.motor]``,
``[plant.load]``, ``[nominal]`` (the model the engineer believes; defaults to ``[plant]``),
``[sensors]``, ``[timing]`` and ``[[scenario]]`` (a name and a drive).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from sim.config import DriveConfig, Model, PlantConfig, SensorConfig, TimingConfig

__all__ = ["ScenarioConfig", "ExperimentConfig", "ConfigError", "load_config", "parse_config", "format_validation_error"]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names what is wrong."""


class ScenarioConfig(DriveConfig):
    """A named drive."""

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")


class ExperimentConfig(Model):
    """Everything an experiment needs; the root of the TOML file."""

    plant: PlantConfig = PlantConfig()
    nominal: PlantConfig | None = Field(None, description="the model believed by the engineer; default: [plant]")
    sensors: SensorConfig = SensorConfig()
    timing: TimingConfig = TimingConfig()
    scenario: list[ScenarioConfig] = Field(default_factory=lambda: [ScenarioConfig(name="default")], min_length=1)
    seed: int = Field(0, ge=0, le=2**63 - 1, strict=True, description="seed of the sensor noise")

    @model_validator(mode="after")
    def _unique_names(self) -> "ExperimentConfig":
        names = [s.name for s in self.scenario]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"scenario names must be unique, used twice: {dup}")
        return self

    @property
    def nominal_plant(self) -> PlantConfig:
        return self.nominal if self.nominal is not None else self.plant


def _allowed_keys(model_cls: Any, loc: tuple) -> list[str] | None:
    """Field names allowed at the parent of ``loc`` (for unknown-key messages)."""
    cls = model_cls
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        field = getattr(cls, "model_fields", {}).get(part)
        if field is None:
            return None
        ann = field.annotation
        # unwrap Optional / list / Annotated unions to a model class when there is exactly one
        cands = [ann, *getattr(ann, "__args__", ())]
        nxt = None
        for c in cands:
            for cc in (c, *getattr(c, "__args__", ())):
                if isinstance(cc, type) and hasattr(cc, "model_fields"):
                    nxt = cc
                    break
            if nxt:
                break
        if nxt is None:
            return None
        cls = nxt
    return sorted(getattr(cls, "model_fields", {}))


def format_validation_error(err: ValidationError, root: Any = ExperimentConfig) -> str:
    """One line per problem: ``key.path = value: what is wrong``."""
    lines = []
    for e in err.errors():
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p in ("coefficients", "road", "tip_in", "steps", "prbs", "constant", "sinusoid", "bumps", "roughness")))
        path = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in loc).replace(".[", "[") or "(root)"
        typ = e["type"]
        if typ == "extra_forbidden":
            allowed = _allowed_keys(root, loc)
            hint = f"; allowed keys here: {', '.join(allowed)}" if allowed else ""
            lines.append(f"{path}: unknown key{hint}")
            continue
        msg = e["msg"]
        if "input" in e and typ not in ("missing",):
            val = e["input"]
            if isinstance(val, float) and not math.isfinite(val):
                val = repr(val)
            if not isinstance(val, dict):
                lines.append(f"{path} = {val!r}: {msg}")
                continue
        lines.append(f"{path}: {msg}")
    return "\n".join(lines)


def parse_config(data: dict, source: str = "config") -> ExperimentConfig:
    """Validate a mapping; raise ConfigError naming every bad key."""
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: invalid configuration\n{format_validation_error(err)}") from None


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a TOML (or JSON) experiment file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config file ({e.strerror})") from None
    try:
        data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not valid {'JSON' if p.suffix == '.json' else 'TOML'}: {e}") from None
    return parse_config(data, str(p))
