"""Aging of the drive train over a vehicle's life, and its manufacturing spread.

A life is a sequence of epochs (:class:`AgingConfig`: years, kilometres, number of epochs). The
drive train of an epoch is a pure function of the start-of-life plant, the vehicle's
manufacturing spread, its age and the energy the gears have transmitted so far
(:func:`plant_at`):

- torsional stiffness: the shaft and the motor mounts in series (``mount_compliance_share``
  of the compliance in the mounts at the start of life), each an elastomer that hardens with
  age, ``1 + hardening (1 - exp(-age / time_constant))``, and is stiffer when cold,
  ``1 + temperature_coeff (T_ref - T)``, with a seasonal ambient temperature (a cosine over the
  year, coldest on ``coldest_day``);
- a torsional damper (:class:`TorsionalDamper`, optional: ``compliance_share`` 0 leaves it
  out), a third elastomer in series that *softens*: with heat aging (towards ``1 -
  heat_softening`` with its time constant), with the load cycles it has carried (towards ``1 -
  cycle_softening`` over the transmitted work, ``cycle_scale_MJ``) and when hot;
- backlash: gear wear proportional to the transmitted work (Archard's law: wear volume per
  load times sliding distance, here per MJ transmitted by the gears), and, with
  ``backlash_growth_per_MJ`` g > 0, the impact wear of a wider gap (the flanks meet faster
  through it): db/dW = k + g b, so b(W) = (b0 + k/g) e^(g W) - k/g, several-fold at high
  mileage;
- shaft damping: a relative change per year (rubber loses or gains damping as it ages);
- sudden events (:class:`AgingEvent`): from a mileage on, an element's stiffness scaled (a
  failed damper or mount), the damping scaled, the backlash widened;
- manufacturing spread: per vehicle, log-normal factors on J2, stiffness, damping and backlash
  (:func:`vehicle_spread`), drawn from the vehicle's seed.

The defaults are the gentle law (no damper, linear wear, no events): it never takes the drive
train out of a robust first design's range. Everything is deterministic from the
configuration and the seed.
"""

from __future__ import annotations

import math

import numpy as np
from typing import Literal

from pydantic import Field, model_validator

from sim.config import Model, PlantConfig

__all__ = ["SeasonalTemperature", "ElastomerAging", "TorsionalDamper", "AgingEvent", "ManufacturingSpread",
           "AgingConfig", "VehicleSpread", "vehicle_spread", "ambient_temperature_C", "elastomer_factor",
           "damper_factor", "backlash_at", "km_at", "events_at", "plant_at", "epoch_ages_years"]  # fmt: skip

DAYS_PER_YEAR = 365.25


class SeasonalTemperature(Model):
    """Ambient temperature over the year: ``mean_C - amplitude_K cos(2 pi (day - coldest_day) / 365.25)``."""

    mean_C: float = Field(10.0, ge=-60.0, le=60.0)
    amplitude_K: float = Field(10.0, ge=0.0, le=50.0)
    coldest_day: float = Field(15.0, ge=0.0, le=366.0, description="day of the year with the lowest temperature")


class ElastomerAging(Model):
    """An elastomer's stiffness over its life: hardening towards ``1 + hardening`` with
    ``time_constant_years``; stiffer by ``temperature_coeff_per_K`` per kelvin below
    ``reference_temperature_C``."""

    hardening: float = Field(0.2, ge=-0.9, le=10.0, description="relative stiffness rise at saturation")
    time_constant_years: float = Field(8.0, gt=0.0, le=1000.0)
    temperature_coeff_per_K: float = Field(0.004, ge=0.0, le=0.05)
    reference_temperature_C: float = Field(20.0, ge=-60.0, le=60.0)


class TorsionalDamper(Model):
    """A torsional damper in series with the shaft (rubber): ``compliance_share`` of the
    torsional compliance at the start of life (0: there is none). Its stiffness relative to the
    new part: ``(1 - heat_softening (1 - exp(-age / heat_time_constant_years))) (1 -
    cycle_softening (1 - exp(-W / cycle_scale_MJ))) (1 + temperature_coeff_per_K (T_ref - T))``
    with W the work the drive train has transmitted (softer when hot, stiffer when cold)."""

    compliance_share: float = Field(0.0, ge=0.0, le=0.95, description="of the torsional compliance, at start of life")
    heat_softening: float = Field(0.3, ge=0.0, le=0.95, description="relative stiffness loss by heat aging, at saturation")
    heat_time_constant_years: float = Field(6.0, gt=0.0, le=1000.0)
    cycle_softening: float = Field(0.3, ge=0.0, le=0.95, description="relative stiffness loss by load cycles, at saturation")
    cycle_scale_MJ: float = Field(2.0e5, gt=0.0, le=1.0e9, description="transmitted work of the cycle softening's time "
                                  "constant (a car transmits some 1e5 - 1e6 MJ over its life)")  # fmt: skip
    temperature_coeff_per_K: float = Field(0.006, ge=0.0, le=0.05)
    reference_temperature_C: float = Field(20.0, ge=-60.0, le=60.0)


class AgingEvent(Model):
    """A sudden change from ``at_km`` on: the stiffness of one series ``element`` scaled by
    ``stiffness_factor`` (a damper's rubber torn: the damper's; a mount broken: the mount's),
    the shaft damping by ``damping_factor``, the backlash half width widened by
    ``backlash_add_rad``."""

    name: str = Field(..., min_length=1, max_length=80)
    at_km: float = Field(..., ge=0.0, le=1.0e7)
    element: Literal["shaft", "mount", "damper"] = "damper"
    stiffness_factor: float = Field(1.0, gt=0.0, le=100.0)
    damping_factor: float = Field(1.0, ge=0.0, le=100.0)
    backlash_add_rad: float = Field(0.0, ge=0.0, le=1.0)


class ManufacturingSpread(Model):
    """Relative standard deviations of the log-normal per-vehicle factors."""

    J2_rel_std: float = Field(0.0, ge=0.0, le=1.0)
    stiffness_rel_std: float = Field(0.05, ge=0.0, le=1.0)
    damping_rel_std: float = Field(0.1, ge=0.0, le=1.0)
    backlash_rel_std: float = Field(0.1, ge=0.0, le=1.0)


class AgingConfig(Model):
    """A vehicle's life: ``years`` and ``km`` in ``epochs``; each epoch simulates the
    representative drive once at the full rate and stands for ``km / epochs`` of driving
    (at ``mean_speed_km_per_h``, its work is the drive's times the repetitions that make up
    the epoch's driving time)."""

    years: float = Field(15.0, gt=0.0, le=100.0)
    km: float = Field(300000.0, gt=0.0, le=1.0e7)
    epochs: int = Field(300, ge=1, le=100000, strict=True)
    mean_speed_km_per_h: float = Field(40.0, gt=0.0, le=300.0, description="converts km to driving time")
    temperature: SeasonalTemperature = SeasonalTemperature()
    shaft: ElastomerAging = ElastomerAging(hardening=0.1, temperature_coeff_per_K=0.002)
    mount: ElastomerAging = ElastomerAging(hardening=0.4, time_constant_years=6.0, temperature_coeff_per_K=0.006)
    mount_compliance_share: float = Field(0.3, ge=0.0, le=0.99, description="of the torsional compliance, at start of life")
    backlash_wear_rad_per_MJ: float = Field(4.0e-8, ge=0.0, le=1.0, description="growth of the half width per MJ transmitted")
    backlash_growth_per_MJ: float = Field(0.0, ge=0.0, le=1.0, description="impact wear: the growth rate per rad of half "
                                          "width, per MJ (db/dW = wear + growth b)")  # fmt: skip
    damper: TorsionalDamper = TorsionalDamper()
    events: list[AgingEvent] = Field(default_factory=list, max_length=100)
    damping_change_per_year: float = Field(-0.02, ge=-0.2, le=10.0, description="relative, linear in age")
    spread: ManufacturingSpread = ManufacturingSpread()

    @model_validator(mode="after")
    def _shares(self) -> "AgingConfig":
        if self.mount_compliance_share + self.damper.compliance_share >= 1.0:
            raise ValueError(f"mount_compliance_share ({self.mount_compliance_share}) and damper.compliance_share "
                             f"({self.damper.compliance_share}) leave no compliance to the shaft: their sum must be < 1")  # fmt: skip
        if any(ev.element == "damper" for ev in self.events) and self.damper.compliance_share == 0.0:
            names = [ev.name for ev in self.events if ev.element == "damper"]
            raise ValueError(f"events {names} change the damper, but there is none (damper.compliance_share = 0)")
        for ev in self.events:
            if ev.at_km > self.km:
                raise ValueError(f"event {ev.name!r} at {ev.at_km:g} km is beyond the life's {self.km:g} km")
        return self

    @property
    def years_per_epoch(self) -> float:
        return self.years / self.epochs

    @property
    def km_per_epoch(self) -> float:
        return self.km / self.epochs

    def repetitions(self, drive_duration_s: float) -> float:
        """How many times the representative drive makes up an epoch's driving time."""
        return self.km_per_epoch / self.mean_speed_km_per_h * 3600.0 / drive_duration_s


class VehicleSpread(Model):
    """One vehicle's manufacturing factors (1: the nominal part)."""

    J2: float = 1.0
    stiffness: float = 1.0
    damping: float = 1.0
    backlash: float = 1.0


def vehicle_spread(spread: ManufacturingSpread, seed: int) -> VehicleSpread:
    """The factors of the vehicle with ``seed`` (log-normal, median 1, from its own stream)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    z = rng.standard_normal(4)
    stds = (spread.J2_rel_std, spread.stiffness_rel_std, spread.damping_rel_std, spread.backlash_rel_std)
    f = [math.exp(math.log1p(s) * x) if s > 0 else 1.0 for s, x in zip(stds, z)]
    return VehicleSpread(J2=f[0], stiffness=f[1], damping=f[2], backlash=f[3])


def ambient_temperature_C(t: SeasonalTemperature, age_years: float) -> float:
    """The ambient temperature at ``age_years`` (the life starts on day 0 of a year)."""
    day = (age_years * DAYS_PER_YEAR) % DAYS_PER_YEAR
    return t.mean_C - t.amplitude_K * math.cos(2.0 * math.pi * (day - t.coldest_day) / DAYS_PER_YEAR)


def elastomer_factor(a: ElastomerAging, age_years: float, temperature_C: float) -> float:
    """Stiffness relative to the new part at the reference temperature (at least 0.05)."""
    aged = 1.0 + a.hardening * (1.0 - math.exp(-age_years / a.time_constant_years))
    cold = 1.0 + a.temperature_coeff_per_K * (a.reference_temperature_C - temperature_C)
    return max(aged * cold, 0.05)


def damper_factor(d: TorsionalDamper, age_years: float, transmitted_MJ: float, temperature_C: float) -> float:
    """The damper's stiffness relative to the new part at the reference temperature (at least 0.02)."""
    heat = 1.0 - d.heat_softening * (1.0 - math.exp(-age_years / d.heat_time_constant_years))
    cycles = 1.0 - d.cycle_softening * (1.0 - math.exp(-transmitted_MJ / d.cycle_scale_MJ))
    warm = 1.0 + d.temperature_coeff_per_K * (d.reference_temperature_C - temperature_C)
    return max(heat * cycles * warm, 0.02)


def backlash_at(b0: float, wear_per_MJ: float, growth_per_MJ: float, transmitted_MJ: float) -> float:
    """The half width after ``transmitted_MJ`` from ``b0``: db/dW = wear + growth b."""
    if growth_per_MJ == 0.0:
        return b0 + wear_per_MJ * transmitted_MJ
    e = math.expm1(growth_per_MJ * transmitted_MJ)
    return b0 + (b0 + wear_per_MJ / growth_per_MJ) * e


def km_at(aging: AgingConfig, age_years: float) -> float:
    """The mileage at ``age_years`` (driven at a steady rate over the life)."""
    return age_years / aging.years * aging.km


def events_at(aging: AgingConfig, age_years: float) -> list[AgingEvent]:
    """The events that have happened by ``age_years``."""
    km = km_at(aging, age_years)
    return [ev for ev in aging.events if km >= ev.at_km]


def epoch_ages_years(aging: AgingConfig) -> np.ndarray:
    """The age at the middle of each epoch."""
    return (np.arange(aging.epochs) + 0.5) * aging.years_per_epoch


def plant_at(base: PlantConfig, aging: AgingConfig, vehicle: VehicleSpread, age_years: float,
             transmitted_MJ: float) -> PlantConfig:  # fmt: skip
    """The drive train of ``vehicle`` (start of life: ``base`` times its spread) at
    ``age_years`` after the gears transmitted ``transmitted_MJ``."""
    if not (math.isfinite(age_years) and age_years >= 0.0):
        raise ValueError(f"age_years must be finite and >= 0, got {age_years}")
    if not (math.isfinite(transmitted_MJ) and transmitted_MJ >= 0.0):
        raise ValueError(f"transmitted_MJ must be finite and >= 0, got {transmitted_MJ}")
    T = ambient_temperature_C(aging.temperature, age_years)
    s, sd = aging.mount_compliance_share, aging.damper.compliance_share
    f = {"shaft": elastomer_factor(aging.shaft, age_years, T), "mount": elastomer_factor(aging.mount, age_years, T),
         "damper": damper_factor(aging.damper, age_years, transmitted_MJ, T) if sd > 0.0 else 1.0}  # fmt: skip
    damping_f, backlash_add = 1.0, 0.0
    for ev in events_at(aging, age_years):
        f[ev.element] *= ev.stiffness_factor
        damping_f *= ev.damping_factor
        backlash_add += ev.backlash_add_rad
    # shaft, mounts and damper in series: compliances add, each scaled by its own aging
    compliance = (1.0 - s - sd) / f["shaft"] + s / f["mount"] + (sd / f["damper"] if sd > 0.0 else 0.0)
    stiffness = base.stiffness_Nm_per_rad * vehicle.stiffness / compliance
    backlash = backlash_at(base.backlash_half_width_rad * vehicle.backlash, aging.backlash_wear_rad_per_MJ,
                           aging.backlash_growth_per_MJ, transmitted_MJ) + backlash_add  # fmt: skip
    damping = base.damping_Nms_per_rad * vehicle.damping * max(0.0, 1.0 + aging.damping_change_per_year * age_years) * damping_f
    return base.model_copy(update={"J2_kgm2": base.J2_kgm2 * vehicle.J2, "stiffness_Nm_per_rad": stiffness,
                                   "backlash_half_width_rad": min(backlash, 1.0), "damping_Nms_per_rad": damping})
