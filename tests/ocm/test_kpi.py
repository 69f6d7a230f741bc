"""The KPI function on signals whose answers are known."""

import math

import numpy as np
import pytest

from ocm.evaluate.kpi import (damping_kpis, peak_headroom_db, quasi_static_gear_torque, settled_within, settling_times,
                              stationary_torque_change)

TS = 0.001


def test_peak_reduction_of_a_scaled_oscillation_is_its_scale_in_db():
    t = np.arange(40000) * TS
    rng = np.random.default_rng(0)
    base = 0.1 * rng.normal(size=t.size)
    off = {"T_gear_Nm": 50 * np.sin(2 * np.pi * 7.0 * t) + base, "T_driver_Nm": np.zeros_like(t), "T_ctrl_Nm": 0 * t}
    on = {"T_gear_Nm": 5 * np.sin(2 * np.pi * 7.0 * t) + base, "T_driver_Nm": np.zeros_like(t), "T_ctrl_Nm": 0 * t}
    k = damping_kpis(off, on, TS, 7.0)
    assert k["peak_reduction_db"] == pytest.approx(20.0, abs=0.2)
    assert k["peak_reduction_at_f0_db"] == pytest.approx(20.0, abs=0.2)
    assert k["uncontrolled_peak_hz"] == pytest.approx(7.0, abs=0.25)
    assert k["out_of_band_excess_db"] < 1.0
    # a new resonance outside the band is reported as an excess
    on2 = dict(on, T_gear_Nm=on["T_gear_Nm"] + 3 * np.sin(2 * np.pi * 27.0 * t))
    k2 = damping_kpis(off, on2, TS, 7.0)
    assert k2["out_of_band_excess_db"] > 20.0 and k2["out_of_band_excess_hz"] == pytest.approx(27.0, abs=0.25)
    # its level against the uncontrolled peak in the band: (3 / 50)^2 in power, -24.4 dB
    assert k2["out_of_band_excess_level_db"] == pytest.approx(20 * math.log10(3 / 50), abs=0.3)


def test_peak_headroom_is_the_resonance_over_the_forced_shaft_torque():
    """A slow mode inside the band of the driver's own demand: the shaft torque without the mode
    (the quasi-static one) is a floor no damping removes. Its headroom is the uncontrolled peak
    over that floor (here 50 Nm at 2 Hz over a 2 Nm demand there: 28 dB), and a control that
    took the whole mode out (T_gear = its quasi-static value) reduces the peak by exactly it."""
    t = np.arange(60000) * TS
    J1, J2 = 0.1, 0.9
    demand = 2.0 * np.sin(2 * np.pi * 2.0 * t)  # the driver's uneven pedal at the mode's frequency
    qs = quasi_static_gear_torque(demand, np.zeros_like(t), J1, J2)
    off = {"T_gear_Nm": qs + 50.0 * np.sin(2 * np.pi * 2.0 * t + 1.0), "T_driver_Nm": demand, "T_ctrl_Nm": 0 * t,
           "T_mot_Nm": demand, "T_load_Nm": 0 * t}
    on = dict(off, T_gear_Nm=qs.copy())
    h = peak_headroom_db(off, on, TS, 2.0, (J1, J2))
    peak_qs = 2.0 * J2 / (J1 + J2)
    assert h == pytest.approx(20 * math.log10(np.abs(50.0 * np.exp(1j) + peak_qs) / peak_qs), abs=0.3)
    assert damping_kpis(off, on, TS, 2.0)["peak_reduction_db"] == pytest.approx(h, abs=1e-9)
    # a control that leaves some of the mode reduces the peak by less than the headroom
    on2 = dict(on, T_gear_Nm=qs + 5.0 * np.sin(2 * np.pi * 2.0 * t))
    assert damping_kpis(off, on2, TS, 2.0)["peak_reduction_db"] < h - 3.0


def test_settling_time_of_a_decaying_oscillation_after_a_tip_in():
    n = 6000
    t = np.arange(n) * TS
    Td = np.where(t >= 1.0, 100.0, 0.0)
    zeta, f0 = 0.1, 7.0
    wn = 2 * np.pi * f0
    tau = np.clip(t - 1.0, 0.0, None)
    osc = np.where(t >= 1.0, 30 * np.exp(-zeta * wn * tau) * np.sin(wn * math.sqrt(1 - zeta**2) * tau), 0.0)
    st = settling_times(100.0 * (t >= 1.0) + osc, Td, TS, f0)
    # the first peak is taken one period in; from there the envelope e^{-zeta wn t} reaches 5 %
    expected = 1.0 / f0 + math.log(1 / 0.05) / (zeta * wn)
    assert st.size == 1 and st[0] == pytest.approx(expected, rel=0.05)
    # broadband noise far from the mode (sensor noise, a fast loop mode) is not the mode's
    # oscillation and does not hold the settling time up
    noisy = 100.0 * (t >= 1.0) + osc + 0.5 * np.sin(2 * np.pi * 60.0 * t)
    assert settling_times(noisy, Td, TS, f0)[0] == pytest.approx(expected, rel=0.05)
    # but a slower decay does
    slow = 100.0 * (t >= 1.0) + np.where(t >= 1.0, 30 * np.exp(-0.05 * wn * tau) * np.sin(wn * tau), 0.0)
    assert settling_times(slow, Td, TS, f0)[0] == pytest.approx(1.0 / f0 + 2 * math.log(20) / (zeta * wn), rel=0.05)
    # with the quasi-static reference the step leaves nothing behind: the envelope is measured
    # from its first peak, right after the step (a quarter period in)
    ref = 100.0 * (t >= 1.0)
    st = settling_times(noisy, Td, TS, f0, reference=ref)
    t1 = _first_peak_s(f0, zeta)
    assert st[0] == pytest.approx(t1 + math.log(1 / 0.05) / (zeta * wn), rel=0.03)
    slow = ref + np.where(t >= 1.0, 30 * np.exp(-0.05 * wn * tau) * np.sin(wn * tau), 0.0)
    assert settling_times(slow, Td, TS, f0, reference=ref)[0] / st[0] == pytest.approx(2.0, rel=0.05)


@pytest.mark.parametrize("f0", [3.0, 7.0, 20.0])
def test_settled_within_tells_a_decay_from_a_ring_the_record_cannot_see_end(f0):
    """A decay that settles inside the record: settled; a forced ring that never decays reads
    the longest settling the record allows: not settled; no step read: None."""
    n, step = 4000, 1000
    t = np.arange(n) * TS
    tau = np.clip(t - step * TS, 0.0, None)
    wn = 2 * np.pi * f0
    ref = np.where(t >= step * TS, 100.0, 0.0)
    decay = ref + np.where(t >= step * TS, 30 * np.exp(-0.3 * wn * tau) * np.sin(wn * tau), 0.0)
    ring = ref + np.where(t >= step * TS, 30 * np.sin(wn * tau), 0.0)
    s_decay = settling_times(decay, ref, TS, f0, reference=ref)[0]
    s_ring = settling_times(ring, ref, TS, f0, reference=ref)[0]
    assert settled_within(s_decay, n, step, TS, f0) is True
    assert settled_within(s_ring, n, step, TS, f0) is False
    assert settled_within(math.nan, n, step, TS, f0) is None


def _first_peak_s(f0, zeta):
    """Time of the first peak of |e^{-zeta wn t} sin(wd t)|: tan(wd t) = wd / (zeta wn)."""
    wd = 2 * np.pi * f0 * math.sqrt(1 - zeta**2)
    return math.atan2(wd, zeta * 2 * np.pi * f0) / wd


def _decay(f0, zeta, n_lead=1000, amplitude=30.0):
    """An oscillation of damping ratio zeta that starts abruptly at tick n_lead on top of a step
    of 100 Nm (the reference), long enough to settle and leave six periods; with its settling
    time: the first peak of |x| at t1, then e^{-zeta wn t} from there down to 5 %."""
    wn = 2 * np.pi * f0
    n = n_lead + int(6 / (zeta * wn) / TS) + int(6 / (f0 * TS)) + 500
    t = np.arange(n) * TS
    tau = np.clip(t - n_lead * TS, 0.0, None)
    ref = np.where(t >= n_lead * TS, 100.0, 0.0)
    wd = wn * math.sqrt(1 - zeta**2)
    x = np.where(t >= n_lead * TS, amplitude * np.exp(-zeta * wn * tau) * np.sin(wd * tau), 0.0)
    return t, ref, x, _first_peak_s(f0, zeta) + math.log(20) / (zeta * wn)


@pytest.mark.parametrize("f0", [2.0, 7.0, 40.0])
@pytest.mark.parametrize("zeta", [0.05, 0.2, 0.5, 0.7])
def test_settling_time_of_known_decays_from_2_to_40_hz(f0, zeta):
    """The measure has no memory of its own: a decay that starts abruptly is measured as its
    envelope's settling time, from lightly to strongly damped, clean and with noise above the
    mode (a tone at 5 f0 and uniform noise, 1 % of the amplitude each). The band-pass with
    the analytic signal measured before read zeta = 0.5 at 7 Hz as 1.6 times its length. At
    40 Hz a period is 25 ticks and the first peak 6 ticks in, so it is read within 9 %."""
    t, ref, x, expected = _decay(f0, zeta)
    rel = 0.04 if f0 <= 7.0 else 0.09
    assert settling_times(ref + x, ref, TS, f0, reference=ref)[0] == pytest.approx(expected, rel=rel)
    rng = np.random.default_rng(0)
    noise = 0.3 * np.sin(2 * np.pi * 5 * f0 * t + 0.3) + 0.3 * rng.uniform(-1, 1, t.size)
    noisy = settling_times(ref + x + noise, ref, TS, f0, reference=ref)[0]
    # at zeta = 0.7 the second half-wave is 4.6 % of the first, and the noise can lift it over
    # 5 %: then the settling ends one half-wave later, within a quarter period
    assert noisy == pytest.approx(expected, rel=0.12) if zeta < 0.7 else abs(noisy - expected) < 0.25 / f0


def test_peak_envelope_of_an_exponential_decay_is_the_exponential():
    from sim.analysis import peak_envelope

    f0, zeta = 7.0, 0.1
    t, _, x, _ = _decay(f0, zeta, n_lead=0, amplitude=1.0)
    env = peak_envelope(x, TS, f0)
    wn = 2 * np.pi * f0
    # the peaks of |e^{-s t} sin(wd t)| lie on c e^{-s t}, c = sqrt(1 - zeta^2): so does the
    # envelope between them, above |x| everywhere, from the first peak to the last
    c = math.sqrt(1 - zeta**2)
    inner = slice(40, int(1.0 / TS))
    assert np.allclose(env[inner], c * np.exp(-zeta * wn * t[inner]), rtol=1e-2)  # the peaks sampled to a tick
    assert np.all(env >= np.abs(x))
    with pytest.raises(ValueError, match="1-D"):
        peak_envelope(np.zeros((3, 3)), TS, f0)
    with pytest.raises(ValueError, match="f0_hz > 0"):
        peak_envelope(x, TS, 0.0)
    # a mode the sampling cannot carry is named, not filtered into nonsense
    with pytest.raises(ValueError, match="Nyquist"):
        settling_times(x, np.zeros_like(x), TS, 450.0)


def test_quasi_static_gear_torque_of_a_rigid_train():
    # rigid: J1 a = T_mot - T_g, J2 a = T_g - T_load  =>  T_g = (J2 T_mot + J1 T_load) / (J1 + J2)
    J1, J2, Tm, Tl = 0.1, 0.4, 50.0, 10.0
    a = (Tm - Tl) / (J1 + J2)
    assert quasi_static_gear_torque(np.array([Tm]), np.array([Tl]), J1, J2)[0] == pytest.approx(Tm - J1 * a)


def test_stationary_torque_change():
    n = 5000
    Td = np.r_[np.zeros(1000), np.full(4000, 80.0)]
    assert stationary_torque_change(np.full(n, 0.8), Td, TS) == pytest.approx(0.01)
    assert stationary_torque_change(np.zeros(n), Td, TS) == 0.0
    assert math.isnan(stationary_torque_change(np.zeros(500), np.zeros(500), TS))


def _stationary_per_tick(T_ctrl, Td, ts, min_window_s=1.0):
    """The definition tick by tick: the steady runs (no ramp faster than 200 Nm/s into a tick)."""
    moving = np.abs(np.diff(Td)) > 200.0 * ts
    const = [False] + [not m for m in moving]
    num = den = 0.0
    i = 0
    while i < len(const):
        if not const[i]:
            i += 1
            continue
        j = i
        while j < len(const) and const[j]:
            j += 1
        if (j - i) * ts >= min_window_s and abs(Td[i]) > 1.0:
            h = i + (j - i) // 2
            num += abs(np.mean(T_ctrl[h:j])) * (j - h)
            den += abs(np.mean(Td[h:j])) * (j - h)
        i = j
    return num / den if den > 0 else math.nan


@pytest.mark.parametrize("seed", range(4))
def test_stationary_torque_change_is_its_definition_tick_by_tick(seed):
    """Runs of steady ticks found at once are the runs found tick by tick (same bits): tip-ins
    and -outs at random, a steady run to the record's end or not, windows shorter than 1 s."""
    rng = np.random.default_rng(seed)
    n = 20000
    Td = np.zeros(n)
    level, k = 0.0, 0
    while k < n:
        hold = int(rng.integers(300, 3000))
        Td[k : k + hold] = level
        k += hold
        ramp = int(rng.integers(1, 60))
        new = float(rng.choice([0.0, 0.5, 30.0, 80.0, -40.0]))
        Td[k : k + ramp] = np.linspace(level, new, ramp + 2)[1:-1][: max(0, min(ramp, n - k))]
        k += ramp
        level = new
    if seed % 2:
        Td[-50:] = np.linspace(Td[-51], Td[-51] + 50.0, 50)  # ends ramping
    Tc = rng.normal(0.0, 2.0, n) + 0.01 * Td
    assert stationary_torque_change(Tc, Td, TS) == _stationary_per_tick(Tc, Td, TS)


@pytest.mark.parametrize("n", [4000, 4003, 6000])
def test_settling_does_not_see_the_envelope_edge_at_the_record_end(n):
    """High-frequency content out of the band (the T_ctrl noise of a quantised w2) leaves the
    envelope alone inside the record, but its edge transient at the end rose above 5 % of a
    well-damped tip-in's first peak, and the settling time became the record's length."""
    f0, zeta = 7.0, 0.2
    wn = 2 * np.pi * f0
    t = np.arange(n) * TS
    tau = np.clip(t - 0.5, 0.0, None)
    ref = 60.0 * (t >= 0.5)
    x = ref + np.where(t >= 0.5, 10 * np.exp(-zeta * wn * tau) * np.sin(wn * tau), 0.0)
    clean = settling_times(x, np.where(t >= 0.5, 60.0, 0.0), TS, f0, reference=ref)
    tone = settling_times(x + np.sin(2 * np.pi * 101.0 * t + 0.3), np.where(t >= 0.5, 60.0, 0.0), TS, f0, reference=ref)
    t1 = _first_peak_s(f0, zeta)
    assert clean[0] == pytest.approx(t1 + math.log(20) / (zeta * wn), rel=0.03)
    assert tone[0] == pytest.approx(clean[0], abs=0.002)  # without the end margin: n ms
