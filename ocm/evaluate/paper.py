"""The seed's test drive as a scenario: uneven tip-ins with zero crossings of the torque and a
braking phase, run without and with control on identical driver input, and its KPIs."""

from __future__ import annotations

import math

import numpy as np

from controller.params import ParameterSet
from ocm import loop as lp
from ocm.evaluate.kpi import damping_kpis
from ocm.store.columns import DRIVE_RECORD
from sim.config import (DriveConfig, ExtendedConfig, MotorConfig, PlantConfig, RoadLoadConfig, SensorConfig, StepsProfile,
                        TimingConfig, UnevenPedal)  # fmt: skip
from sim.plant import effective_J2, first_mode_hz, vehicle_inertia_kgm2

__all__ = ["paper_plant", "paper_setup", "paper_runs", "corner_plant", "extended_plant", "mode_hz", "crossing_growth", "paper_drive", "tip_in_drive", "tip_in_residual", "drive_signals", "with_and_without", "damping_report"]


def paper_plant(first_mode_hz_: float = 7.0, J1_kgm2: float = 0.1, J2_wheel_side_kgm2: float = 0.1,
                backlash_half_width_rad: float = 0.02) -> PlantConfig:
    """The design plant of the paper scenario: the two-mass model with a 1500 kg vehicle on the
    road (rolling resistance and drag, lumped into J2 through r/i = 0.3 m / 9), the stiffness
    chosen for the given first mode, a 40 Hz torque loop. The vehicle's inertia makes the
    speed, and with it the load, change slowly, as on the seed's test track."""
    load = RoadLoadConfig()
    J2 = J2_wheel_side_kgm2 + vehicle_inertia_kgm2(load)
    C = (2.0 * math.pi * first_mode_hz_) ** 2 * J1_kgm2 * J2 / (J1_kgm2 + J2)
    return PlantConfig(model="two_mass", J1_kgm2=J1_kgm2, J2_kgm2=J2_wheel_side_kgm2, stiffness_Nm_per_rad=C,
                       damping_Nms_per_rad=0.05, backlash_half_width_rad=backlash_half_width_rad,
                       motor=MotorConfig(bandwidth_hz=40.0, damping_ratio=0.7), load=load)  # fmt: skip


def corner_plant(plant: PlantConfig, j2: float, c: float, backlash: float = 2.0) -> PlantConfig:
    """An uncertainty corner of a plant: J2 (with the vehicle of a road load) times ``j2``, the
    stiffness times ``c``, the backlash times ``backlash``."""
    load = plant.load
    if load.kind == "road":
        load = load.model_copy(update={"vehicle_mass_kg": load.vehicle_mass_kg * j2})
    return plant.model_copy(update={"J2_kgm2": plant.J2_kgm2 * j2, "stiffness_Nm_per_rad": plant.stiffness_Nm_per_rad * c,
                                    "backlash_half_width_rad": plant.backlash_half_width_rad * backlash, "load": load})


def extended_plant(plant: PlantConfig, twist_rad: float = 0.5) -> PlantConfig:
    """The extended validation model of the paper plant: one lumped tyre for two driven wheels
    (2 x 1e5 N per unit slip, 0.3 m relaxation), a shaft 20 % stiffer at ``twist_rad`` (about
    100 Nm here), a little contact damping, Coulomb friction and a 6th-order torque ripple."""
    ext = ExtendedConfig(tyre_slip_stiffness_N=2.0e5, tyre_relaxation_length_m=0.3,
                         progressive_stiffness_Nm_per_rad3=0.2 * plant.stiffness_Nm_per_rad / twist_rad**2,
                         impact_damping_Nms_per_rad2=1.0, motor_coulomb_Nm=0.5, wheel_coulomb_Nm=2.0,
                         ripple_amplitude_Nm=0.5)  # fmt: skip
    return plant.model_copy(update={"model": "extended", "extended": ext})


def paper_setup() -> tuple[PlantConfig, SensorConfig, TimingConfig]:
    """(plant, sensors, timing) of the paper scenario: :func:`paper_plant`, a CAN delay of 10
    ticks and a w2 resolution of 0.5 rad/s (motor-referred) at 1 kHz."""
    return paper_plant(), SensorConfig(w2_delay_samples=10, w2_quantisation_rad_s=0.5), TimingConfig(sample_time_s=0.001)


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


def drive_signals(plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, drive: DriveConfig,
                  ps: ParameterSet | None, observer_delay_samples: int, seed: int = 0, speed_rad_s: float = 0.0) -> dict:
    """One vehicle's :data:`ocm.store.columns.DRIVE_RECORD` and ``t_s`` over ``drive`` with the
    set ``ps`` (None: without control), from rest or at ``speed_rad_s``."""
    loop = lp.make_closed_loop(plant, sensors, timing, drive, ps, seed=seed, observer_delay_samples=observer_delay_samples)
    x0 = None
    if speed_rad_s:
        from sim.plant import initial_plant_state

        x0 = initial_plant_state(plant, speed_rad_s)
    res = lp.simulate(loop, lp.initial_state(loop, x0), record=DRIVE_RECORD)
    sig = {k: v[:, 0] for k, v in res.signals.items()}
    sig["t_s"] = res.t_s
    return sig


def with_and_without(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    ps: ParameterSet,
    seed: int = 0,
    speed_rad_s: float = 0.0,
    f0_hz: float | None = None,
) -> tuple[dict, dict, dict]:
    """(signals without control, signals with control, KPIs) on the same drive and noise; the
    KPIs around ``f0_hz`` (default :func:`mode_hz`)."""
    out = [drive_signals(plant, sensors, timing, drive, c, ps.observer.delay_samples, seed, speed_rad_s) for c in (None, ps)]
    f0 = f0_hz or mode_hz(plant, out[0]["T_gear_Nm"], timing.sample_time_s)
    kpis = damping_kpis(out[0], out[1], timing.sample_time_s, f0,
                        inertias_kgm2=(plant.J1_kgm2, effective_J2(plant)))
    return out[0], out[1], kpis


def crossing_growth(off: dict, on: dict, ts: float, f0_hz: float, window_s: float = 0.4) -> np.ndarray:
    """At every zero crossing of a tip-in or tip-out (not the pedal's jitter around zero): the
    largest oscillation of T_gear (:func:`sim.analysis.oscillation`) in ``window_s`` after it,
    with control over without (> 1: control made the crossing worse)."""
    from sim.analysis import oscillation

    Td = np.asarray(off["T_driver_Nm"])
    n = int(round(0.06 / ts))
    zc = np.flatnonzero(np.sign(Td[1:]) != np.sign(Td[:-1]))
    zc = [i for i in zc if abs(Td[min(i + n, Td.size - 1)] - Td[max(i - n, 0)]) > 20.0]
    w = int(round(window_s / ts))
    a_off = np.abs(oscillation(off["T_gear_Nm"], ts, f0_hz))
    a_on = np.abs(oscillation(on["T_gear_Nm"], ts, f0_hz))
    return np.array([a_on[i : i + w].max() / a_off[i : i + w].max() for i in zc])


def mode_hz(plant: PlantConfig, T_gear_uncontrolled=None, ts: float = 0.001) -> float:
    """The first mode the KPIs look at: the two-mass model's eigenfrequency, or for the
    extended model (tyre, vehicle, progressive stiffness) and a user plant the dominant
    frequency of the uncontrolled shaft torque within an octave of the two-mass model's (the
    extended model's with the vehicle lumped into J2, a user plant's two-mass keys)."""
    if plant.model == "two_mass" or T_gear_uncontrolled is None:
        return first_mode_hz(plant)
    from sim.analysis import dominant_frequency_hz

    if plant.model == "user":
        f = first_mode_hz(plant)
    else:
        J2 = plant.J2_kgm2 + vehicle_inertia_kgm2(plant.load)
        f = math.sqrt(plant.stiffness_Nm_per_rad * (1.0 / plant.J1_kgm2 + 1.0 / J2)) / (2.0 * math.pi)
    x = np.asarray(T_gear_uncontrolled, dtype=float)
    return dominant_frequency_hz(x - np.convolve(x, np.ones(51) / 51, mode="same"), ts, 0.5 * f, 2.0 * f)


def tip_in_drive(level_Nm: float = 60.0, ramp_s: float = 0.04, duration_s: float = 4.0) -> DriveConfig:
    """One clean tip-in at 0.5 s (no uneven pedal, no brake): the drive for the settling time."""
    return DriveConfig(duration_s=duration_s, driver=StepsProfile(points=[(0.0, 0.0), (0.5, level_Nm)], ramp_s=ramp_s))


def tip_in_residual(run: dict, ts: float, f0_hz: float, inertias_kgm2: tuple[float, float], tail_s: float = 1.0) -> float:
    """The oscillation a clean tip-in (:func:`tip_in_drive`) leaves at the end of its probe: the
    largest envelope of the first mode's oscillation in T_gear (T_gear less the quasi-static
    shaft torque, low-passed at 2 f0, through the peaks of its half-waves: what the settling
    time reads) over the last ``tail_s`` before the record's last two periods (the filter's
    edge), in Nm. Where the settling time is the probe's length, this says what is left: a
    decay still running (without control) or an oscillation the loop keeps up (a forced one,
    e.g. from the quantised wheel speed in frames)."""
    from ocm.evaluate.kpi import mode_envelope, mode_period_ticks, quasi_static_gear_torque

    x = np.asarray(run["T_gear_Nm"], float) - quasi_static_gear_torque(run["T_mot_Nm"], run["T_load_Nm"], *inertias_kgm2)
    env = mode_envelope(x, ts, f0_hz)
    end = env.size - 2 * mode_period_ticks(f0_hz, ts)
    seg = env[max(0, end - int(round(tail_s / ts))) : end]
    if seg.size == 0:
        raise ValueError(f"a record of {env.size * ts:.3f} s has no tail of {tail_s} s before its edge")
    return float(seg.max())


def paper_runs(plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, ps: ParameterSet,
               seed: int = 0) -> tuple[dict, dict, dict]:
    """The seed's drive without and with ``ps``: (signals without, signals with, KPIs), the
    settling times taken from a clean tip-in and the largest growth at a zero crossing
    (:func:`crossing_growth`) added."""
    off, on, k = with_and_without(plant, sensors, timing, paper_drive(seed=seed), ps, seed=seed)
    _, _, kt = with_and_without(plant, sensors, timing, tip_in_drive(), ps, seed=seed, f0_hz=k["f0_hz"])
    k["settling_time_s"] = kt["settling_time_s"]
    k["settling_time_uncontrolled_s"] = kt["settling_time_uncontrolled_s"]
    g = crossing_growth(off, on, timing.sample_time_s, k["f0_hz"])
    k["crossing_growth_max"] = float(g.max()) if g.size else math.nan  # NaN: no zero crossing
    return off, on, k


def damping_report(plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, ps: ParameterSet,
                   seed: int = 0) -> dict:
    """The KPIs of :func:`paper_runs`."""
    return paper_runs(plant, sensors, timing, ps, seed)[2]
