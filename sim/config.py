"""Configuration models of the simulated drive train (the ``[plant]``, ``[sensors]`` and
``[timing]`` sections of an experiment file) and of driver and excitation profiles.

Every model is frozen, rejects unknown keys, rejects NaN and infinity, and bounds every field
physically. Units are in the field names. Nothing here is used inside compiled code: the models
are converted once into plain float64 records by :mod:`sim.records`.
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "Model",
    "MotorConfig",
    "CoefficientLoadConfig",
    "RoadLoadConfig",
    "ExtendedConfig",
    "FmuConfig",
    "UserPlantConfig",
    "PlantConfig",
    "SensorConfig",
    "TimingConfig",
    "TipInProfile",
    "StepsProfile",
    "PRBSProfile",
    "ConstantProfile",
    "SinusoidDisturbance",
    "BumpsDisturbance",
    "RoughnessDisturbance",
    "UnevenPedal",
    "DriveConfig",
]


class Model(BaseModel):
    """Base of every configuration model: frozen, no unknown keys, finite numbers only."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, validate_default=True)


def _int(default: int, *, ge: int, le: int, description: str) -> int:
    # strict: 10.0 or "10" is not a number of samples
    return Field(default, ge=ge, le=le, strict=True, description=description)


# ---------------------------------------------------------------------------------------------
# plant
# ---------------------------------------------------------------------------------------------


class MotorConfig(Model):
    """Closed torque loop of the motor, a second-order lag from T_ref to T_mot."""

    bandwidth_hz: float = Field(40.0, gt=0.0, le=5000.0, description="natural frequency of the torque loop")
    damping_ratio: float = Field(0.7, gt=0.0, le=10.0, description="damping ratio of the torque loop")


class CoefficientLoadConfig(Model):
    """Load torque given directly as motor-referred coefficients.

    ``T_load = constant + linear*w2 + quadratic*w2*|w2| + coulomb*sgn(w2)`` (the sign function
    regularised near standstill, see :mod:`sim.plant`); the disturbance and brake torque of the
    drive profile are added.
    """

    kind: Literal["coefficients"] = "coefficients"
    constant_Nm: float = Field(0.0, ge=-1.0e5, le=1.0e5, description="constant part, not sign dependent (e.g. grade)")
    linear_Nms_per_rad: float = Field(0.0, ge=0.0, le=1.0e4, description="viscous part, per motor-side rad/s")
    quadratic_Nms2_per_rad2: float = Field(0.0, ge=0.0, le=1.0e3, description="w2*|w2| part (aerodynamic drag)")
    coulomb_Nm: float = Field(0.0, ge=0.0, le=1.0e5, description="sign-dependent part (rolling resistance)")


class RoadLoadConfig(Model):
    """Road load from vehicle data, referred to the motor through wheel radius and gear ratio."""

    kind: Literal["road"] = "road"
    vehicle_mass_kg: float = Field(1500.0, gt=0.0, le=1.0e5)
    wheel_radius_m: float = Field(0.3, gt=0.0, le=3.0)
    gear_ratio: float = Field(9.0, gt=0.0, le=200.0, description="motor speed over wheel speed")
    rolling_resistance_coeff: float = Field(0.012, ge=0.0, le=0.5)
    drag_area_m2: float = Field(0.7, ge=0.0, le=50.0, description="drag coefficient times frontal area")
    air_density_kg_per_m3: float = Field(1.2, ge=0.0, le=2.0)
    grade_percent: float = Field(0.0, ge=-60.0, le=60.0, description="road grade, positive uphill")
    driveline_loss_Nms_per_rad: float = Field(0.0, ge=0.0, le=1.0e4, description="viscous loss, motor-referred")
    lump_vehicle_into_J2: bool = Field(
        True,
        description="two_mass model (and a user plant's two-mass keys): add the vehicle's motor-referred inertia m*(r/i)^2 to J2",
    )


class ExtendedConfig(Model):
    """Effects of the extended validation model (``model = "extended"``), beyond the design model."""

    tyre_slip_stiffness_N: float = Field(1.0e5, gt=0.0, le=1.0e7, description="longitudinal force per unit slip")
    tyre_relaxation_length_m: float = Field(0.3, gt=0.0, le=5.0)
    tyre_friction_coeff: float = Field(1.0, gt=0.0, le=3.0, description="force saturates at mu*m*g")
    progressive_stiffness_Nm_per_rad3: float = Field(0.0, ge=0.0, le=1.0e9, description="cubic shaft stiffness")
    impact_damping_Nms_per_rad2: float = Field(
        0.0, ge=0.0, le=1.0e7, description="Hunt-Crossley contact damping, times penetration"
    )
    motor_coulomb_Nm: float = Field(0.0, ge=0.0, le=1.0e4, description="Coulomb friction on the motor side")
    wheel_coulomb_Nm: float = Field(0.0, ge=0.0, le=1.0e4, description="Coulomb friction on the wheel side")
    ripple_amplitude_Nm: float = Field(0.0, ge=0.0, le=1.0e3, description="motor torque ripple amplitude")
    ripple_order: int = _int(6, ge=0, le=100, description="ripple periods per motor revolution")


class UserPlantConfig(Model):
    """A user-supplied plant model (``model = "user"``): a :class:`sim.userplant.PlantModel`
    named as ``"package.module:name"`` (the object, or a function of no arguments returning
    it), and its parameters by name."""

    model: str = Field(
        ..., pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$", description="'package.module:name' of a sim.userplant.PlantModel"
    )
    params: dict[str, float] = Field(
        default_factory=dict, description="the model's parameters by name (finite numbers; see its param_fields)"
    )


class FmuConfig(Model):
    """A third-party plant model as an FMU (``model = "fmu"``; :mod:`sim.fmu`): a co-simulation
    FMU of FMI 2.0 or 3.0, the names of its variables, start values of its parameters by name,
    and the FMU steps per tick (each of ``tick / steps_per_tick``). ``path`` is relative to the
    config file's folder. Without ``load_input`` the FMU brings its own load (the config's is
    not applied); without ``motor_torque`` the T_mot estimate reads the torque demand."""

    path: str = Field(min_length=1, description="the .fmu file (relative to the config file)")
    torque_input: str = Field(min_length=1, description="the motor torque demand (T_ref, Nm)")
    load_input: str | None = Field(None, description="load torque on the wheel side, motor-referred (Nm)")
    brake_input: str | None = Field(None, description="brake torque, motor-referred (Nm, >= 0)")
    motor_speed: str = Field(min_length=1, description="output: w1 (rad/s)")
    wheel_speed: str = Field(min_length=1, description="output: w2, motor-referred (rad/s)")
    shaft_torque: str = Field(min_length=1, description="output: T_gear (Nm)")
    motor_torque: str | None = Field(None, description="output: the motor's torque (Nm)")
    parameters: dict[str, float] = Field(default_factory=dict, description="start values by variable name")
    steps_per_tick: int = _int(1, ge=1, le=1000, description="FMU steps per tick")


class PlantConfig(Model):
    """The simulated drive train (the truth in a simulation); motor-referred SI quantities.

    With ``model = "user"`` the dynamics are the user's (``[plant.user]``), with ``model =
    "fmu"`` an FMU's (``[plant.fmu]``); the two-mass keys stay what the design, the analysis
    and an unset ``[nominal]`` take for this drive train."""

    model: Literal["two_mass", "extended", "user", "fmu"] = "two_mass"
    J1_kgm2: float = Field(0.1, gt=0.0, le=1.0e3, description="motor-side inertia")
    J2_kgm2: float = Field(
        0.35, gt=0.0, le=1.0e4, description="wheel-side inertia (without the vehicle when a road load lumps it)"
    )
    stiffness_Nm_per_rad: float = Field(150.45663598105114, gt=0.0, le=1.0e8)
    damping_Nms_per_rad: float = Field(0.05, ge=0.0, le=1.0e5, description="shaft damping, acting only in contact")
    backlash_half_width_rad: float = Field(0.02, ge=0.0, le=1.0, description="half width of the dead zone")
    motor: MotorConfig = MotorConfig()
    load: Annotated[Union[CoefficientLoadConfig, RoadLoadConfig], Field(discriminator="kind")] = (
        CoefficientLoadConfig()
    )
    extended: ExtendedConfig = ExtendedConfig()
    user: UserPlantConfig | None = None
    fmu: FmuConfig | None = None

    @model_validator(mode="after")
    def _fmu_section(self) -> "PlantConfig":
        if (self.model == "fmu") != (self.fmu is not None):
            raise ValueError('model = "fmu" needs a [plant.fmu] section (path and variable names), and only it has one')
        return self

    @model_validator(mode="after")
    def _user_section(self) -> "PlantConfig":
        if self.model == "user" and self.user is None:
            raise ValueError('model = "user" needs a [plant.user] section with model = "package.module:name"')
        if self.model != "user" and self.user is not None:
            raise ValueError(f'[plant.user] is given, but model = "{self.model}"; set model = "user" to use it')
        return self

    @model_validator(mode="after")
    def _extended_needs_vehicle(self) -> "PlantConfig":
        if self.model == "extended" and self.load.kind != "road":
            raise ValueError(
                'model = "extended" couples the vehicle through a tyre and needs load.kind = "road" '
                "(vehicle mass, wheel radius and gear ratio)"
            )
        return self


# ---------------------------------------------------------------------------------------------
# sensors and timing
# ---------------------------------------------------------------------------------------------


class SensorConfig(Model):
    """Signals a series vehicle has: w1 from the motor encoder, w2 over CAN, the T_mot estimate."""

    w1_noise_rad_s: float = Field(0.0, ge=0.0, le=1.0e3, description="std of w1 noise")
    w1_encoder_counts_per_rev: int = _int(0, ge=0, le=10**7, description="0: ideal; else speed quantum 2pi/(counts*ts)")
    w2_delay_samples: int = _int(10, ge=0, le=10_000, description="CAN transport delay in ticks")
    w2_quantisation_rad_s: float = Field(0.5, ge=0.0, le=1.0e3, description="0: no quantisation")
    w2_noise_rad_s: float = Field(0.0, ge=0.0, le=1.0e3)
    w2_min_speed_rad_s: float = Field(0.0, ge=0.0, le=1.0e4, description="|w2| below this: invalid")
    w2_frame_period_samples: int = _int(1, ge=1, le=10_000, description="a CAN frame every this many ticks")
    w2_jitter_samples: int = _int(0, ge=0, le=1000, description="extra random latency 0..jitter ticks")
    w2_age_known: bool = Field(
        True, description="the controller knows each frame's age (a time stamp or message counter, or the sender's "
        "schedule where the jitter is shorter than the frame period) and compares a late frame with the estimate of its "
        "age; false: every frame is taken as w2_delay_samples old"
    )
    w2_frame_loss_probability: float = Field(0.0, ge=0.0, lt=1.0)
    w2_timeout_samples: int = _int(
        100, ge=1, le=10**7, description="w2 invalid when no fresh frame arrived for this many ticks (default: 100, "
        "or three frame periods plus the jitter where that is longer)"
    )
    T_mot_gain: float = Field(1.0, gt=0.0, le=10.0, description="T_mot estimate = gain * lagged true T_mot")
    T_mot_lag_s: float = Field(0.0, ge=0.0, le=10.0)
    T_load_noise_Nm: float = Field(0.0, ge=0.0, le=1.0e4, description="std of the measuring-wheel torque")

    @model_validator(mode="before")
    @classmethod
    def _default_timeout(cls, data):
        """An unset timeout outlasts the frames' own gaps: 100 ticks, or three frame periods plus
        the jitter where that is longer (a 150 ms frame period with the fixed 100 made w2
        invalid between every two frames, and the monitor fell back to damping off)."""
        if isinstance(data, dict) and "w2_timeout_samples" not in data:
            P, J = data.get("w2_frame_period_samples", 1), data.get("w2_jitter_samples", 0)
            if isinstance(P, int) and isinstance(J, int) and not isinstance(P, bool) and not isinstance(J, bool):
                data = {**data, "w2_timeout_samples": max(100, 3 * (P + J))}
        return data

    @model_validator(mode="after")
    def _timeout_outlasts_the_frames(self) -> "SensorConfig":
        gap = self.w2_frame_period_samples + self.w2_jitter_samples
        if self.w2_timeout_samples <= gap:
            raise ValueError(f"w2_timeout_samples ({self.w2_timeout_samples}) must exceed the longest gap between two "
                             f"frames, w2_frame_period_samples + w2_jitter_samples = {gap}: w2 would be invalid between "
                             f"frames (say {3 * gap}, or leave it unset)")  # fmt: skip
        return self


class TimingConfig(Model):
    """One clock: every rate is an integer number of ticks of ``sample_time_s``."""

    sample_time_s: float = Field(0.001, gt=0.0, le=1.0)
    rk4_substeps: int = _int(1, ge=1, le=1000, description="RK4 steps per tick")


# ---------------------------------------------------------------------------------------------
# drive profiles: pure functions of the tick index (see sim.profiles)
# ---------------------------------------------------------------------------------------------


class ConstantProfile(Model):
    kind: Literal["constant"] = "constant"
    torque_Nm: float = Field(0.0, ge=-1.0e5, le=1.0e5)


class TipInProfile(Model):
    """Periodic tip-in / tip-out between two levels, with linear ramps (slew limit)."""

    kind: Literal["tip_in"] = "tip_in"
    high_Nm: float = Field(100.0, ge=-1.0e5, le=1.0e5)
    low_Nm: float = Field(0.0, ge=-1.0e5, le=1.0e5)
    period_s: float = Field(4.0, gt=0.0, le=1.0e6)
    duty: float = Field(0.5, gt=0.0, lt=1.0, description="fraction of the period at the high level")
    ramp_s: float = Field(0.0, ge=0.0, le=1.0e3, description="duration of each ramp, 0: a step")
    start_s: float = Field(0.0, ge=0.0, le=1.0e7)


class StepsProfile(Model):
    """Held set points with ramps between them: uneven tip-ins, zero crossings, braking.

    ``points`` is a list of ``[time_s, torque_Nm]``; each level is held until the next point and
    reached by a linear ramp of ``ramp_s`` that starts at the point's time.
    """

    kind: Literal["steps"] = "steps"
    points: list[tuple[float, float]] = Field(default_factory=lambda: [(0.0, 0.0)], min_length=1)
    ramp_s: float = Field(0.05, ge=0.0, le=1.0e3)

    @model_validator(mode="after")
    def _times_increase(self) -> "StepsProfile":
        times = [p[0] for p in self.points]
        if any(t < 0.0 for t in times):
            raise ValueError(f"points: times must be >= 0 s, got {times}")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"points: times must increase strictly, got {times}")
        return self


class PRBSProfile(Model):
    """Pseudo-random binary torque from a maximum-length shift register (an m-sequence)."""

    kind: Literal["prbs"] = "prbs"
    offset_Nm: float = Field(20.0, ge=-1.0e5, le=1.0e5)
    level_Nm: float = Field(30.0, ge=0.0, le=1.0e5, description="amplitude: output is offset +- level")
    clock_period_samples: int = _int(20, ge=1, le=10**6, description="ticks per register clock")
    register_length: int = _int(10, ge=3, le=20, description="sequence period 2^n - 1 clocks")
    start_s: float = Field(0.0, ge=0.0, le=1.0e7)


DriverProfile = Annotated[
    Union[ConstantProfile, TipInProfile, StepsProfile, PRBSProfile], Field(discriminator="kind")
]


def _check_band(model):
    lo, hi = model.band_hz
    if not 0.0 < lo < hi:
        raise ValueError(f"band_hz: need 0 < low < high, got {model.band_hz}")
    return model


class UnevenPedal(Model):
    """Band-limited random unevenness added to the driver torque (a multisine with random phases)."""

    std_Nm: float = Field(0.0, ge=0.0, le=1.0e4)
    band_hz: tuple[float, float] = (0.2, 3.0)
    components: int = _int(24, ge=1, le=512, description="number of sine components")

    _band = model_validator(mode="after")(lambda self: _check_band(self))


class SinusoidDisturbance(Model):
    kind: Literal["sinusoid"] = "sinusoid"
    amplitude_Nm: float = Field(0.0, ge=0.0, le=1.0e5)
    frequency_hz: float = Field(1.0, ge=0.0, le=1.0e4)
    phase_rad: float = Field(0.0, ge=-1.0e3, le=1.0e3)


class BumpsDisturbance(Model):
    """Road bumps: half-sine load-torque pulses at given times."""

    kind: Literal["bumps"] = "bumps"
    times_s: list[float] = Field(default_factory=list)
    amplitude_Nm: float = Field(50.0, ge=-1.0e5, le=1.0e5)
    duration_s: float = Field(0.05, gt=0.0, le=100.0)


class RoughnessDisturbance(Model):
    """Random road roughness as load torque: a multisine with random phases in a band."""

    kind: Literal["roughness"] = "roughness"
    std_Nm: float = Field(0.0, ge=0.0, le=1.0e5)
    band_hz: tuple[float, float] = (0.5, 30.0)
    components: int = _int(48, ge=1, le=1024, description="number of sine components")

    _band = model_validator(mode="after")(lambda self: _check_band(self))


Disturbance = Annotated[
    Union[SinusoidDisturbance, BumpsDisturbance, RoughnessDisturbance], Field(discriminator="kind")
]


class DriveConfig(Model):
    """What the driver and the road do during a scenario; deterministic from ``seed``."""

    duration_s: float = Field(10.0, gt=0.0, le=1.0e7)
    driver: DriverProfile = TipInProfile()
    uneven: UnevenPedal = UnevenPedal()
    brake: StepsProfile = Field(
        default_factory=lambda: StepsProfile(points=[(0.0, 0.0)], ramp_s=0.0),
        description="mechanical brake torque, motor-referred, >= 0",
    )
    disturbances: list[Disturbance] = Field(default_factory=list)
    seed: int = _int(0, ge=0, le=2**63 - 1, description="seed of every random component")

    @model_validator(mode="after")
    def _brake_not_negative(self) -> "DriveConfig":
        neg = [p for p in self.brake.points if p[1] < 0.0]
        if neg:
            raise ValueError(f"brake.points: brake torque must be >= 0 Nm, got {neg}")
        return self
