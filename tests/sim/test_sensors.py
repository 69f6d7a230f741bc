"""Sensors: exact CAN delay, quantisation, validity, frame loss, jitter, T_mot estimate lag."""

import math

import numpy as np
import pytest

from ocm import loop as lp
from sim.config import ConstantProfile, DriveConfig, SensorConfig, TimingConfig
from tests.conftest import two_mass

REC = ("w2_rad_s", "w2_meas_rad_s", "w2_valid", "w2_age_samples", "w1_rad_s", "w1_meas_rad_s",
       "T_mot_Nm", "T_mot_est_Nm", "T_load_Nm", "T_load_meas_Nm")  # fmt: skip
ACCEL = DriveConfig(duration_s=1.0, driver=ConstantProfile(torque_Nm=40.0))


def run(sensors, drive=ACCEL, seed=0, plant=None):
    loop = lp.make_closed_loop(plant or two_mass(7.0), sensors, TimingConfig(), drive, seed=seed)
    return lp.simulate(loop, record=REC).signals


@pytest.mark.parametrize("N", [0, 1, 7, 10, 25])
def test_can_delay_exact_to_the_tick(N):
    s = run(SensorConfig(w2_delay_samples=N, w2_quantisation_rad_s=0.0))
    w2, w2m, valid = s["w2_rad_s"][:, 0], s["w2_meas_rad_s"][:, 0], s["w2_valid"][:, 0]
    assert np.all(valid[:N] == 0.0) and np.all(w2m[:N] == 0.0)
    assert np.all(valid[N:] == 1.0)
    np.testing.assert_array_equal(w2m[N:], w2[: w2.size - N])
    assert np.all(s["w2_age_samples"][N:, 0] == N)


@pytest.mark.parametrize("Q", [0.5, 0.07, 2.0])
def test_quantisation_step(Q):
    N = 3
    s = run(SensorConfig(w2_delay_samples=N, w2_quantisation_rad_s=Q))
    w2, w2m = s["w2_rad_s"][:, 0], s["w2_meas_rad_s"][N:, 0]
    levels = w2m / Q
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-9)
    err = w2m - w2[: w2.size - N]
    assert np.max(np.abs(err)) <= Q / 2 + 1e-12
    assert len(np.unique(np.round(levels))) > 3  # the signal actually moved across levels


def test_w2_invalid_below_minimum_speed():
    s = run(SensorConfig(w2_delay_samples=5, w2_quantisation_rad_s=0.0, w2_min_speed_rad_s=20.0))
    w2, w2m, valid = s["w2_rad_s"][:, 0], s["w2_meas_rad_s"][:, 0], s["w2_valid"][:, 0]
    sent_fast = np.abs(w2[:-5]) >= 20.0
    np.testing.assert_array_equal(valid[5:] == 1.0, sent_fast)
    assert np.all(w2m[5:][~sent_fast] == 0.0)
    assert sent_fast.any() and (~sent_fast).any()


def test_frame_period_and_loss_and_timeout():
    cfg = SensorConfig(w2_delay_samples=4, w2_quantisation_rad_s=0.0, w2_frame_period_samples=10,
                       w2_frame_loss_probability=0.3, w2_timeout_samples=35)
    s = run(cfg, drive=ACCEL.model_copy(update={"duration_s": 20.0}))
    age, valid = s["w2_age_samples"][:, 0], s["w2_valid"][:, 0]
    w2, w2m = s["w2_rad_s"][:, 0], s["w2_meas_rad_s"][:, 0]
    k = np.arange(age.size)
    got = valid == 1.0
    # a valid value is a frame sent at a multiple of 10 ticks, at least 4 ticks ago
    sent = k[got] - age[got].astype(int)
    assert np.all(sent % 10 == 0) and np.all(age[got] >= 4)
    np.testing.assert_array_equal(w2m[got], w2[sent])
    # losses: the fraction of frames never received is about 0.3 (binomial, 2000 frames)
    received = np.unique(sent)
    frames = np.arange(0, age.size - 4, 10)
    lost = 1.0 - received.size / frames.size
    assert abs(lost - 0.3) < 4 * math.sqrt(0.3 * 0.7 / frames.size)
    # timeout: invalid exactly when the last accepted frame is older than 35 ticks + latency
    assert np.any(~got[100:])
    assert np.all(age[got] <= 35 + 4 + 9)


@pytest.mark.slow
def test_jitter_bounds_and_order():
    J = 5
    cfg = SensorConfig(w2_delay_samples=8, w2_quantisation_rad_s=0.0, w2_jitter_samples=J)
    s = run(cfg)
    age, valid = s["w2_age_samples"][:, 0], s["w2_valid"][:, 0]
    k = np.arange(age.size)
    got = valid == 1.0
    assert np.all((age[got] >= 8) & (age[got] <= 8 + J))
    sent = k[got] - age[got].astype(int)
    assert np.all(np.diff(sent) >= 0)  # frames are delivered in order
    assert len(np.unique(age[got])) > 1


def test_noise_is_seeded_and_has_the_configured_std():
    cfg = SensorConfig(w2_delay_samples=0, w2_quantisation_rad_s=0.0, w1_noise_rad_s=0.2, w2_noise_rad_s=0.5,
                       T_load_noise_Nm=3.0)
    drive = ACCEL.model_copy(update={"duration_s": 20.0})
    a, b, c = run(cfg, drive, seed=1), run(cfg, drive, seed=1), run(cfg, drive, seed=2)
    for key in ("w1_meas_rad_s", "w2_meas_rad_s", "T_load_meas_Nm"):
        np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a[key], c[key])
    for meas, true, sd in (("w1_meas_rad_s", "w1_rad_s", 0.2), ("w2_meas_rad_s", "w2_rad_s", 0.5),
                           ("T_load_meas_Nm", "T_load_Nm", 3.0)):
        n = a[meas][:, 0] - a[true][:, 0]
        assert abs(n.mean()) < 5 * sd / math.sqrt(n.size)
        assert np.std(n) == pytest.approx(sd, rel=0.03)
        assert abs(np.corrcoef(n[1:], n[:-1])[0, 1]) < 0.03  # white


def test_encoder_quantisation_of_w1():
    counts = 64
    s = run(SensorConfig(w2_delay_samples=0, w1_encoder_counts_per_rev=counts))
    q = 2 * math.pi / (counts * 0.001)
    lv = s["w1_meas_rad_s"][:, 0] / q
    np.testing.assert_allclose(lv, np.round(lv), atol=1e-9)
    assert np.max(np.abs(s["w1_meas_rad_s"][:, 0] - s["w1_rad_s"][:, 0])) <= q / 2 + 1e-9


def test_T_mot_estimate_gain_and_first_order_lag():
    tau, gain = 0.01, 1.1
    s = run(SensorConfig(w2_delay_samples=0, T_mot_gain=gain, T_mot_lag_s=tau))
    tm, est = s["T_mot_Nm"][:, 0], s["T_mot_est_Nm"][:, 0]
    a = math.exp(-0.001 / tau)
    y = np.zeros_like(tm)
    acc = 0.0
    for k in range(tm.size):
        acc = a * acc + (1 - a) * tm[k]
        y[k] = gain * acc
    np.testing.assert_allclose(est, y, rtol=1e-12, atol=1e-12)
    # and without error the estimate is the true torque, bit for bit
    s0 = run(SensorConfig(w2_delay_samples=0))
    np.testing.assert_array_equal(s0["T_mot_est_Nm"], s0["T_mot_Nm"])


def test_the_w2_timeout_outlasts_the_frames():
    """Unset, the timeout is 100 ticks or three frame periods plus the jitter where that is
    longer: with 150 ms frames w2 stays valid between frames (the fixed 100 made it invalid for
    the last third of every gap, and the monitor fell back to damping off); a timeout set at or
    below the longest gap is a config error naming both keys."""
    from pydantic import ValidationError

    assert SensorConfig().w2_timeout_samples == 100 and SensorConfig(w2_frame_period_samples=20).w2_timeout_samples == 100
    assert SensorConfig(w2_frame_period_samples=150, w2_jitter_samples=5).w2_timeout_samples == 465
    assert SensorConfig(w2_frame_period_samples=150, w2_timeout_samples=151).w2_timeout_samples == 151
    with pytest.raises(ValidationError, match=r"w2_timeout_samples \(120\) must exceed .* w2_frame_period_samples \+ "
                                              r"w2_jitter_samples = 150"):  # fmt: skip
        SensorConfig(w2_frame_period_samples=150, w2_timeout_samples=120)
    s = run(SensorConfig(w2_delay_samples=10, w2_frame_period_samples=150), drive=ACCEL.model_copy(update={"duration_s": 1.5}))
    valid = s["w2_valid"][:, 0]
    first = int(np.argmax(valid))
    assert first == 10 and np.all(valid[first:] == 1.0)
