"""Physics of the plant models, checked by invariants on simulations through the runner."""

import math

import numpy as np
import pytest

from ocm import loop as lp
from sim.analysis import dominant_frequency_hz
from sim.config import (
    CoefficientLoadConfig,
    ConstantProfile,
    DriveConfig,
    ExtendedConfig,
    PlantConfig,
    RoadLoadConfig,
    SensorConfig,
    StepsProfile,
    TimingConfig,
)
from numba import njit

from sim.plant import effective_J2, first_mode_hz, plant_record, spring_energy
from sim.plant import gear_torque as _gear_torque


@njit
def _gt1(x, dw, C, d, phiB):
    return _gear_torque(x, dw, C, d, phiB, 1)


@njit
def _gt8(x, dw, C, d, phiB):
    return _gear_torque(x, dw, C, d, phiB, 8)


def gear_torque(x, dw, C, d, phiB, W):
    """The compiled kernel, both code paths (single lane with branches, tiles with min/max)."""
    return (_gt1 if W == 1 else _gt8)(x, dw, C, d, phiB)
from tests.conftest import two_mass

NO_DRIVE = DriveConfig(duration_s=1.0, driver=ConstantProfile(torque_Nm=0.0))
SENS = SensorConfig(w2_delay_samples=0, w2_quantisation_rad_s=0.0)


def free_response(plant, seconds, dphi0=0.05, timing=TimingConfig(), record=("w1_rad_s", "w2_rad_s", "dphi_rad", "T_gear_Nm")):
    loop = lp.make_closed_loop(plant, SENS, timing, NO_DRIVE.model_copy(update={"duration_s": seconds}))
    x0 = np.zeros(5)
    x0[2] = dphi0
    return lp.simulate(loop, lp.initial_state(loop, x0), record=record)


@pytest.mark.parametrize(
    "f0, J1, J2",
    [(2.0, 0.1, 0.35), (7.0, 0.1, 0.35), (13.0, 0.05, 1.2), (40.0, 0.2, 0.6)],
)
def test_in_contact_eigenfrequency_from_free_response_fft(f0, J1, J2):
    plant = two_mass(f0, J1, J2, damping_Nms_per_rad=0.0, backlash_half_width_rad=0.0)
    assert first_mode_hz(plant) == pytest.approx(f0, rel=1e-12)
    res = free_response(plant, seconds=max(20.0, 100.0 / f0))
    w1 = res.signals["w1_rad_s"][:, 0]
    f_est = dominant_frequency_hz(w1, 0.001, 0.5, 100.0)
    expected = math.sqrt(plant.stiffness_Nm_per_rad * (1 / J1 + 1 / J2)) / (2 * math.pi)
    assert f_est == pytest.approx(expected, rel=5e-3)


@pytest.mark.parametrize("phiB", [0.0, 0.01])
def test_energy_conserved_without_damping_and_load(phiB):
    plant = two_mass(7.0, damping_Nms_per_rad=0.0, backlash_half_width_rad=phiB)
    res = free_response(plant, seconds=10.0, dphi0=0.05 + phiB)
    w1, w2, dphi = (res.signals[k][:, 0] for k in ("w1_rad_s", "w2_rad_s", "dphi_rad"))
    J2 = effective_J2(plant)
    E = 0.5 * plant.J1_kgm2 * w1**2 + 0.5 * J2 * w2**2 + spring_energy(plant, dphi)
    drift = np.max(np.abs(E - E[0])) / E[0]
    if phiB == 0.0:
        # the only loss is RK4's own: its amplification factor for an undamped mode is
        # 1 - (w h)^6 / 144 per step, i.e. (w h)^6 / 72 of the energy per step
        wh = 2 * math.pi * first_mode_hz(plant) * 0.001
        assert drift == pytest.approx(len(E) * wh**6 / 72, rel=0.05)
    else:
        # impacts at the dead-zone edges (a kink in the force) cost a local error each
        assert drift < 2e-3
    # momentum is conserved too (no external torque)
    p = plant.J1_kgm2 * w1 + J2 * w2
    assert np.max(np.abs(p - p[0])) < 1e-10


def test_damping_dissipates_energy_monotonically():
    plant = two_mass(7.0, damping_Nms_per_rad=0.5, backlash_half_width_rad=0.0)
    res = free_response(plant, seconds=3.0)
    w1, w2, dphi = (res.signals[k][:, 0] for k in ("w1_rad_s", "w2_rad_s", "dphi_rad"))
    E = 0.5 * plant.J1_kgm2 * w1**2 + 0.5 * effective_J2(plant) * w2**2 + spring_energy(plant, dphi)
    assert np.all(np.diff(E) <= 1e-12)
    assert E[-1] < 0.5 * E[0]


def test_no_shaft_torque_inside_dead_zone_and_continuous_at_contact():
    C, d, phiB = 150.0, 0.3, 0.02
    for W in (1, 8):  # both code paths of the kernel
        inside = [gear_torque(x, 1.7, C, d, phiB, W) for x in np.linspace(-phiB, phiB, 101)]
        assert all(t == 0.0 for t in inside)
        for eps in (1e-3, 1e-6, 1e-9):
            assert gear_torque(phiB + eps, 0.0, C, d, phiB, W) == pytest.approx(C * eps, rel=1e-6)
            assert gear_torque(-phiB - eps, 0.0, C, d, phiB, W) == pytest.approx(-C * eps, rel=1e-6)
            # the damping term also starts from zero at contact (it is not applied at the edge)
            assert abs(gear_torque(phiB + eps, 1.0, C, d, phiB, W) - d - C * eps) < 1e-9
        assert gear_torque(phiB, 5.0, C, d, phiB, W) == 0.0
    # and in a simulation: every recorded tick with |dphi| <= phiB has zero shaft torque
    plant = two_mass(7.0, damping_Nms_per_rad=0.2, backlash_half_width_rad=0.03)
    res = free_response(plant, seconds=2.0, dphi0=0.06)
    dphi, tg = res.signals["dphi_rad"][:, 0], res.signals["T_gear_Nm"][:, 0]
    inside = np.abs(dphi) <= 0.03
    assert inside.any() and (~inside).any()
    assert np.all(tg[inside] == 0.0)
    # outside: the spring-damper law of the sign convention, recomputed from the recorded state
    dw = res.signals["w1_rad_s"][:, 0] - res.signals["w2_rad_s"][:, 0]
    e = dphi - np.clip(dphi, -0.03, 0.03)
    expect = plant.stiffness_Nm_per_rad * e + 0.2 * dw
    np.testing.assert_allclose(tg[~inside], expect[~inside], rtol=1e-12, atol=1e-12)


def test_motor_torque_loop_is_a_second_order_lag():
    """T_mot follows a step of T_ref like wn^2/(s^2 + 2 zeta wn s + wn^2) (plant blocked by a stiff shaft)."""
    plant = two_mass(7.0, backlash_half_width_rad=0.0)
    drive = DriveConfig(duration_s=0.2, driver=ConstantProfile(torque_Nm=10.0))
    loop = lp.make_closed_loop(plant, SENS, TimingConfig(), drive)
    res = lp.simulate(loop, record=("T_mot_Nm",))
    tm = res.signals["T_mot_Nm"][:, 0]
    wn, z = 2 * math.pi * 40.0, 0.7
    t = res.t_s
    wd = wn * math.sqrt(1 - z * z)
    exact = 10.0 * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t)))
    assert np.max(np.abs(tm - exact)) < 1e-3


def test_road_load_is_referred_to_the_motor():
    road = RoadLoadConfig(vehicle_mass_kg=1500, wheel_radius_m=0.3, gear_ratio=9.0, rolling_resistance_coeff=0.01,
                          drag_area_m2=0.6, grade_percent=5.0)
    plant = PlantConfig(J2_kgm2=0.05, load=road)
    rec = dict(zip(__import__("sim.plant", fromlist=["PLANT_FIELDS"]).PLANT_FIELDS, plant_record(plant, TimingConfig())))
    ri = 0.3 / 9.0
    th = math.atan(0.05)
    assert rec["c0"] == pytest.approx(1500 * 9.80665 * math.sin(th) * ri)
    assert rec["cc2"] == pytest.approx(1500 * 9.80665 * math.cos(th) * 0.01 * ri)
    assert rec["c2"] == pytest.approx(0.5 * 1.2 * 0.6 * ri**3)
    assert effective_J2(plant) == pytest.approx(0.05 + 1500 * ri**2)
    assert rec["iJ2"] == pytest.approx(1.0 / (0.05 + 1500 * ri**2))


def test_vehicle_rolls_down_and_brake_holds_it():
    """Grade accelerates the vehicle backwards; a brake torque above the grade torque holds it near rest."""
    road = RoadLoadConfig(grade_percent=10.0, rolling_resistance_coeff=0.0, drag_area_m2=0.0)
    plant = PlantConfig(J2_kgm2=0.05, load=road, backlash_half_width_rad=0.0)
    grade_T = plant_record(plant, TimingConfig())[list(__import__("sim.plant", fromlist=["x"]).PLANT_FIELDS).index("c0")]
    free = DriveConfig(duration_s=1.0, driver=ConstantProfile(torque_Nm=0.0))
    held = free.model_copy(update={"brake": StepsProfile(points=[(0.0, 2.0 * grade_T)], ramp_s=0.0)})
    out = {}
    for name, drv in (("free", free), ("held", held)):
        loop = lp.make_closed_loop(plant, SENS, TimingConfig(), drv)
        res = lp.simulate(loop, record=("w2_rad_s",))
        out[name] = res.signals["w2_rad_s"][-1, 0]
    J = effective_J2(plant) + plant.J1_kgm2
    assert out["free"] == pytest.approx(-grade_T / J * 1.0, rel=0.02)  # rolls back at grade/J
    assert abs(out["held"]) < 1e-2 * abs(out["free"])


@pytest.mark.slow
def test_extended_model_with_stiff_tyre_matches_lumped_two_mass():
    """With a very stiff, short-relaxation tyre and no extra effects, the extended model's shaft
    torque follows the design model in which the vehicle is lumped into J2."""
    road = RoadLoadConfig(vehicle_mass_kg=1200.0, rolling_resistance_coeff=0.0, drag_area_m2=0.0)
    base = dict(J1_kgm2=0.1, J2_kgm2=0.05, stiffness_Nm_per_rad=800.0, damping_Nms_per_rad=1.0,
                backlash_half_width_rad=0.0, load=road)
    design = PlantConfig(model="two_mass", **base)
    ext = PlantConfig(model="extended", extended=ExtendedConfig(tyre_slip_stiffness_N=5e6, tyre_relaxation_length_m=0.05), **base)
    drive = DriveConfig(duration_s=2.0, driver=StepsProfile(points=[(0.0, 0.0), (0.2, 60.0)], ramp_s=0.02))
    tg = {}
    for name, p in (("design", design), ("ext", ext)):
        loop = lp.make_closed_loop(p, SENS, TimingConfig(rk4_substeps=4), drive)
        tg[name] = lp.simulate(loop, record=("T_gear_Nm",)).signals["T_gear_Nm"][:, 0]
    assert np.max(np.abs(tg["ext"] - tg["design"])) < 0.05 * np.max(np.abs(tg["design"]))


def test_extended_effects_change_the_response():
    road = RoadLoadConfig()
    base = dict(J2_kgm2=0.05, load=road, backlash_half_width_rad=0.01)
    drive = DriveConfig(duration_s=1.0, driver=StepsProfile(points=[(0.0, 0.0), (0.1, 80.0)], ramp_s=0.02))
    plain = PlantConfig(model="extended", **base)
    rich = PlantConfig(model="extended", extended=ExtendedConfig(progressive_stiffness_Nm_per_rad3=1e6,
                       impact_damping_Nms_per_rad2=50.0, motor_coulomb_Nm=1.0, ripple_amplitude_Nm=2.0), **base)
    out = {}
    for name, p in (("plain", plain), ("rich", rich)):
        loop = lp.make_closed_loop(p, SENS, TimingConfig(rk4_substeps=2), drive)
        res = lp.simulate(loop, record=("T_gear_Nm", "w3_rad_s"))
        out[name] = res.signals
        assert np.all(np.isfinite(res.signals["T_gear_Nm"]))
    assert not np.allclose(out["plain"]["T_gear_Nm"], out["rich"]["T_gear_Nm"])
    assert out["plain"]["w3_rad_s"][-1, 0] > 0.0  # the vehicle moves forward


def test_extended_requires_road_load():
    with pytest.raises(ValueError, match="extended"):
        PlantConfig(model="extended", load=CoefficientLoadConfig())


def test_the_rk4_check_reads_the_simulated_tick_map():
    """sim.plant.integration_check's one-tick factors are the eigenvalues of the map the compiled
    loop makes of a tick (measured from unit states, backlash 0 so the plant is linear), at a
    sample time where RK4's error is visible (4 ms: 1.5 % on the 40 Hz torque loop); its
    modes are the shaft's first mode, the torque loop's pair and the rigid body's."""
    from sim.plant import RK4_MODE_ERROR, drive_train_modes, integration_check

    plant = two_mass(7.0, damping_Nms_per_rad=0.3, backlash_half_width_rad=0.0,
                     load=CoefficientLoadConfig(linear_Nms_per_rad=0.5))  # fmt: skip
    s = drive_train_modes(plant)
    osc = s[s.imag > 0]
    assert sorted(abs(osc) / (2 * math.pi)) == pytest.approx([first_mode_hz(plant), 40.0], rel=2e-3)
    assert min(abs(s)) == pytest.approx(0.5 / (0.1 + 0.35), rel=1e-2)  # the rigid body, braked by the viscous load
    for ts, n in ((0.004, 1), (0.004, 2), (0.001, 1)):
        timing = TimingConfig(sample_time_s=ts, rk4_substeps=n)
        loop = lp.make_closed_loop(plant, SENS, timing, NO_DRIVE)
        # from a wound-up shaft (gear_torque is 0 at dphi = 0 exactly: the contact's edge), the plant affine
        tick = lambda x: lp.plant_state(loop, lp.advance(loop, lp.initial_state(loop, x), 1)[0])[0]  # noqa: E731
        base = np.array([0.0, 0.0, 10.0, 0.0, 0.0])
        M = np.column_stack([tick(base + e) - tick(base) for e in np.eye(5)])
        z = np.linalg.eigvals(M)
        h = ts / n
        r = 1 + s * h + (s * h) ** 2 / 2 + (s * h) ** 3 / 6 + (s * h) ** 4 / 24
        assert np.sort_complex(z) == pytest.approx(np.sort_complex(r**n), abs=1e-12)
        chk = integration_check(plant, timing)
        err = np.abs(np.log(r.astype(complex)) / h - s) / np.abs(s)
        assert chk.stable and chk.mode_error == pytest.approx(err.max(), rel=1e-9) and chk.worst_hz == pytest.approx(40.0)
        assert (chk.mode_error > RK4_MODE_ERROR) == (ts / n == 0.004)
        assert chk.substeps_needed == (2 if ts == 0.004 else 1)  # the fewest that keep it within 1 %


def test_a_sample_time_that_integrates_the_plant_unstably_is_refused_and_an_inaccurate_one_warned(tmp_path):
    """20 ms ticks make RK4 run away on the 40 Hz torque loop: a config error naming the keys and
    the substeps that fix it (exit 2 from the CLI, nothing written), and an error for a sampled
    vehicle of a batch; 10 ms ticks are stable but integrate the torque loop 64 % off: a warning
    with the substeps that bring it within 1 %; with them, neither."""
    import warnings

    from typer.testing import CliRunner

    from ocm.cli import app
    from ocm.config import ConfigError, parse_config
    from sim.plant import IntegrationAccuracyWarning

    doc = {"plant": {"J1_kgm2": 0.1, "J2_kgm2": 0.35, "stiffness_Nm_per_rad": 500.0}}
    with pytest.raises(ConfigError, match=r"sample_time_s = 0.02 s with rk4_substeps = 1 integrates the plant unstably.*"
                                          r"set \[timing\] rk4_substeps = 6"):  # fmt: skip
        parse_config(doc | {"timing": {"sample_time_s": 0.02}})
    with pytest.warns(IntegrationAccuracyWarning, match=r"the torque loop.s 40.0 Hz mode with a 63.7 % error.*rk4_substeps = 3"):
        parse_config(doc | {"timing": {"sample_time_s": 0.01}})
    with warnings.catch_warnings():
        warnings.simplefilter("error", IntegrationAccuracyWarning)
        parse_config(doc | {"timing": {"sample_time_s": 0.01, "rk4_substeps": 3}})
        parse_config(doc | {"timing": {"sample_time_s": 0.02, "rk4_substeps": 6}})
    (tmp_path / "coarse.toml").write_text("[plant]\nstiffness_Nm_per_rad = 500.0\n[timing]\nsample_time_s = 0.02\n")
    r = CliRunner().invoke(app, ["run", str(tmp_path / "coarse.toml"), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and "rk4_substeps = 6" in r.output and not (tmp_path / "out").exists()
    stiff = two_mass(7.0), two_mass(150.0)  # a sampled vehicle no config check saw (its shaft mode runs away)
    with pytest.raises(ValueError, match=r"vehicle 1: sample_time_s = 0.004 s .* unstably \(RK4 makes the drive train.s 150.0 Hz mode grow"):
        lp.make_closed_loop(list(stiff), SENS, TimingConfig(sample_time_s=0.004), NO_DRIVE)
