"""The seed's test drive as a scenario: uneven tip-ins with zero crossings of the torque and a
braking phase, run without and with control on identical driver input, and its KPIs."""

from __future__ import annotations


from controller.params import ParameterSet
from ocm import loop as lp
from ocm.kpi import damping_kpis
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig, UnevenPedal
from sim.plant import first_mode_hz

__all__ = ["paper_drive", "tip_in_drive", "with_and_without", "damping_report", "RECORD"]

RECORD = ("T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm",
          "w1_rad_s", "w2_rad_s", "w2_meas_rad_s", "w2_valid")  # fmt: skip


def paper_drive(duration_s: float = 24.0, ramp_s: float = 0.04, seed: int = 0) -> DriveConfig:
    """Uneven tip-ins and tip-outs (ramps of ``ramp_s``), zero crossings into regeneration,
    and mechanical braking at the end, like the drives of the seed's Fig. 6/7."""
    pts = [(0.0, 0.0), (1.0, 60.0), (3.0, 20.0), (4.5, 90.0), (6.5, -30.0), (8.5, 40.0), (10.0, 0.0),
           (11.0, 110.0), (13.0, -40.0), (15.0, 70.0), (17.0, 30.0), (18.5, 0.0), (19.5, -20.0)]  # fmt: skip
    pts = [p for p in pts if p[0] < duration_s]
    brake_on = min(20.5, 0.85 * duration_s)
    return DriveConfig(
        duration_s=duration_s,
        driver=StepsProfile(points=pts, ramp_s=ramp_s),
        uneven=UnevenPedal(std_Nm=1.0, band_hz=(0.2, 2.0)),
        brake=StepsProfile(points=[(0.0, 0.0), (brake_on, 120.0)], ramp_s=0.3),
        seed=seed,
    )


def with_and_without(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    ps: ParameterSet,
    seed: int = 0,
    speed_rad_s: float = 0.0,
) -> tuple[dict, dict, dict]:
    """(signals without control, signals with control, KPIs) on the same drive and noise."""
    out = []
    for c in (None, ps):
        loop = lp.make_closed_loop(plant, sensors, timing, drive, c, seed=seed,
                                   observer_delay_samples=ps.observer.delay_samples)
        x0 = None
        if speed_rad_s:
            from sim.plant import initial_plant_state

            x0 = initial_plant_state(plant, speed_rad_s)
        res = lp.simulate(loop, lp.initial_state(loop, x0), record=RECORD)
        sig = {k: v[:, 0] for k, v in res.signals.items()}
        sig["t_s"] = res.t_s
        out.append(sig)
    kpis = damping_kpis(out[0], out[1], timing.sample_time_s, first_mode_hz(plant))
    return out[0], out[1], kpis


def tip_in_drive(level_Nm: float = 60.0, ramp_s: float = 0.04, duration_s: float = 4.0) -> DriveConfig:
    """One clean tip-in at 0.5 s (no uneven pedal, no brake): the drive for the settling time."""
    return DriveConfig(duration_s=duration_s, driver=StepsProfile(points=[(0.0, 0.0), (0.5, level_Nm)], ramp_s=ramp_s))


def damping_report(plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, ps: ParameterSet,
                   seed: int = 0) -> dict:
    """The KPIs of ``ps`` on the seed's drive, with the settling times from a clean tip-in."""
    _, _, k = with_and_without(plant, sensors, timing, paper_drive(seed=seed), ps, seed=seed)
    _, _, kt = with_and_without(plant, sensors, timing, tip_in_drive(), ps, seed=seed)
    k["settling_time_s"] = kt["settling_time_s"]
    k["settling_time_uncontrolled_s"] = kt["settling_time_uncontrolled_s"]
    return k
