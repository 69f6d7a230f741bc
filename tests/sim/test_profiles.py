"""Driver and excitation profiles: PRBS properties, ramps, steps, bumps, chunk invariance."""


import numpy as np
import pytest

from sim.config import (
    BumpsDisturbance,
    DriveConfig,
    PRBSProfile,
    RoughnessDisturbance,
    SinusoidDisturbance,
    StepsProfile,
    TipInProfile,
    UnevenPedal,
)
from sim.profiles import drive_block, make_drive, prbs_sequence

TS = 0.001


def block(cfg, n=None, k0=0):
    d = make_drive(cfg, TS)
    return drive_block(d, k0, d.n_ticks if n is None else n)


@pytest.mark.parametrize("n_reg, clock", [(5, 1), (7, 20), (10, 3)])
def test_prbs_period_mean_autocorrelation(n_reg, clock):
    P = 2**n_reg - 1
    cfg = DriveConfig(duration_s=3 * P * clock * TS, driver=PRBSProfile(offset_Nm=10.0, level_Nm=4.0,
                      clock_period_samples=clock, register_length=n_reg))
    u = block(cfg)[0]
    period = P * clock
    np.testing.assert_array_equal(u[:period], u[period : 2 * period])  # periodic
    assert not np.array_equal(u[: period // 2], u[period // 2 : period])
    assert set(np.unique(u)) == {6.0, 14.0}
    assert np.mean(u[:period]) == pytest.approx(10.0 + 4.0 / P)  # one more high than low clock
    bits = (u[:period:clock] - 10.0) / 4.0  # one value per register clock
    for lag in range(1, min(P, 40)):
        r = np.dot(bits, np.roll(bits, lag)) / P
        assert r == pytest.approx(-1.0 / P)
    assert np.all(np.diff(np.flatnonzero(np.diff(u) != 0) + 1) % clock == 0)  # changes only on clock ticks


def test_prbs_sequence_is_maximum_length():
    for n in (3, 8, 12):
        s = prbs_sequence(n)
        assert s.size == 2**n - 1
        assert s.sum() == 1.0


def test_tip_in_levels_ramps_and_period():
    p = TipInProfile(high_Nm=80.0, low_Nm=-20.0, period_s=2.0, duty=0.25, ramp_s=0.05, start_s=0.5)
    u = block(DriveConfig(duration_s=5.0, driver=p))[0]
    assert np.all(u[:500] == -20.0)
    k = np.arange(500, 5000)
    ph = (k - 500) % 2000
    np.testing.assert_allclose(u[500 + 1000], u[500 + 1000 + 2000])
    assert u[500 + 50] == pytest.approx(80.0) and u[500 + 25] == pytest.approx(30.0)  # half way up
    assert u[500 + 500 + 25] == pytest.approx(30.0)  # half way down
    assert np.all(u[500:][(ph > 50) & (ph < 500)] == 80.0)
    slope = np.max(np.abs(np.diff(u)))
    assert slope == pytest.approx(100.0 / 50, rel=1e-9)  # slew limit: the ramp


def test_steps_hold_ramp_and_cut_ramp():
    p = StepsProfile(points=[(0.0, 0.0), (1.0, 50.0), (1.02, -30.0), (2.0, 0.0)], ramp_s=0.1)
    u = block(DriveConfig(duration_s=3.0, driver=p))[0]
    assert u[999] == 0.0 and u[1010] == pytest.approx(5.0)
    # the ramp to 50 is cut at 1.02 s (at 10 Nm) and the ramp to -30 starts there
    assert u[1020] == pytest.approx(10.0)
    assert u[1120] == pytest.approx(-30.0) and u[1500] == pytest.approx(-30.0)
    assert u[2100] == pytest.approx(0.0) and u[-1] == 0.0
    stepwise = StepsProfile(points=[(0.0, 1.0), (0.5, 2.0)], ramp_s=0.0)
    v = block(DriveConfig(duration_s=1.0, driver=stepwise))[0]
    assert np.all(v[:500] == 1.0) and np.all(v[500:] == 2.0)


def test_bumps_sinusoid_and_brake():
    cfg = DriveConfig(
        duration_s=2.0,
        disturbances=[BumpsDisturbance(times_s=[0.5, 1.5], amplitude_Nm=40.0, duration_s=0.1),
                      SinusoidDisturbance(amplitude_Nm=2.0, frequency_hz=5.0)],
        brake=StepsProfile(points=[(0.0, 0.0), (1.0, 300.0)], ramp_s=0.0),
    )
    b = block(cfg)
    t = np.arange(2000) * TS
    sine = 2.0 * np.sin(2 * np.pi * 5.0 * t)
    bump = b[2] - sine
    assert np.max(bump) == pytest.approx(40.0, rel=1e-3)
    assert np.all(np.abs(bump[(t < 0.5) | ((t >= 0.6) & (t < 1.5)) | (t >= 1.6)]) < 1e-12)
    assert bump[550] == pytest.approx(40.0)
    assert np.all(b[1][:1000] == 0.0) and np.all(b[1][1000:] == 300.0)


def test_random_components_are_seeded_and_have_their_std():
    cfg = DriveConfig(duration_s=200.0, uneven=UnevenPedal(std_Nm=3.0),
                      disturbances=[RoughnessDisturbance(std_Nm=5.0, band_hz=(1.0, 30.0))], seed=4)
    a, b = block(cfg), block(cfg)
    np.testing.assert_array_equal(a, b)
    c = block(cfg.model_copy(update={"seed": 5}))
    assert not np.array_equal(a, c)
    assert np.std(a[2]) == pytest.approx(5.0, rel=0.1)
    base = block(cfg.model_copy(update={"uneven": UnevenPedal()}))[0]
    assert np.std(a[0] - base) == pytest.approx(3.0, rel=0.1)


def test_drive_blocks_are_chunk_invariant():
    cfg = DriveConfig(duration_s=3.0, driver=PRBSProfile(), uneven=UnevenPedal(std_Nm=1.0),
                      disturbances=[BumpsDisturbance(times_s=[1.0]), RoughnessDisturbance(std_Nm=1.0)])
    d = make_drive(cfg, TS)
    whole = drive_block(d, 0, 3000)
    parts = np.concatenate([drive_block(d, k0, n) for k0, n in ((0, 1), (1, 999), (1000, 7), (1007, 1993))], axis=1)
    np.testing.assert_array_equal(whole, parts)


def _without_table(d):
    """The drive with its uneven pedal evaluated per tick (the table's length set to 0)."""
    from sim.profiles import H_UNEVEN_TAB_N, Drive

    rec = d.record.copy()
    rec[H_UNEVEN_TAB_N] = 0.0
    rec.flags.writeable = False
    return Drive(d.cfg, d.ts, rec)


def test_the_uneven_pedal_table_is_the_per_tick_evaluation_bit_for_bit():
    """The tabulated uneven pedal gives the very values the per-tick multisine gives, in the
    drive blocks, past the table's end, and in a closed-loop run's recorded signals."""
    import dataclasses

    from ocm import loop as lp
    from sim.config import PlantConfig, SensorConfig, TimingConfig
    from sim.profiles import H_UNEVEN_TAB_N

    cfg = DriveConfig(duration_s=20.0, driver=StepsProfile(points=[(0.0, 0.0), (1.0, 60.0), (9.0, -20.0)], ramp_s=0.04),
                      uneven=UnevenPedal(std_Nm=1.0), disturbances=[RoughnessDisturbance(std_Nm=1.0)], seed=11)  # fmt: skip
    d = make_drive(cfg, TS)
    assert d.record[H_UNEVEN_TAB_N] == d.n_ticks
    assert make_drive(cfg, TS) is d  # kept per process
    plain = _without_table(d)
    n = d.n_ticks + 500  # past the end: evaluated
    assert np.array_equal(drive_block(d, 0, n), drive_block(plain, 0, n))
    loop = lp.make_closed_loop(PlantConfig(), SensorConfig(), TimingConfig(), cfg, None, seed=3)
    rec = ("T_driver_Nm", "T_gear_Nm", "w1_rad_s", "w2_meas_rad_s")
    a = lp.simulate(loop, record=rec).signals
    b = lp.simulate(dataclasses.replace(loop, drive=plain), record=rec).signals
    assert all(np.array_equal(a[k], b[k]) for k in rec)


def test_the_uneven_pedal_table_past_the_sine_kernels_range_is_the_per_tick_evaluation():
    """A component whose argument leaves the vectorised sine kernel's range inside the table
    (an absurd phase, a fast component on a long drive): the table switches to the per-value
    sine there and still gives the per-tick values bit for bit."""
    from sim.profiles import H_UNEVEN_N, H_UNEVEN_OFF, H_UNEVEN_TAB_N, H_UNEVEN_TAB_OFF, Drive, _uneven_table
    from sim.sine import KERNEL_LIMIT

    cfg = DriveConfig(duration_s=5.0, uneven=UnevenPedal(std_Nm=1.0, components=3), seed=2)
    d = make_drive(cfg, TS)
    rec = d.record.copy()
    off = int(rec[H_UNEVEN_OFF])
    assert rec[H_UNEVEN_N] == 3
    # the second component's phase beyond the margin (the whole table per value), its argument
    # past the kernel's limit after 50 ticks; the third's frequency leaves the
    # margin after 2000 ticks and the limit after 4000
    rec[off + 3 * 1 + 2] = KERNEL_LIMIT - 0.05 * rec[off + 3 * 1 + 1]
    rec[off + 3 * 2 + 1] = KERNEL_LIMIT / 4.0
    tab = np.empty(int(rec[H_UNEVEN_TAB_N]))
    _uneven_table(rec, tab)
    rec[int(rec[H_UNEVEN_TAB_OFF]) : int(rec[H_UNEVEN_TAB_OFF]) + tab.size] = tab
    rec.flags.writeable = False
    tabled = Drive(d.cfg, d.ts, rec)
    assert np.array_equal(drive_block(tabled, 0, tab.size), drive_block(_without_table(tabled), 0, tab.size))
