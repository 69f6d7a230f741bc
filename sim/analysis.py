"""Measures of drive-train oscillation computed from recorded signals (no simulation here)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import butter, hilbert, sosfiltfilt

__all__ = ["miner_sum", "oscillation", "oscillation_rms", "mode_envelope", "band_envelope", "dominant_frequency_hz"]


def oscillation(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """``x`` minus its moving mean over one period of ``f0_hz`` (the oscillating part)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    if not (f0_hz > 0.0 and ts > 0.0):
        raise ValueError(f"need f0_hz > 0 and ts > 0, got f0_hz={f0_hz}, ts={ts}")
    width = max(1, int(round(1.0 / (f0_hz * ts))))
    return x - uniform_filter1d(x, size=width, mode="nearest")


def mode_envelope(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """Envelope of the oscillation of the mode at ``f0_hz`` in x: :func:`oscillation` (x less
    its moving mean over one period, which takes out steps and ramps) band-passed from f0/2 to
    2 f0 (2nd-order Butterworth, zero phase), and the magnitude of its analytic signal. It
    leaves out sensor noise and loop modes far from the first mode. (Both steps check their
    inputs.)"""
    return band_envelope(oscillation(x, ts, f0_hz), ts, f0_hz)


def band_envelope(x: np.ndarray, ts: float, f0_hz: float) -> np.ndarray:
    """|analytic signal| of x band-passed from f0/2 to 2 f0 (2nd-order Butterworth, zero phase)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {x.shape}")
    if not (f0_hz > 0.0 and ts > 0.0 and 2.0 * f0_hz < 0.5 / ts):
        raise ValueError(f"need 0 < 2 f0_hz < the Nyquist frequency, got f0_hz={f0_hz}, ts={ts}")
    sos = butter(2, [0.5 * f0_hz, 2.0 * f0_hz], btype="band", fs=1.0 / ts, output="sos")
    return np.abs(hilbert(sosfiltfilt(sos, x - x.mean())))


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
