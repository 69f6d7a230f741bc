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
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from ocm.store.columns import LIFE_SIGNALS
from reflective.faults import INJECTABLE_NAMES
from sim.aging import AgingConfig
from sim.config import DriveConfig, Model, PlantConfig, PRBSProfile, SensorConfig, TimingConfig

__all__ = ["ScenarioConfig", "ExperimentConfig", "OCMConfig", "IdentificationConfig", "FaultInjection",
           "CandidateInjection", "PlantDrift", "ConfigError", "load_config", "parse_config", "format_validation_error",
           "LifeConfig", "FatigueConfig", "ObjectiveConfig", "MonteCarloConfig", "Distribution"]  # fmt: skip

#: the built-in design methods (ocm.layers.methods.BUILTIN_METHODS)
BUILTIN_DESIGNS = ("convex", "evolution", "best", "pareto")

FaultKind = Literal[INJECTABLE_NAMES]  # the table of fault kinds, reflective.faults


class FaultInjection(Model):
    """A sensor fault from ``time_s`` for ``duration_s`` (a stuck sensor holds its last value;
    ``value`` is the offset of ``w1_glitch``)."""

    kind: FaultKind
    time_s: float = Field(ge=0.0, le=1.0e7)
    duration_s: float = Field(0.5, gt=0.0, le=1.0e7)
    value: float = Field(500.0, ge=-1.0e6, le=1.0e6, description="offset of w1_glitch, rad/s")


class CandidateInjection(Model):
    """A candidate parameter set proposed to the supervisor at ``time_s``: ``redesign`` (a fresh
    design on [nominal]), deliberately bad ones (``unstable``: a controller pole outside the unit
    circle; ``gc1_nonzero``: G_c(1) != 0; ``aggressive``: ten times the gain), or ``file``: a
    parameter-set JSON at ``path`` (relative to the config file)."""

    kind: Literal["redesign", "unstable", "gc1_nonzero", "aggressive", "file"]
    time_s: float = Field(ge=0.0, le=1.0e7)
    path: str | None = None

    @model_validator(mode="after")
    def _path_for_file(self) -> "CandidateInjection":
        if (self.kind == "file") != (self.path is not None):
            raise ValueError("path is required for kind = 'file' and allowed only there")
        return self


class PlantDrift(Model):
    """From ``time_s`` on, the simulated drive train's parameters times these factors (the
    controller is not told: the OCM has to notice); ``J2_factor`` scales the wheel-side inertia
    with the vehicle's (the mass of a road load). At ``time_s = 0`` the truth differs from the
    start: a plant variant."""

    time_s: float = Field(ge=0.0, le=1.0e7)
    stiffness_factor: float = Field(1.0, ge=0.05, le=20.0)
    backlash_factor: float = Field(1.0, ge=0.0, le=20.0)
    J2_factor: float = Field(1.0, ge=0.05, le=20.0)
    damping_factor: float = Field(1.0, ge=0.0, le=100.0)


class TargetConfig(Model):
    """Weights of the objectives (comfort, robustness, effort, stress) that pick one design of the
    Pareto set (``design = "pareto"``); normalised to sum 1."""

    comfort: float = Field(0.4, ge=0.0, le=1.0e3)
    robustness: float = Field(0.3, ge=0.0, le=1.0e3)
    effort: float = Field(0.15, ge=0.0, le=1.0e3)
    stress: float = Field(0.15, ge=0.0, le=1.0e3)

    @model_validator(mode="after")
    def _not_all_zero(self) -> "TargetConfig":
        if self.comfort + self.robustness + self.effort + self.stress <= 0.0:
            raise ValueError("at least one weight must be > 0")
        return self


_PLUGIN = r"^[A-Za-z_][A-Za-z0-9_.]*:[A-Za-z_][A-Za-z0-9_]*$"


class ObjectiveConfig(Model):
    """A user objective of the Pareto design (see :mod:`ocm.plugins`): ``function`` =
    ``"package.module:function"``, ``f(ps, plants) -> float`` minimised, weighed with ``weight``
    beside the target vector's."""

    function: str = Field(pattern=_PLUGIN)
    weight: float = Field(0.1, ge=0.0, le=1.0e3)


class OCMConfig(Model):
    """The operator-controller module. ``mode``: ``off`` (no damping), ``fixed`` (designed once
    on [nominal], supervised), ``adaptive`` (designed on the model identified from the
    [identification] test drive, or on [nominal]; re-identified and re-designed when the
    monitor sees the drive train drift)."""

    mode: Literal["off", "fixed", "adaptive"] = "adaptive"
    design: str = Field("convex", min_length=1, description="convex | evolution | best | pareto | module:function")
    target: TargetConfig = TargetConfig()
    pareto_report: bool = Field(False, description="with another design method: the Pareto set beside it in the report")
    w2_deadband: bool | None = Field(None, description="every set the OCM designs (first, re-designs, the oracle's) takes "
                                        "wheel-speed errors within half the [sensors] quantum at a fraction, as deep as the "
                                        "dead-zone condition allows (cognitive.design.w2_deadband_set); default: where "
                                        "[sensors] has a quantum")
    T_ctrl_max_Nm: float = Field(100.0, gt=0.0, le=1.0e4)
    rate_limit_Nm_per_s: float = Field(2.0e4, gt=0.0, le=1.0e9)
    supervisor_period_samples: int = Field(10, ge=1, le=100000, strict=True)
    identification_window_s: float = Field(10.0, gt=0.0, le=3600.0, description="window of a re-identification")
    decision_latency_s: float = Field(0.5, ge=0.0, le=3600.0, description="from the window to the proposal")
    crossfade_s: float = Field(0.2, ge=0.0, le=100.0)
    shadow_s: float = Field(0.5, gt=0.0, le=3600.0)
    shadow_innovation_ratio: float = Field(2.5, gt=1.0, le=100.0,
                                           description="candidate's band innovation RMS over the active set's, at most")
    reidentify_interval_s: float = Field(20.0, gt=0.0, le=1.0e6)
    min_dwell_s: float = Field(2.0, ge=0.0, le=1.0e6)
    uncertainty_spread: float = Field(0.3, ge=0.0, lt=1.0, description="J2 and stiffness corners of the gate, relative")
    objectives: dict[str, ObjectiveConfig] = Field(default_factory=dict, description="user objectives of the Pareto design")

    @model_validator(mode="after")
    def _design_name(self) -> "OCMConfig":
        if self.design not in BUILTIN_DESIGNS and ":" not in self.design:
            raise ValueError(f"design must be one of {list(BUILTIN_DESIGNS)} or 'module:function', got {self.design!r}")
        if self.objectives and self.design != "pareto" and not self.pareto_report:
            raise ValueError("objectives are objectives of the Pareto design: set design = 'pareto' or pareto_report = true")
        clash = sorted(set(self.objectives) & {"comfort", "robustness", "effort", "stress"})
        if clash:
            raise ValueError(f"objectives {clash} are built in; give the user objectives other names")
        return self


class IdentificationConfig(Model):
    """A test drive before the scenarios (seed Fig. 3): PRBS on the simulated plant without
    damping, identification from [nominal] as the guess; in adaptive mode the first design
    uses the identified model. ``driver`` defaults to :func:`cognitive.identify.design_prbs`."""

    duration_s: float = Field(20.0, gt=0.0, le=3600.0)
    driver: PRBSProfile | None = None
    estimate: list[Literal["J2_kgm2", "stiffness_Nm_per_rad", "backlash_half_width_rad", "damping_Nms_per_rad",
                           "motor_bandwidth_hz"]] = Field(
        default_factory=lambda: ["J2_kgm2", "stiffness_Nm_per_rad", "backlash_half_width_rad"], min_length=1)  # fmt: skip
    horizon_s: float = Field(0.2, ge=0.005, le=10.0)


class FatigueConfig(Model):
    """The shaft's S-N curve (Basquin): ``reference_cycles`` at the torque amplitude
    ``reference_amplitude_Nm``, N = N_ref (S_ref / S)^m; damage by Miner's rule over the
    rainflow cycles of T_gear."""

    sn_exponent: float = Field(5.0, gt=1.0, le=30.0)
    reference_amplitude_Nm: float = Field(200.0, gt=0.0, le=1.0e6)
    reference_cycles: float = Field(1.0e6, gt=0.0, le=1.0e15)


class LifeConfig(AgingConfig):
    """``[aging]``: a vehicle's life (see :class:`sim.aging.AgingConfig`), each epoch one drive
    of the experiment's single ``[[scenario]]`` (its seed changes per epoch), run in each of
    ``modes`` on the same aged drive train: ``off`` (no damping), ``fixed`` (the start-of-life
    design kept, supervised), ``adaptive`` (the OCM re-identifies when its monitor asks),
    ``oracle`` (the ``[ocm] design`` method's set for the true aged drive train, re-designed
    whenever the truth has moved by more than ``oracle_threshold`` since its last design: what
    a perfect cognitive layer would have switched in; the reference of every mode's loss)."""

    modes: list[Literal["off", "fixed", "adaptive", "oracle"]] = Field(default_factory=lambda: ["off", "fixed", "adaptive"],
                                                                      min_length=1)  # fmt: skip
    oracle_threshold: float = Field(0.1, gt=0.0, le=10.0, description="relative change of the true J2, stiffness or "
                                    "backlash since the oracle's last design that makes it re-design")  # fmt: skip
    law: str | None = Field(None, pattern=_PLUGIN, description="'package.module:function' with the signature of "
                            "sim.aging.plant_at; default: sim.aging.plant_at")  # fmt: skip
    fatigue: FatigueConfig = FatigueConfig()
    timeseries_decimation: int = Field(10, ge=1, le=100000, strict=True, description="ticks per stored sample")
    timeseries_signals: list[Literal[LIFE_SIGNALS]] = Field(default_factory=lambda: ["T_gear_Nm", "T_ctrl_Nm", "w1_rad_s"])  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _unique_modes(self) -> "LifeConfig":
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"modes must be unique, got {self.modes}")
        return self


class Distribution(Model):
    """A random factor or value of a Monte Carlo fleet: ``normal`` (mean, std), ``uniform``
    (low, high) or ``lognormal`` (median 1 times ``scale``, relative std ``rel_std``); with
    ``relative = true`` the drawn number multiplies the configured value."""

    kind: Literal["normal", "uniform", "lognormal"]
    mean: float = Field(1.0, ge=-1.0e9, le=1.0e9)
    std: float = Field(0.0, ge=0.0, le=1.0e9)
    low: float = Field(0.0, ge=-1.0e9, le=1.0e9)
    high: float = Field(1.0, ge=-1.0e9, le=1.0e9)
    rel_std: float = Field(0.1, ge=0.0, le=10.0)
    scale: float = Field(1.0, gt=0.0, le=1.0e9)
    relative: bool = True

    @model_validator(mode="after")
    def _order(self) -> "Distribution":
        if self.kind == "uniform" and not self.low < self.high:
            raise ValueError(f"uniform needs low < high, got low = {self.low}, high = {self.high}")
        return self


class MonteCarloConfig(Model):
    """``[monte_carlo]``: ``vehicles`` runs of the experiment, vehicle i with its own seed
    (from the experiment's seed) and, per dotted config path in ``parameters``, a value drawn
    from its distribution (on top of ``[aging.spread]``, the manufacturing spread)."""

    vehicles: int = Field(10, ge=1, le=1000000, strict=True)
    parameters: dict[str, Distribution] = Field(default_factory=dict)


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names what is wrong."""


class ScenarioConfig(DriveConfig):
    """A named drive, with faults, candidates and drifts of the drive train injected at given times."""

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")
    faults: list[FaultInjection] = Field(default_factory=list)
    candidates: list[CandidateInjection] = Field(default_factory=list)
    drift: list[PlantDrift] = Field(default_factory=list)

    @model_validator(mode="after")
    def _inside(self) -> "ScenarioConfig":
        late = [f"{k}[{i}].time_s = {x.time_s}" for k in ("faults", "candidates", "drift")
                for i, x in enumerate(getattr(self, k)) if x.time_s >= self.duration_s]  # fmt: skip
        if late:
            raise ValueError(f"injections after the end of the drive (duration_s = {self.duration_s}): {', '.join(late)}")
        return self


class ExperimentConfig(Model):
    """Everything an experiment needs; the root of the TOML file."""

    plant: PlantConfig = PlantConfig()
    nominal: PlantConfig | None = Field(None, description="the model believed by the engineer; default: [plant]")
    sensors: SensorConfig = SensorConfig()
    timing: TimingConfig = TimingConfig()
    scenario: list[ScenarioConfig] = Field(default_factory=lambda: [ScenarioConfig(name="default")], min_length=1)
    ocm: OCMConfig = OCMConfig()
    identification: IdentificationConfig | None = None
    aging: LifeConfig | None = Field(None, description="a vehicle's life in epochs (a long run, resumable)")
    sweep: dict[str, list[Any]] | None = Field(None, description="grid over dotted config paths: a run per combination")
    monte_carlo: MonteCarloConfig | None = None
    seed: int = Field(0, ge=0, le=2**63 - 1, strict=True, description="seed of the sensor noise")

    @model_validator(mode="after")
    def _unique_names(self) -> "ExperimentConfig":
        names = [s.name for s in self.scenario]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"scenario names must be unique, used twice: {dup}")
        return self

    @model_validator(mode="after")
    def _fmu_plant(self) -> "ExperimentConfig":
        if self.nominal is not None and self.nominal.model == "fmu":
            raise ValueError('[nominal] is the two-mass design model; model = "fmu" belongs to [plant]')
        if self.plant.model != "fmu":
            return self
        # a sweep or draw of [plant]'s own keys would change what the FMU does not read; the
        # FMU's start values (plant.fmu.parameters.NAME) and the other sections may vary
        paths = [*(self.sweep or {}), *(self.monte_carlo.parameters if self.monte_carlo else {})]
        what = (["[aging]"] if self.aging else []) + [
            f"{'[sweep]' if p in (self.sweep or {}) else '[monte_carlo]'} {p}" for p in paths
            if p.startswith("plant.") and not p.startswith("plant.fmu.")]  # fmt: skip
        drifts = [s.name for s in self.scenario if s.drift]
        if what or drifts:
            raise ValueError(f"an FMU plant keeps its parameters inside the FMU: {', '.join(what + [f'drift in scenario {n!r}' for n in drifts])} "
                             "would change [plant]'s keys, which the FMU does not read (sweep or draw the FMU's own start "
                             "values as plant.fmu.parameters.NAME)")  # fmt: skip
        return self

    @model_validator(mode="after")
    def _integration(self) -> "ExperimentConfig":
        """The sample time integrates the drive train stably (else an error naming the keys) and
        accurately (else sim.plant.IntegrationAccuracyWarning); a user plant's or an FMU's own
        dynamics are not known here."""
        if self.plant.model in ("two_mass", "extended"):
            from sim.plant import check_integration

            check_integration(self.plant, self.timing)
        return self

    @model_validator(mode="after")
    def _w2_deadband(self) -> "ExperimentConfig":
        if self.ocm.w2_deadband and not self.sensors.w2_quantisation_rad_s > 0.0:
            raise ValueError("ocm.w2_deadband needs the wheel speed's quantum: sensors.w2_quantisation_rad_s is 0")
        return self

    @model_validator(mode="after")
    def _life(self) -> "ExperimentConfig":
        if self.aging is None:
            return self
        if len(self.scenario) != 1:
            raise ValueError(f"with [aging] every epoch drives the one [[scenario]]; {len(self.scenario)} are given")
        sc = self.scenario[0]
        if sc.faults or sc.candidates or sc.drift:
            raise ValueError("with [aging] the scenario takes no faults, candidates or drift (the aging laws move the drive train)")
        return self

    @model_validator(mode="after")
    def _sweep_paths(self) -> "ExperimentConfig":
        for path, values in {**(self.sweep or {}), **(self.monte_carlo.parameters if self.monte_carlo else {})}.items():
            if path.split(".")[0] in ("sweep", "monte_carlo"):
                raise ValueError(f"{path}: a sweep or Monte Carlo path cannot point into [sweep] or [monte_carlo]")
            if isinstance(values, list) and not values:
                raise ValueError(f"sweep.{path}: give at least one value")
        return self

    @property
    def is_fleet(self) -> bool:
        """A sweep or a Monte Carlo fleet: several runs."""
        return bool(self.sweep) or self.monte_carlo is not None

    @property
    def w2_deadband_quantum(self) -> float | None:
        """The wheel speed's quantum the OCM's sets put their w2 deadband on (half of it), or
        ``None``: ``[ocm] w2_deadband`` as given, by default on where ``[sensors]`` has a quantum."""
        q = self.sensors.w2_quantisation_rad_s
        on = self.ocm.w2_deadband if self.ocm.w2_deadband is not None else q > 0.0
        return q if on else None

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
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p in ("coefficients", "road", "tip_in", "steps", "prbs", "constant", "sinusoid", "bumps", "roughness", "PRBSProfile")))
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
    fmu = data.get("plant", {}).get("fmu") if isinstance(data.get("plant"), dict) else None
    if isinstance(fmu, dict) and isinstance(fmu.get("path"), str) and not Path(fmu["path"]).is_absolute():
        fmu["path"] = str((p.parent / fmu["path"]).resolve())  # relative to the config file
    return parse_config(data, str(p))
