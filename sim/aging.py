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
- backlash: gear wear proportional to the transmitted work (Archard's law: wear volume per
  load times sliding distance, here per MJ transmitted by the gears);
- shaft damping: a relative change per year (rubber loses or gains damping as it ages);
- manufacturing spread: per vehicle, log-normal factors on J2, stiffness, damping and backlash
  (:func:`vehicle_spread`), drawn from the vehicle's seed.

Everything is deterministic from the configuration and the seed.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from sim.config import Model, PlantConfig

__all__ = ["SeasonalTemperature", "ElastomerAging", "ManufacturingSpread", "AgingConfig", "VehicleSpread",
           "vehicle_spread", "ambient_temperature_C", "elastomer_factor", "plant_at", "epoch_ages_years"]  # fmt: skip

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
    damping_change_per_year: float = Field(-0.02, ge=-0.2, le=10.0, description="relative, linear in age")
    spread: ManufacturingSpread = ManufacturingSpread()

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
    s = aging.mount_compliance_share
    f_shaft = elastomer_factor(aging.shaft, age_years, T)
    f_mount = elastomer_factor(aging.mount, age_years, T)
    # shaft and mounts in series: compliances add, each scaled by its own aging
    stiffness = base.stiffness_Nm_per_rad * vehicle.stiffness / ((1.0 - s) / f_shaft + s / f_mount)
    backlash = base.backlash_half_width_rad * vehicle.backlash + aging.backlash_wear_rad_per_MJ * transmitted_MJ
    damping = base.damping_Nms_per_rad * vehicle.damping * max(0.0, 1.0 + aging.damping_change_per_year * age_years)
    return base.model_copy(update={"J2_kgm2": base.J2_kgm2 * vehicle.J2, "stiffness_Nm_per_rad": stiffness,
                                   "backlash_half_width_rad": min(backlash, 1.0), "damping_Nms_per_rad": damping})
