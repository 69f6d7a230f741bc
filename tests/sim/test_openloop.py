"""The open-loop runs for identification are the closed loop's plant, bit for bit."""

import numpy as np

from ocm import loop as lp
from sim.config import DriveConfig, PRBSProfile, SensorConfig, TimingConfig
from sim.openloop import N_STATE, identification_record, run_free, run_segments
from tests.conftest import two_mass


def _closed_loop_run(plant, timing, drive):
    loop = lp.make_closed_loop(plant, SensorConfig(w2_delay_samples=0, w2_quantisation_rad_s=0.0), timing, drive, None)
    res = lp.simulate(loop, record=("T_ref_Nm", "T_mot_Nm", "w1_rad_s", "w2_rad_s", "dphi_rad"))
    return {k: v[:, 0] for k, v in res.signals.items()}


def test_free_run_is_the_closed_loop_plant_bit_for_bit():
    timing = TimingConfig(sample_time_s=0.001, rk4_substeps=2)
    plant = two_mass(9.0, J1=0.12, J2=0.8, backlash_half_width_rad=0.01, damping_Nms_per_rad=0.1)
    drive = DriveConfig(duration_s=3.0, driver=PRBSProfile(offset_Nm=5.0, level_Nm=20.0, clock_period_samples=17))
    s = _closed_loop_run(plant, timing, drive)
    P = identification_record(plant, timing, "T_ref")
    out = np.empty((s["T_ref_Nm"].size, N_STATE))
    run_free(P, np.zeros(N_STATE), s["T_ref_Nm"], np.zeros_like(s["T_ref_Nm"]), 0, 0.001, 2, out)
    assert np.array_equal(out[:, 0], s["w1_rad_s"])
    assert np.array_equal(out[:, 1], s["w2_rad_s"])
    assert np.array_equal(out[:, 2], s["dphi_rad"])
    assert np.array_equal(out[:, 3], s["T_mot_Nm"])
    # segments started from the free run's states continue it exactly
    starts = np.array([100, 1234, 2500], dtype=np.int64)
    w1, w2, dp = (np.empty((3, 300)) for _ in range(3))
    run_segments(P, out[starts], s["T_ref_Nm"], np.zeros(out.shape[0]), starts, 300, 0, 0.001, 2, w1, w2, dp)
    for i, k0 in enumerate(starts):
        assert np.array_equal(w1[i], out[k0 : k0 + 300, 0])
        assert np.array_equal(dp[i], out[k0 : k0 + 300, 2])


def test_motor_torque_input_with_first_order_hold_follows_the_motor_loop_run():
    """Driving the mechanics with the sampled T_mot (first-order hold between ticks) instead of
    the motor loop changes the speeds only by the hold error, which shrinks as ts^2."""
    errs = []
    for ts in (0.002, 0.001):
        timing = TimingConfig(sample_time_s=ts)
        plant = two_mass(7.0, backlash_half_width_rad=0.0)
        drive = DriveConfig(duration_s=1.0, driver=PRBSProfile(offset_Nm=5.0, level_Nm=20.0, clock_period_samples=int(0.02 / ts)))
        s = _closed_loop_run(plant, timing, drive)
        P = identification_record(plant, timing, "T_mot")
        out = np.empty((s["T_mot_Nm"].size, N_STATE))
        run_free(P, np.zeros(N_STATE), s["T_mot_Nm"], np.zeros(out.shape[0]), 1, ts, 1, out)
        errs.append(np.max(np.abs(out[:, 0] - s["w1_rad_s"])) / np.ptp(s["w1_rad_s"]))
    assert errs[1] < 1e-3
    assert errs[1] < errs[0] / 3.0  # second order in ts


def test_identification_record_drops_loads_and_torque_loop():
    from sim.config import RoadLoadConfig
    from sim.plant import PLANT_FIELDS

    plant = two_mass(7.0, load=RoadLoadConfig())
    P = dict(zip(PLANT_FIELDS, identification_record(plant, TimingConfig(), "T_mot")))
    assert P["c0"] == P["c1"] == P["c2"] == P["cc2"] == 0.0
    assert P["wm2"] == P["zw2"] == 0.0
    assert dict(zip(PLANT_FIELDS, identification_record(plant, TimingConfig(), "T_ref")))["wm2"] > 0.0
