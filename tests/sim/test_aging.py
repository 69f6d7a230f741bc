"""Aging laws: monotone hardening and wear, the seasonal temperature, the series stiffness of
shaft, mounts and damper, the damper's softening, impact wear, sudden events, the manufacturing spread's determinism, and bad inputs named."""

import math

import pytest
from pydantic import ValidationError

from sim.aging import (AgingConfig, AgingEvent, ElastomerAging, ManufacturingSpread, SeasonalTemperature,
                       TorsionalDamper, VehicleSpread, ambient_temperature_C, backlash_at, damper_factor, elastomer_factor,
                       events_at, km_at, plant_at, vehicle_spread)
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


def _still(**kw):
    """An aging without season and elastomer hardening, the rest from ``kw``."""
    base = dict(temperature=SeasonalTemperature(amplitude_K=0.0, mean_C=20.0), shaft=ElastomerAging(hardening=0.0, temperature_coeff_per_K=0.0),
                mount=ElastomerAging(hardening=0.0, temperature_coeff_per_K=0.0), backlash_wear_rad_per_MJ=0.0,
                damping_change_per_year=0.0)  # fmt: skip
    return AgingConfig(**(base | kw))


def test_damper_softens_with_heat_and_cycles_and_is_in_series():
    d = TorsionalDamper(compliance_share=0.5, heat_softening=0.4, heat_time_constant_years=1e-6, cycle_softening=0.5,
                        cycle_scale_MJ=100.0, temperature_coeff_per_K=0.0)  # fmt: skip
    assert damper_factor(d, 0.0, 0.0, 20.0) == 1.0
    assert damper_factor(d, 5.0, 0.0, 20.0) == pytest.approx(0.6)  # heat alone, saturated
    assert damper_factor(d, 5.0, 100.0, 20.0) == pytest.approx(0.6 * (1.0 - 0.5 * (1.0 - math.exp(-1.0))))
    assert damper_factor(d, 5.0, 1e9, 20.0) == pytest.approx(0.3)  # both saturated
    hot = TorsionalDamper(compliance_share=0.5, heat_softening=0.0, cycle_softening=0.0, temperature_coeff_per_K=0.01)
    assert damper_factor(hot, 0.0, 0.0, 40.0) == pytest.approx(0.8)  # softer when hot
    ag = _still(mount_compliance_share=0.2, damper=d)
    base, one = PlantConfig(), VehicleSpread()
    assert plant_at(base, ag, one, 0.0, 0.0).stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad)
    # the damper (half the compliance) at 0.3 of its stiffness: 1 / (0.3 + 0.2 + 0.5 / 0.3)
    old = plant_at(base, ag, one, 5.0, 1e9)
    assert old.stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad / (0.5 + 0.5 / 0.3))


def test_backlash_impact_growth_solves_its_wear_equation():
    b0, k, g = 0.02, 1e-5, 2e-3
    for W in (0.0, 10.0, 500.0, 2000.0):
        b = backlash_at(b0, k, g, W)
        assert b == pytest.approx((b0 + k / g) * math.exp(g * W) - k / g, rel=1e-12)
    # db/dW = k + g b, numerically
    W, h = 700.0, 1e-3
    slope = (backlash_at(b0, k, g, W + h) - backlash_at(b0, k, g, W - h)) / (2 * h)
    assert slope == pytest.approx(k + g * backlash_at(b0, k, g, W), rel=1e-6)
    assert backlash_at(b0, k, 0.0, 300.0) == pytest.approx(b0 + 300.0 * k)  # Archard alone: linear
    ag = _still(backlash_wear_rad_per_MJ=k, backlash_growth_per_MJ=g)
    base = PlantConfig()
    old = plant_at(base, ag, VehicleSpread(), 10.0, 1000.0)
    assert old.backlash_half_width_rad == pytest.approx(backlash_at(base.backlash_half_width_rad, k, g, 1000.0))
    assert old.backlash_half_width_rad > 5 * base.backlash_half_width_rad  # several-fold


def test_sudden_event_changes_the_drive_train_from_its_mileage_on():
    d = TorsionalDamper(compliance_share=0.4, heat_softening=0.0, cycle_softening=0.0, temperature_coeff_per_K=0.0)
    ev = AgingEvent(name="damper torn", at_km=150000.0, element="damper", stiffness_factor=0.25, damping_factor=0.5,
                    backlash_add_rad=0.01)  # fmt: skip
    ag = _still(years=15.0, km=300000.0, damper=d, events=[ev])
    base, one = PlantConfig(), VehicleSpread()
    assert km_at(ag, 7.5) == pytest.approx(150000.0)
    before, after = plant_at(base, ag, one, 7.49, 0.0), plant_at(base, ag, one, 7.5, 0.0)
    assert events_at(ag, 7.49) == [] and events_at(ag, 7.5) == [ev]
    assert before.stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad)
    assert after.stiffness_Nm_per_rad == pytest.approx(base.stiffness_Nm_per_rad / (0.6 + 0.4 / 0.25))
    assert after.damping_Nms_per_rad == pytest.approx(0.5 * base.damping_Nms_per_rad)
    assert after.backlash_half_width_rad == pytest.approx(base.backlash_half_width_rad + 0.01)


def test_the_default_law_is_the_gentle_one():
    """No damper, linear wear, no events by default: a config without the new keys ages as before."""
    ag = AgingConfig()
    assert ag.damper.compliance_share == 0.0 and ag.backlash_growth_per_MJ == 0.0 and ag.events == []
    base = PlantConfig()
    p = plant_at(base, ag, VehicleSpread(), 15.0, 1000.0)
    T = ambient_temperature_C(ag.temperature, 15.0)
    s = ag.mount_compliance_share
    C = base.stiffness_Nm_per_rad / ((1 - s) / elastomer_factor(ag.shaft, 15.0, T) + s / elastomer_factor(ag.mount, 15.0, T))
    assert p.stiffness_Nm_per_rad == pytest.approx(C, rel=1e-14)
    assert p.backlash_half_width_rad == pytest.approx(base.backlash_half_width_rad + 1000.0 * ag.backlash_wear_rad_per_MJ)


def test_bad_aging_laws_are_named():
    with pytest.raises(ValidationError, match="leave no compliance to the shaft"):
        AgingConfig(mount_compliance_share=0.5, damper=TorsionalDamper(compliance_share=0.5))
    with pytest.raises(ValidationError, match=r"events \['torn'\] change the damper, but there is none"):
        AgingConfig(events=[AgingEvent(name="torn", at_km=1000.0)])
    with pytest.raises(ValidationError, match="event 'late' at 4e\\+06 km is beyond the life's 300000 km"):
        AgingConfig(events=[AgingEvent(name="late", at_km=4.0e6, element="mount")])
    with pytest.raises(ValidationError, match="stiffness_factor"):
        AgingEvent(name="x", at_km=1.0, stiffness_factor=0.0)
    with pytest.raises(ValidationError, match="element"):
        AgingEvent(name="x", at_km=1.0, element="tyre")
