"""The compiled monitor: its band gains equal scipy's filters, each fault shows on the signal
that has it and not on clean signals, and the state is explicit (inputs never modified)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import sosfilt

from reflective.faults import SET_FAULTS
from reflective.monitor import (FAULT_NAMES, STATE_FIELDS, MonitorConfig, monitor_init, monitor_periods, monitor_restart,
                               monitor_retune, monitor_step, observation, reset_baseline)

TS = 0.001


def _drive(n=4000, f=7.0, seed=0):
    """A drive at 20 rad/s with a 7 Hz oscillation of w1 and an uneven driver torque."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    Td = 40.0 + 10.0 * np.sin(2 * np.pi * f * t) + rng.normal(0, 1, n)
    w1 = 20.0 + 0.5 * np.sin(2 * np.pi * f * t + 0.3)
    w2 = 20.0 + 0.1 * np.sin(2 * np.pi * f * t)
    return {"w1_meas_rad_s": w1, "w2_meas_rad_s": w2, "w2_valid": np.ones(n), "T_mot_est_Nm": Td + rng.normal(0, 0.1, n),
            "T_driver_Nm": Td, "T_gear_hat_Nm": Td * 0.9, "T_ref_Nm": Td, "w1_innovation_rad_s": rng.normal(0, 0.01, n)}


def _run(cfg, sig, period=10, st=None, saturated=None):
    """The monitor period by period; ``saturated``: per tick whether the envelope saturated (the
    real-time layer's counter total given at each period's end)."""
    st = st or monitor_init(cfg, 20.0, 40.0)
    sat = np.zeros(sig["w1_meas_rad_s"].size) if saturated is None else np.asarray(saturated, dtype=float)
    obs = []
    for k in range(0, sig["w1_meas_rad_s"].size, period):
        cnt = {"n_bad_input": 0.0, "n_bad_state": 0.0, "n_saturated": float(sat[: k + period].sum())}
        st, o = monitor_step(cfg, st, {n: v[k : k + period] for n, v in sig.items()}, cnt)
        obs.append(o)
    return st, obs


def test_band_gain_equals_scipy_filters():
    cfg = MonitorConfig(ts=TS, f0_hz=7.0)
    sig = _drive()
    st0 = monitor_init(cfg, 20.0, 40.0)
    st, obs = _run(cfg, sig, period=25)
    # the same gain from scipy's sosfilt over the whole record with the same initial states
    y, _ = sosfilt(st0.sos, sig["w1_meas_rad_s"], zi=st0.z[0])
    yd, _ = sosfilt(st0.sos, sig["T_driver_Nm"], zi=st0.z[1])
    a = math.exp(-25 * TS / cfg.energy_tau_s)
    E = X = 0.0
    for i, k in enumerate(range(0, y.size, 25)):
        E = a * E + (1 - a) * np.mean(y[k : k + 25] ** 2)
        X = a * X + (1 - a) * np.mean(yd[k : k + 25] ** 2)
        ref = math.sqrt(E / X) if X > cfg.min_excitation_Nm**2 else math.nan
        assert obs[i].oscillation_gain == pytest.approx(ref, rel=1e-12, nan_ok=True)
    assert math.isfinite(st["baseline"])  # learnt after baseline_after_s


def test_clean_drive_has_no_fault_and_inputs_are_not_modified():
    cfg = MonitorConfig(ts=TS, f0_hz=7.0, J1_kgm2=0.1)
    sig = _drive()
    copy = {k: v.copy() for k, v in sig.items()}
    st0 = monitor_init(cfg, 20.0, 40.0)
    x0, z0 = st0.x.copy(), st0.z.copy()
    _, obs = _run(cfg, sig, st=st0)
    assert all(not o.faults and not o.drifted for o in obs)
    assert all(np.array_equal(sig[k], copy[k]) for k in sig)
    assert np.array_equal(st0.x, x0, equal_nan=True) and np.array_equal(st0.z, z0)


@pytest.mark.parametrize("fault", [f for f in FAULT_NAMES if f not in SET_FAULTS])
def test_each_fault_is_seen_in_the_period_it_starts(fault):
    cfg = MonitorConfig(ts=TS, f0_hz=7.0, J1_kgm2=0.1, w2_stuck_ticks=60, max_twist_rad=0.05)
    sig = _drive()
    t = np.arange(sig["w1_meas_rad_s"].size) * TS
    a = 2000
    if fault == "nonfinite_input":
        sig["w1_meas_rad_s"][a] = np.nan
    elif fault == "w2_lost":
        sig["w2_valid"][a:] = 0.0
    elif fault == "w2_stuck":  # w2 frozen while the vehicle accelerates away
        sig["w1_meas_rad_s"][a:] += 300.0 * (t[a:] - t[a])
        sig["w2_meas_rad_s"][a:] = sig["w2_meas_rad_s"][a]
    elif fault == "w1_stuck":
        sig["w1_meas_rad_s"][a:] = 60.0
    elif fault == "T_mot_stuck":
        sig["T_mot_est_Nm"][a:] = -30.0
    elif fault == "observer_divergence":
        sig["T_gear_hat_Nm"][a] = 1.0e4
    _, obs = _run(cfg, sig)
    first = next(i for i, o in enumerate(obs) if o.faults)
    assert fault in obs[first].faults
    assert a // 10 <= first <= a // 10 + 30  # within its persistence time (w2_stuck: 60 ticks)


@pytest.mark.parametrize("f0", [7.0, 2.0])
def test_a_loop_at_the_envelope_limit_is_unstable_a_tip_in_transient_is_not(f0):
    """set_unstable: the envelope saturated in 70 % of the ticks from 2 s on (a limit cycle) on a
    steady drive is seen when the share smoothed over max(0.5 s, 4 periods of the mode) passes
    0.5, to the period (with the mode excited by the driver it is not: a damper at its limit);
    saturated in every tick for 0.3 s (a tip-in's transient, longer than any measured) it is not.
    A retuned monitor keeps the smoothed share, a new drive starts it from 0."""
    cfg = MonitorConfig(ts=TS, f0_hz=f0, J1_kgm2=0.1)
    tau = max(0.5, 4.0 / f0)
    assert cfg.unstable_time_constant_s() == tau
    n, a, p = 8000, 2000, 10
    sig = _oscillating(lambda t: 1e-3 + 0.0 * t, n=n, f=f0)  # a steady drive: no excitation the saturation would follow
    cycle = np.zeros(n)
    cycle[a:] = (np.arange(n - a) % 10) < 7
    st, obs = _run(cfg, sig, saturated=cycle)
    first = next(i for i, o in enumerate(obs) if o.faults)
    assert obs[first].faults == {"set_unstable"} and all("set_unstable" in o.faults for o in obs[first:])
    u = math.exp(-p * TS / tau)
    expected = a // p + math.ceil(math.log(1.0 - 0.5 / 0.7) / math.log(u)) - 1
    assert first == expected
    _, driven = _run(cfg, _drive(n=n, f=f0), saturated=cycle)  # the driver exciting the mode throughout
    assert not any("set_unstable" in o.faults for o in driven)
    transient = np.zeros(n)
    transient[a : a + 300] = 1.0
    st_t, obs = _run(cfg, sig, saturated=transient)
    assert not any(o.faults for o in obs) and max(o.degraded for o in obs)  # degraded while saturated, no fault
    assert monitor_retune(MonitorConfig(ts=TS, f0_hz=10.0), st, 20.0, 40.0)["saturated_share"] == st["saturated_share"] > 0.5
    # the observer diverging after the envelope saturated for a while: the set's fault; right
    # after a glitch (a low share) it is not
    for share, blamed in ((0.3, True), (0.03, False)):
        st0 = monitor_init(cfg, 20.0, 40.0)
        st0.x[STATE_FIELDS.index("saturated_share")] = share
        one = {k: v[:10].copy() for k, v in sig.items()}
        one["T_gear_hat_Nm"][5] = 1e4
        _, o = monitor_step(cfg, st0, one, {})
        assert o.faults == ({"observer_divergence", "set_unstable"} if blamed else {"observer_divergence"})
    assert monitor_restart(st, 20.0, 40.0)["saturated_share"] == 0.0
    with pytest.raises(ValueError, match="a state saved by another version"):
        monitor_step(cfg, dataclasses.replace(st, x=st.x[:-1]), {k: v[:10] for k, v in sig.items()}, {})


def _oscillating(amplitude, n=4000, f=7.0, drive_follows=False):
    """A steady drive (no excitation in the band) with w1 oscillating at ``f`` by the envelope
    ``amplitude(t)``; with ``drive_follows`` the driver's torque oscillates the same way."""
    sig = _drive(n=n, f=f)
    t = np.arange(n) * TS
    osc = amplitude(t) * np.sin(2 * np.pi * f * t)
    sig["w1_meas_rad_s"] = 20.0 + osc
    sig["T_driver_Nm"] = 40.0 + (20.0 if drive_follows else 0.0) * osc
    sig["T_mot_est_Nm"] = sig["T_ref_Nm"] = sig["T_driver_Nm"].copy()
    sig["T_gear_hat_Nm"] = 0.9 * sig["T_driver_Nm"]
    return sig


@pytest.mark.parametrize("f0", [7.0, 30.0])
def test_a_loop_that_pumps_the_mode_is_seen_growing_an_impulse_or_a_build_up_is_not(f0):
    """oscillation_growth: w1 oscillating at the mode with a growth of 13 dB (energy) a mode
    period from 0.5 s on, the driver steady: seen in the second window of growth above the
    floor. Not seen: the same growth with the driver's torque growing alike (the excitation),
    a bump's decaying response from 0.5 s, a resonant build-up (amplitude linear in time), the
    clean drive."""
    cfg = MonitorConfig(ts=TS, f0_hz=f0, J1_kgm2=0.1, max_gear_torque_Nm=1e9)
    T = 1.0 / f0
    sigma = math.log(10.0 ** (13.0 / 20.0)) / T  # amplitude growth: 13 dB of energy a period
    grow = lambda t: np.where(t >= 0.5, 1e-3 * np.exp(np.minimum(sigma * (t - 0.5), 40.0)), 0.0)  # noqa: E731
    _, obs = _run(cfg, _oscillating(grow, f=f0), period=10)
    seen = [i for i, o in enumerate(obs) if "oscillation_growth" in o.faults]
    assert seen and obs[seen[0]].faults == {"oscillation_growth"}
    # the floor (0.02 rad/s RMS) passed by the raw oscillation at amplitude 0.028, by the smoothed
    # energy later (it trails a fast growth by 1 + 2 sigma tau: 1.5 periods at 30 Hz), then two
    # windows of growth (at 30 Hz a window ends with a 10-tick period: 40 ticks)
    t_floor = 0.5 + math.log(0.02 * math.sqrt(2) / 1e-3) / sigma
    lag = math.log(1.0 + 2.0 * sigma * cfg.energy_tau_s) / (2.0 * sigma)
    win = math.ceil(cfg.growth_window_ticks() / 10) * 10 * TS
    assert t_floor + win <= seen[0] * 10 * TS <= t_floor + lag + 3 * win
    for amp, follows in ((grow, True), (lambda t: np.where(t >= 0.5, 3.0 * np.exp(-0.05 * 2 * np.pi * f0 * (t - 0.5)), 0.0), False),
                         (lambda t: np.where(t >= 0.5, 0.5 * (t - 0.5), 0.0), False), (lambda t: 0.0 * t, False)):
        _, obs = _run(cfg, _oscillating(amp, f=f0, drive_follows=follows), period=10)
        assert not any("oscillation_growth" in o.faults for o in obs)


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


@pytest.mark.parametrize("fault", [None, *FAULT_NAMES])
@pytest.mark.parametrize("optional", [True, False])
def test_periods_in_one_call_are_the_periods_one_by_one(fault, optional):
    """monitor_periods (the quiet chunks of ocm.layers.runner) = monitor_step period by period:
    every output and every state, bit for bit, on clean and faulty signals, with and without
    the optional signals (T_ref, the innovation); the given state is not modified."""
    cfg = MonitorConfig(ts=TS, f0_hz=7.0, J1_kgm2=0.1, w2_stuck_ticks=60, max_twist_rad=0.05)
    sig = _drive(n=3000, seed=3)
    if not optional:
        del sig["T_ref_Nm"], sig["w1_innovation_rad_s"]
    a = 1234
    if fault == "nonfinite_input":
        sig["w1_meas_rad_s"][a] = np.nan
    elif fault == "w2_lost":
        sig["w2_valid"][a:] = 0.0
    elif fault in ("w2_stuck", "w1_stuck"):
        sig["w2_meas_rad_s" if fault == "w2_stuck" else "w1_meas_rad_s"][a:] = 55.0
    elif fault == "T_mot_stuck":
        sig["T_mot_est_Nm"][a:] = -30.0
    elif fault == "observer_divergence":
        sig["T_gear_hat_Nm"][a] = 1.0e4
    cnt = {"n_bad_input": 2.0, "n_bad_state": 0.0, "n_saturated": 5.0}
    p, K = 25, 120
    st0 = _run(cfg, _drive(n=500, seed=4), period=25)[0]  # a state with history
    if fault == "set_unstable":  # a history of a loop at the envelope's limit, the excitation gone, the
        # oscillation kept; the first period saturated throughout (the counters stay in one call)
        for name, v in (("saturated_share", 0.9), ("excitation_slow", 1e9), ("energy_peak", 0.0), ("n_saturated", -20.0)):
            st0.x[STATE_FIELDS.index(name)] = v
    if fault == "oscillation_growth":  # a history of windows of growth
        st0.x[STATE_FIELDS.index("growth_run")] = 3.0
    x0, z0 = st0.x.copy(), st0.z.copy()
    outs, Xs, Zs = monitor_periods(cfg, st0, sig, cnt, p, K)
    assert np.array_equal(st0.x, x0, equal_nan=True) and np.array_equal(st0.z, z0)
    st, seen = st0, set()
    for j in range(K):
        st, obs = monitor_step(cfg, st, {n: v[j * p : (j + 1) * p] for n, v in sig.items()}, cnt)
        assert np.array_equal(Xs[j], st.x, equal_nan=True) and np.array_equal(Zs[j], st.z)
        mine = observation(outs[j])
        assert all(_same(getattr(mine, f.name), getattr(obs, f.name)) for f in dataclasses.fields(obs))
        seen |= obs.faults
    with pytest.raises(ValueError, match="shorter: \\['w1_meas_rad_s'\\]"):
        monitor_periods(cfg, st0, dict(sig, w1_meas_rad_s=sig["w1_meas_rad_s"][: p * K - 1]), cnt, p, K)
    if fault == "T_mot_stuck" and not optional:
        fault = None  # (the frozen estimate is found against T_ref)
    assert (fault in seen) if fault else not (seen - {"nonfinite_input"})  # (the counter moved: n_bad_input)


def test_reset_and_retune_keep_what_they_should():
    cfg = MonitorConfig(ts=TS, f0_hz=7.0)
    st, _ = _run(cfg, _drive())
    r = reset_baseline(st)
    assert math.isnan(r["baseline"]) and r["since_reset"] == 0 and r["w1_run"] == st["w1_run"]
    moved = monitor_retune(MonitorConfig(ts=TS, f0_hz=10.0), st, 20.0, 40.0)
    assert not np.array_equal(moved.sos, st.sos)
    assert moved["n_saturated"] == st["n_saturated"] and math.isnan(moved["baseline"])
