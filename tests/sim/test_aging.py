"""Aging laws: monotone hardening and wear, the seasonal temperature, the series stiffness of
shaft and mounts, the manufacturing spread's determinism, and bad inputs named."""

import math

import pytest
from pydantic import ValidationError

from sim.aging import (AgingConfig, ElastomerAging, ManufacturingSpread, SeasonalTemperature, VehicleSpread,
                       ambient_temperature_C, elastomer_factor, plant_at, vehicle_spread)
from sim.config import PlantConfig


def test_new_part_at_reference_temperature_is_nominal():
    a = ElastomerAging(hardening=0.5, reference_temperature_C=20.0)
    assert elastomer_factor(a, 0.0, 20.0) == 1.0
    assert elastomer_factor(a, 100.0 * a.time_constant_years, 20.0) == pytest.approx(1.5)
    assert elastomer_factor(a, 0.0, 0.0) == pytest.approx(1.0 + 20.0 * a.temperature_coeff_per_K)  # stiffer when cold


def test_seasonal_temperature_is_coldest_on_its_day_and_yearly():
    t = SeasonalTemperature(mean_C=10.0, amplitude_K=12.0, coldest_day=30.0)
    cold = ambient_temperature_C(t, 30.0 / 365.25)
    assert cold == pytest.approx(-2.0)
    assert ambient_temperature_C(t, 30.0 / 365.25 + 0.5) == pytest.approx(22.0)
    assert ambient_temperature_C(t, 3.0 + 30.0 / 365.25) == pytest.approx(cold)


def test_series_stiffness_and_wear():
    base = PlantConfig()
    ag = AgingConfig(mount_compliance_share=0.4, temperature=SeasonalTemperature(amplitude_K=0.0, mean_C=20.0),
                     shaft=ElastomerAging(hardening=0.0, temperature_coeff_per_K=0.0),
                     mount=ElastomerAging(hardening=1.0, time_constant_years=1e-6, temperature_coeff_per_K=0.0),
                     backlash_wear_rad_per_MJ=1e-5, damping_change_per_year=-0.02)
    one = VehicleSpread()
    p0 = plant_at(base, ag, one, 0.0, 0.0)
    assert p0.stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad)
    old = plant_at(base, ag, one, 10.0, 1000.0)
    # the mounts' compliance (40 %) halves: 1 / (0.6 + 0.2)
    assert old.stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad / 0.8)
    assert old.backlash_half_width_rad == pytest.approx(base.backlash_half_width_rad + 0.01)
    assert old.damping_Nms_per_rad == pytest.approx(base.damping_Nms_per_rad * 0.8)
    # more work, more wear; never less
    more = plant_at(base, ag, one, 10.0, 2000.0)
    assert more.backlash_half_width_rad > old.backlash_half_width_rad


def test_spread_is_deterministic_per_seed_and_lognormal():
    s = ManufacturingSpread(J2_rel_std=0.1, stiffness_rel_std=0.1)
    a, b, c = vehicle_spread(s, 3), vehicle_spread(s, 3), vehicle_spread(s, 4)
    assert a == b and a != c
    f = [vehicle_spread(s, i).stiffness for i in range(400)]
    assert all(x > 0 for x in f)
    assert math.exp(sum(math.log(x) for x in f) / len(f)) == pytest.approx(1.0, abs=0.02)  # median 1
    assert vehicle_spread(ManufacturingSpread(stiffness_rel_std=0.0, damping_rel_std=0.0, backlash_rel_std=0.0), 5) == VehicleSpread()


def test_bad_inputs_are_named():
    with pytest.raises(ValidationError, match="epochs"):
        AgingConfig(epochs=0)
    with pytest.raises(ValidationError, match="mount_compliance_share"):
        AgingConfig(mount_compliance_share=1.5)
    with pytest.raises(ValueError, match="age_years"):
        plant_at(PlantConfig(), AgingConfig(), VehicleSpread(), -1.0, 0.0)
    with pytest.raises(ValueError, match="transmitted_MJ"):
        plant_at(PlantConfig(), AgingConfig(), VehicleSpread(), 1.0, math.nan)
