"""Measures of drive-train oscillation computed from recorded signals (no simulation here)."""

from __future__ import annotations

import functools

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import butter, find_peaks, sosfiltfilt

__all__ = ["miner_sum", "oscillation", "oscillation_rms", "mode_filter_sos", "mode_lowpass", "peak_envelope", "decay_time",
           "dominant_frequency_hz"]


def oscillation(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """``x`` minus its moving mean over one period of ``f0_hz`` (the oscillating part)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    if not (f0_hz > 0.0 and ts > 0.0):
        raise ValueError(f"need f0_hz > 0 and ts > 0, got f0_hz={f0_hz}, ts={ts}")
    width = max(1, int(round(1.0 / (f0_hz * ts))))
    return x - uniform_filter1d(x, size=width, mode="nearest")


#: the low-pass before the envelope is read: its edge in multiples of the mode's frequency
#: and its order (Butterworth)
MODE_LOWPASS_FACTOR = 2.0
MODE_LOWPASS_ORDER = 4


def mode_filter_sos(ts: float, f0_hz: float) -> np.ndarray:
    """The filter that takes what is above the mode out before its envelope is read: a
    4th-order Butterworth low-pass at 2 f0 (second-order sections), applied forward and
    backward by :func:`mode_lowpass` (zero phase, |H|^2: flat to 0.4 % at f0, 1/88 at 3.5 f0).

    A low-pass only: its edge above the mode has little memory there, where a band-pass's low
    edge (f0/2) rang for a period and more after a fast transient. What it must take out is
    mostly T_mot's: the quasi-static reference follows the motor torque at every frequency,
    the shaft does not, so T_ctrl's ripple from the w2 quantisation (a sawtooth at the rate
    the wheel speed steps, 53 Hz and its harmonics on a 15 Hz plant) is in T_gear - reference.
    A 2nd-order edge at 3 f0 left enough of it there to exceed 5 % of a tip-in's first peak;
    this one takes it out. The edge stays below 0.9 times the Nyquist
    frequency (it is lower than 2 f0 for a mode above 0.225 times the sampling rate).

    Designed once per (ts, f0_hz) (a life's epoch reads four runs of one plant); a copy."""
    return _mode_filter_sos(float(ts), float(f0_hz)).copy()


@functools.lru_cache(maxsize=64)
def _mode_filter_sos(ts: float, f0_hz: float) -> np.ndarray:
    nyquist = 0.5 / ts if ts > 0.0 else 0.0
    if not (f0_hz > 0.0 and ts > 0.0 and f0_hz < 0.8 * nyquist):
        raise ValueError(f"need 0 < f0_hz < 0.8 times the Nyquist frequency, got f0_hz={f0_hz}, ts={ts}")
    edge = min(MODE_LOWPASS_FACTOR * f0_hz, 0.9 * nyquist)
    sos = butter(MODE_LOWPASS_ORDER, edge, btype="low", fs=1.0 / ts, output="sos")
    sos.flags.writeable = False
    return sos


def mode_lowpass(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """x filtered by :func:`mode_filter_sos` forward and backward (zero phase)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    return sosfiltfilt(mode_filter_sos(ts, f0_hz), x)


def peak_envelope(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """The upper envelope of |x| for an oscillation near ``f0_hz``: interpolated through the
    local maxima of |x| (at least 0.4 of a period apart, so noise between two half-waves is
    not a peak) linearly in the logarithm, which is exact for an exponential decay, and never
    below |x| itself (before the first and after the last maximum it is |x|). It has no memory:
    the envelope of a decay that starts abruptly starts with it."""
    a = np.abs(np.asarray(x, dtype=np.float64))
    if a.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {a.shape}")
    if not (f0_hz > 0.0 and ts > 0.0):
        raise ValueError(f"need f0_hz > 0 and ts > 0, got f0_hz={f0_hz}, ts={ts}")
    pk, _ = find_peaks(a, distance=max(1, int(0.4 / (f0_hz * ts))))
    env = a.copy()
    if pk.size >= 2:
        i = np.arange(pk[0], pk[-1] + 1)
        logv = np.log(np.maximum(a[pk], np.finfo(float).tiny))
        env[i] = np.maximum(a[i], np.exp(np.interp(i, pk, logv)))
    return env


def decay_time(env: np.ndarray, ts: float, first: slice, level: float = 0.05) -> float:
    """Time from the start of ``env`` (an envelope over a window) until it stays below
    ``level`` times its first peak, the largest value of ``env[first]`` (the window's length
    if it never does; 0 for an envelope without a peak)."""
    env = np.asarray(env, dtype=np.float64)
    head = env[first]
    peak = head.max() if head.size else 0.0
    if not peak > 0.0:
        return 0.0
    above = np.flatnonzero(env > level * peak)
    return (above[-1] + 1) * ts if above.size else 0.0


def oscillation_rms(x: np.ndarray, ts: float, f0_hz: float, t0_s: float = 0.0, t1_s: float | None = None) -> float:
    """RMS of :func:`oscillation` of x over the window [t0_s, t1_s) of the record."""
    osc = oscillation(x, ts, f0_hz)
    i0 = int(round(t0_s / ts))
    i1 = osc.size if t1_s is None else int(round(t1_s / ts))
    seg = osc[i0:i1]
    if seg.size == 0:
        raise ValueError(f"empty window [{t0_s}, {t1_s}) s of a record of {osc.size * ts} s")
    return float(np.sqrt(np.mean(seg * seg)))


def dominant_frequency_hz(x: np.ndarray, ts: float, f_lo: float = 0.0, f_hi: float | None = None) -> float:
    """Frequency of the largest peak of the amplitude spectrum of x (mean removed, Hann window),
    refined by parabolic interpolation of the log-magnitude around the peak bin."""
    x = np.asarray(x, dtype=np.float64)
    x = (x - x.mean()) * np.hanning(x.size)
    spec = np.abs(np.fft.rfft(x))
    f = np.fft.rfftfreq(x.size, ts)
    sel = (f >= f_lo) & (f <= (f_hi if f_hi is not None else f[-1]))
    idx = np.flatnonzero(sel)
    j = idx[np.argmax(spec[idx])]
    if 0 < j < spec.size - 1:
        a, b, c = np.log(spec[j - 1 : j + 2] + 1e-300)
        delta = 0.5 * (a - c) / (a - 2.0 * b + c)
        return float(f[j] + delta * (f[1] - f[0]))
    return float(f[j])


def miner_sum(x: np.ndarray, exponent: float) -> float:
    """Miner's sum over the rainflow cycles of ``x`` (the ``rainflow`` package) with an S-N
    curve N ~ range^-exponent, up to the curve's constant: sum of count * range^exponent."""
    import rainflow

    return float(sum(count * rng**exponent for rng, count in rainflow.count_cycles(np.asarray(x, dtype=np.float64))))
