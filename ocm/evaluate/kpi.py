"""KPIs of active damping, computed by one function used by tests, runs and reports.

:func:`damping_kpis` compares two recordings of the same drive, without and with control:

- ``peak_reduction_db``: the largest spectral peak of T_gear in the band around the first
  mode (f0/sqrt(2) .. f0*sqrt(2)), without over with control (Welch PSD, 10 log10 of power);
- ``peak_reduction_at_f0_db``: the same at the frequency of the uncontrolled peak;
- ``out_of_band_excess_db``: the largest rise of the controlled spectrum over the uncontrolled
  one from 1 to 40 Hz outside the band (negative: no rise anywhere), at the line
  ``out_of_band_excess_hz``, where the controlled spectrum lies ``out_of_band_excess_level_db``
  below the uncontrolled peak in the band (the rise is a ratio of two spectra at one line; its
  level says whether it is an oscillation anyone feels: -40 dB is 1 % of the peak's amplitude);
- ``settling_time_s``: after each tip-in/out (a ramp of the demand faster than
  RAMP_RATE_NM_PER_S), until the envelope of T_gear's oscillation around the first mode
  (T_gear less the quasi-static shaft torque of the rigid drive train when the inertias are
  given, low-passed at 2 f0, its envelope through the peaks of its half-waves) stays below
  5 % of its first peak (the worst over the steps);
- ``stationary_torque_change``: |mean T_ctrl| over the second half of steady windows (no
  tip-in/out), relative to |mean T_driver| there;
- ``max_abs_T_ctrl_Nm``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import welch

from sim.analysis import decay_time, mode_lowpass, oscillation, peak_envelope

__all__ = ["spectrum", "band_of", "damping_kpis", "mode_period_ticks", "mode_envelope", "settling_times", "settled_within", "run_settling_times", "stationary_torque_change", "SETTLING_LEVEL",
           "quasi_static_gear_torque", "peak_headroom_db"]


def spectrum(x: np.ndarray, ts: float, resolution_hz: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of x (mean removed), Hann windows of 1/resolution seconds, half overlap."""
    x = np.asarray(x, dtype=float)
    nper = min(x.size, int(round(1.0 / (resolution_hz * ts))))
    f, P = welch(x - x.mean(), fs=1.0 / ts, nperseg=nper, noverlap=nper // 2, detrend="constant")
    return f, P


def band_of(f0_hz: float) -> tuple[float, float]:
    return f0_hz / math.sqrt(2.0), f0_hz * math.sqrt(2.0)


def _band_lines(f: np.ndarray, f0_hz: float) -> np.ndarray:
    """The spectral lines of ``f`` in the band around ``f0_hz``; ValueError when there is none."""
    lo, hi = band_of(f0_hz)
    band = (f >= lo) & (f <= hi)
    if not band.any():
        raise ValueError(f"no spectral line in the band {lo:.2f}..{hi:.2f} Hz; record longer")
    return band


def _db(a, b) -> float:
    return float(10.0 * np.log10(np.maximum(a, 1e-300) / np.maximum(b, 1e-300)))


#: the driver torque changes faster than this in a tip-in/out (slower: uneven pedal, steady)
RAMP_RATE_NM_PER_S = 200.0


def _moving(Td: np.ndarray, ts: float) -> np.ndarray:
    return np.abs(np.diff(Td)) > RAMP_RATE_NM_PER_S * ts


def _steps(Td: np.ndarray, ts: float, min_step_Nm: float) -> np.ndarray:
    """Ticks where the driver torque starts a ramp of at least min_step_Nm (tip-in/out)."""
    moving = _moving(Td, ts)
    starts = np.flatnonzero(moving & ~np.r_[False, moving[:-1]])
    out = []
    for s in starts:
        e = s
        while e < moving.size and moving[e]:
            e += 1
        if abs(Td[min(e, Td.size - 1)] - Td[s]) >= min_step_Nm:
            out.append(s)
    return np.asarray(out, dtype=int)


def quasi_static_gear_torque(T_mot: np.ndarray, T_load: np.ndarray, J1_kgm2: float, J2_kgm2: float) -> np.ndarray:
    """The shaft torque of the rigid drive train, (J2 T_mot + J1 T_load) / (J1 + J2): what
    T_gear would be without the elastic mode. T_gear minus it is the mode's oscillation, with
    no smearing of a tip-in (which a moving mean has)."""
    return (J2_kgm2 * np.asarray(T_mot, dtype=float) + J1_kgm2 * np.asarray(T_load, dtype=float)) / (J1_kgm2 + J2_kgm2)


#: the settling times' threshold: the envelope below this share of its first peak
SETTLING_LEVEL = 0.05


def mode_period_ticks(f0_hz: float, ts: float) -> int:
    """The first mode's period in ticks (at least 1)."""
    return max(1, int(round(1.0 / (f0_hz * ts))))


def mode_envelope(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """The envelope the settling time reads: ``x`` (the mode's oscillation) low-passed at 2 f0
    (:func:`sim.analysis.mode_lowpass`) and drawn through the peaks of its half-waves
    (:func:`sim.analysis.peak_envelope`)."""
    return peak_envelope(mode_lowpass(x, ts, f0_hz), ts, f0_hz)


def settling_times(T_gear: np.ndarray, T_driver: np.ndarray, ts: float, f0_hz: float, level: float = SETTLING_LEVEL,
                   min_step_Nm: float = 5.0, reference: np.ndarray | None = None) -> np.ndarray:
    """For each driver step: time from its start until the envelope of the first mode's
    oscillation in T_gear stays below ``level`` times its first peak, up to one period before
    the next step or two periods before the record's end (where the filter has edge
    transients).

    The oscillation is low-passed at 2 f0 (:func:`sim.analysis.mode_lowpass`, 4th order, zero
    phase: sensor noise, T_ctrl's ripple and loop modes above the mode are not its
    oscillation) and its envelope is :func:`sim.analysis.peak_envelope`, through the peaks of
    the half-waves. Neither has a memory worth the name: an abrupt decay of known damping
    ratio, zeta 0.05 to 0.7, is measured within 4 % from 2 to 7 Hz and within 9 % at 40 Hz (25
    ticks a period; tests/ocm/test_kpi.py). (A band-pass f0/2 .. 2 f0 with the magnitude of
    the analytic signal, the measure before, rang at its low edge and read a decay at
    zeta = 0.5 as 1.6 times its length.)

    With ``reference`` (the quasi-static shaft torque, :func:`quasi_static_gear_torque`) the
    oscillation is T_gear - reference, and the first peak is the largest envelope value up to
    two periods after the ramp. Without it, the oscillation is :func:`sim.analysis.oscillation`'s
    (T_gear less its one-period moving mean, which smears the step over a period), and the
    first peak is taken from one period after the ramp on."""
    period = mode_period_ticks(f0_hz, ts)
    T_gear = np.asarray(T_gear, dtype=float)
    if reference is None:
        x = oscillation(T_gear, ts, f0_hz)
        skip = period + 1
    else:
        x = T_gear - np.asarray(reference, dtype=float)
        skip = 0
    env = mode_envelope(x, ts, f0_hz)
    Td = np.asarray(T_driver, dtype=float)
    steps = _steps(Td, ts, min_step_Nm)
    moving = _moving(Td, ts)
    out = []
    for j, s in enumerate(steps):
        end = steps[j + 1] - period if j + 1 < steps.size else env.size - 2 * period
        seg = env[s:end]
        ramp = 0
        while s + ramp < moving.size and moving[s + ramp]:
            ramp += 1
        a = ramp + skip
        if seg.size < a + 3 * period:
            continue
        # with the reference the first peak is within two periods of the ramp; without, from
        # one period after the ramp on (the moving mean's smear of the step before it)
        first = slice(0, a + 2 * period) if reference is not None else slice(a, a + 3 * period)
        out.append(decay_time(seg, ts, first, level))
    return np.asarray(out)


def settled_within(t_s: float, n_ticks: int, step_tick: int, ts: float, f0_hz: float) -> bool | None:
    """Whether a settling time ``t_s`` that :func:`settling_times` read after the last step (at
    ``step_tick`` of a record of ``n_ticks``) is a settling: it reads up to two periods before
    the record's end, and a time within a period of that says the oscillation never stayed
    below its level. None for a time that is not finite (no step read)."""
    if not math.isfinite(t_s):
        return None
    period = mode_period_ticks(f0_hz, ts)
    return bool(t_s < (n_ticks - step_tick - 3 * period) * ts)


def stationary_torque_change(T_ctrl: np.ndarray, T_driver: np.ndarray, ts: float, min_window_s: float = 1.0) -> float:
    """|mean T_ctrl| over the second half of every steady window (no tip-in/out for at least
    ``min_window_s``, |demand| > 1 Nm), relative to |mean demand| there; NaN without such a window."""
    Td = np.asarray(T_driver, dtype=float)
    const = np.r_[False, ~_moving(Td, ts)]
    edges = np.diff(np.r_[0, const.view(np.int8), 0])  # the steady runs [i, j) of ticks
    num = den = 0.0
    for i, j in zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()):
        if (j - i) * ts >= min_window_s and abs(Td[i]) > 1.0:
            h = i + (j - i) // 2
            num += abs(np.mean(T_ctrl[h:j])) * (j - h)
            den += abs(np.mean(Td[h:j])) * (j - h)
    return num / den if den > 0 else math.nan


def peak_headroom_db(off: dict, on: dict, ts: float, f0_hz: float, inertias_kgm2: tuple[float, float]) -> float:
    """About the most any damping could take off the uncontrolled peak in the band: the largest
    spectral line of T_gear without control over that of the controlled run's quasi-static shaft
    torque (:func:`quasi_static_gear_torque`, what T_gear is without the elastic mode), in the
    band around ``f0_hz``, in dB. The driver's own demand at the mode's frequencies (a slow mode
    inside the band of an uneven pedal) is in the shaft torque with any control; a peak reduction
    close to this is all there is to take (with another T_ctrl the quasi-static torque moves a little:
    an estimate from the run, not a bound)."""
    f, P_off = spectrum(off["T_gear_Nm"], ts)
    _, P_qs = spectrum(quasi_static_gear_torque(on["T_mot_Nm"], on["T_load_Nm"], *inertias_kgm2), ts)
    band = _band_lines(f, f0_hz)
    return _db(P_off[band].max(), P_qs[band].max())


def run_settling_times(run: dict, ts: float, f0_hz: float, inertias_kgm2: tuple[float, float] | None = None,
                       memo: dict | None = None) -> np.ndarray:
    """:func:`settling_times` of a recorded run (``T_gear_Nm``, ``T_driver_Nm``; with the
    inertias the quasi-static reference from ``T_mot_Nm`` and ``T_load_Nm``), kept in ``memo``."""
    if memo is not None and "settling" in memo:
        return memo["settling"]
    ref = None if inertias_kgm2 is None else quasi_static_gear_torque(run["T_mot_Nm"], run["T_load_Nm"], *inertias_kgm2)
    st = settling_times(run["T_gear_Nm"], run["T_driver_Nm"], ts, f0_hz, reference=ref)
    if memo is not None:
        memo["settling"] = st
    return st


def damping_kpis(off: dict, on: dict, ts: float, f0_hz: float,
                 inertias_kgm2: tuple[float, float] | None = None, reference_memo: dict | None = None) -> dict:
    """KPIs of a run with control (``on``) against the same drive without (``off``).

    ``off``/``on`` map signal names (``T_gear_Nm``, ``T_driver_Nm``, ``T_ctrl_Nm``; with
    ``inertias_kgm2`` = (J1, J2) also ``T_mot_Nm`` and ``T_load_Nm``, for the quasi-static
    reference of the settling time) to 1-D arrays. ``reference_memo``: a dict kept by the
    caller to compute the ``off`` side once when several runs are compared with the same
    reference (same ``off``, ``ts``, ``f0_hz`` and inertias).
    """
    memo = reference_memo if reference_memo is not None else {}
    if "spectrum" not in memo:
        memo["spectrum"] = spectrum(off["T_gear_Nm"], ts)
    f, P_off = memo["spectrum"]
    _, P_on = spectrum(on["T_gear_Nm"], ts)
    band = _band_lines(f, f0_hz)
    i_peak = np.flatnonzero(band)[np.argmax(P_off[band])]
    outside = (f >= 1.0) & (f <= 40.0) & ~band
    rise = 10.0 * np.log10(np.maximum(P_on[outside], 1e-300) / np.maximum(P_off[outside], 1e-300))
    j = int(np.argmax(rise)) if rise.size else None  # the largest rise, of the lines outside
    k_rise = int(np.flatnonzero(outside)[j]) if j is not None else None  # its line
    peak_off = P_off[i_peak]
    st_off = run_settling_times(off, ts, f0_hz, inertias_kgm2, memo)
    st_on = run_settling_times(on, ts, f0_hz, inertias_kgm2)
    return {
        "f0_hz": f0_hz,
        "uncontrolled_peak_hz": float(f[i_peak]),
        "peak_reduction_db": _db(peak_off, P_on[band].max()),
        "peak_reduction_at_f0_db": _db(P_off[i_peak], P_on[i_peak]),
        "out_of_band_excess_db": float(rise[j]) if j is not None else -math.inf,
        "out_of_band_excess_hz": float(f[k_rise]) if j is not None else math.nan,
        "out_of_band_excess_level_db": _db(P_on[k_rise], peak_off) if j is not None else math.nan,
        "settling_time_s": float(st_on.max()) if st_on.size else math.nan,
        "settling_time_uncontrolled_s": float(st_off.max()) if st_off.size else math.nan,
        "stationary_torque_change": stationary_torque_change(on["T_ctrl_Nm"], on["T_driver_Nm"], ts),
        "max_abs_T_ctrl_Nm": float(np.max(np.abs(on["T_ctrl_Nm"]))),
    }
