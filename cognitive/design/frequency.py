"""The design's frequency-domain building blocks: its grid, RMS by Parseval, the T_ctrl noise
of the closed loop, the shaft-torque responses, the tip-in on an FFT grid and the linear
loop's settling probe, the closed-loop poles in the band, the loop margins."""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import butter, sosfreqz

from cognitive import linear as lin
from cognitive.design.records import NominalPlant
from sim.analysis import decay_time, mode_filter_sos, peak_envelope

__all__ = ["DESIGN_GRID", "grid_rms", "noise_to_ctrl", "band_poles", "loop_margins", "gear_torque_row",
           "plant_torque_response", "grid_response", "tip_in_grid", "SettlingProbe", "reference_weight",
           "control_noise_rms", "NoiseFigure", "ShaftNoise"]  # fmt: skip


#: points of the design's frequency grid from 0 to the Nyquist frequency (the noise RMS,
#: the margins and the out-of-band sensitivity of the search)
DESIGN_GRID = 600


def grid_rms(X: np.ndarray) -> float:
    """RMS of a signal from its response to white noise of unit std on a uniform frequency
    grid up to the Nyquist frequency (Parseval)."""
    return math.sqrt(float(np.mean(np.abs(X) ** 2)))


def noise_to_ctrl(Gc: np.ndarray, H: np.ndarray, Nv: np.ndarray) -> np.ndarray:
    """T_ctrl per unit of w2 noise in the closed loop: G_c Nv / (1 - G_c H)."""
    return Gc * Nv / (1.0 - Gc * H)


def control_noise_rms(ol: lin.OpenLoop, c, w2_noise_rad_s: float) -> float:
    """RMS of T_ctrl in Nm caused by white noise of std ``w2_noise_rad_s`` on the CAN wheel
    speed, in the loop closed by ``c``, over the design's frequency grid (what
    ``DesignTargets.max_effort`` bounds, in other units)."""
    return NoiseFigure(ol, w2_noise_rad_s)(c)


class NoiseFigure:
    """:func:`control_noise_rms` of one open loop for many controllers: its responses on the
    design's grid computed once."""

    def __init__(self, ol: lin.OpenLoop, w2_noise_rad_s: float):
        self.w = np.linspace(1e-3, math.pi / ol.ts, DESIGN_GRID)
        self.H, self.Nv = lin.frequency_responses(ol, self.w)
        self.q = np.exp(-1j * self.w * ol.ts)
        self.sigma = w2_noise_rad_s

    def __call__(self, c) -> float:
        return grid_rms(noise_to_ctrl(lin.gc_at(c, self.q), self.H, self.Nv)) * self.sigma


class ShaftNoise:
    """How much of the noise on the CAN wheel speed the closed loop puts into the shaft torque:
    the peak over frequency of |T_gear / v| = |P_gear G_c Nv / (1 - G_c H)| (P_gear: T_ref ->
    T_gear of the plant ``p``; v: noise on the w2 the observer reads), in units of C / w0 (Nm
    per rad/s: the torque of the shaft twisted by the speed error over a radian of the mode).

    The wheel speed's quantisation is not white where it matters: while the car accelerates the
    quantised value steps at a steady rate, a sawtooth that frames of 10 - 20 ms alias to any
    frequency below half their rate, the first mode's included; a loop that passes w2 noise at
    the mode into the shaft then holds a forced oscillation of the mode (the RMS of T_ctrl,
    :class:`NoiseFigure`, does not see it). The responses on the design's grid are computed once."""

    def __init__(self, ol: lin.OpenLoop, p: NominalPlant, noise: NoiseFigure | None = None):
        """``noise``: a :class:`NoiseFigure` of the same open loop, whose responses it shares."""
        if noise is None:
            noise = NoiseFigure(ol, 1.0)
        self.H, self.Nv, self.q = noise.H, noise.Nv, noise.q
        self.Pg = plant_torque_response(p, ol.ts, noise.w)
        self.unit = p.stiffness_Nm_per_rad / (2.0 * math.pi * p.f0_hz)

    def __call__(self, c) -> float:
        return float(np.max(np.abs(self.Pg * noise_to_ctrl(lin.gc_at(c, self.q), self.H, self.Nv)))) / self.unit


def band_poles(z: np.ndarray, ts: float, lo: float = 1.0, hi: float = 40.0) -> np.ndarray:
    z = z[(z.imag > 1e-12) & (np.abs(z) > 1e-9)]
    f = lin.mode_frequency_hz(z, ts)
    return z[(f >= lo) & (f <= hi)]


def loop_margins(L: np.ndarray) -> tuple[float, float, float]:
    """(modulus margin, gain margin, phase margin in degrees) of a positive-feedback loop
    response L on a frequency grid (see :class:`DesignReport`)."""
    mm = float(np.min(np.abs(1.0 - L)))
    ang = np.angle(L)
    # L crosses the positive real axis where its angle changes sign with Re L > 0
    cross = np.flatnonzero((np.sign(ang[:-1]) != np.sign(ang[1:])) & (L.real[:-1] > 0) & (L.real[1:] > 0))
    gm = math.inf
    for k in cross:
        t = abs(ang[k]) / (abs(ang[k]) + abs(ang[k + 1]))
        mag = abs(L[k]) * (1 - t) + abs(L[k + 1]) * t
        gm = min(gm, 1.0 / mag) if mag > 0 else gm
    mag = np.abs(L)
    pm = 180.0
    for k in np.flatnonzero(np.sign(mag[:-1] - 1.0) != np.sign(mag[1:] - 1.0)):
        pm = min(pm, float(np.degrees(abs(ang[k]))))
    return mm, gm, pm


def gear_torque_row(p: NominalPlant) -> np.ndarray:
    """T_gear = C dphi + d (w1 - w2) on the state of :func:`cognitive.linear.plant_linear`."""
    return np.array([p.damping_Nms_per_rad, -p.damping_Nms_per_rad, p.stiffness_Nm_per_rad, 0.0, 0.0])


def plant_torque_response(p: NominalPlant, ts: float, w: np.ndarray) -> np.ndarray:
    pl = p.linear(ts)
    return lin.resolvent(pl.A, pl.B, gear_torque_row(p), np.exp(1j * w * ts))


def grid_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, z: np.ndarray) -> np.ndarray:
    """C (zI - A)^-1 B on an FFT grid z (z[0] = 1) of a drive train whose free-rolling pole at
    z = 1 cancels in C: the solve at z = 1 itself is singular, so the DC bin is taken from just
    beside it (its real part)."""
    zz = np.array(z, dtype=complex)
    zz[0] = np.exp(1j * 1e-4 * 2.0 * np.pi / zz.size)
    out = lin.resolvent(A, B, C, zz)
    out[0] = out[0].real
    return out


def tip_in_grid(p: NominalPlant, ts: float, ramp_s: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A tip-in on an FFT grid of n ticks: (z = e^{2 pi j k/n}, the spectrum of a driver torque
    pulse of 1 Nm, up at tick 100 and down at tick n/2 + 100 with ramps of ``ramp_s``, the power
    response |B|^2 of the band-pass f0/2 .. 2 f0 (2nd-order Butterworth applied forward and
    backward: zero phase; the residual oscillation of :mod:`cognitive.pareto`), the ramp in
    ticks)."""
    z = np.exp(2j * np.pi * np.arange(n) / n)
    r = max(1, int(round(ramp_s / ts)))
    k = np.arange(n)
    u = np.clip((k - 100) / r, 0.0, 1.0) - np.clip((k - 100 - n // 2) / r, 0.0, 1.0)
    sos = butter(2, [0.5 * p.f0_hz, 2.0 * p.f0_hz], btype="band", fs=1.0 / ts, output="sos")
    _, Bf = sosfreqz(sos, worN=2.0 * np.pi * np.arange(n) / n, whole=True)
    return z, np.fft.fft(u), np.abs(Bf) ** 2, r


class SettlingProbe:
    """The linear nominal loop's tip-in response, computed on an FFT grid: a pulse of the
    driver torque (ramp up at tick 100, down at tick n/2 + 100), the shaft torque less its
    quasi-static value (J2 T_mot + J1 T_load)/(J1 + J2), low-passed with zero phase by
    :func:`sim.analysis.mode_filter_sos`, and its :func:`sim.analysis.peak_envelope`, as
    :func:`ocm.evaluate.kpi.settling_times` does on a record; the settling time is read off the up-ramp
    half."""

    def __init__(self, p: NominalPlant, ts: float, ramp_s: float, n: int = 2048):
        self.n, self.ts, self.f0_hz = n, ts, p.f0_hz
        self.z, U, _, r = tip_in_grid(p, ts, ramp_s, n)
        _, Lf = sosfreqz(mode_filter_sos(ts, p.f0_hz), worN=2.0 * np.pi * np.arange(n) / n, whole=True)
        pl = p.linear(ts)
        J1, J2 = p.J1_kgm2, p.J2_kgm2
        Tm = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        Tl = np.array([0.0, p.viscous_load_Nms_per_rad, 0.0, 0.0, 0.0])  # the viscous load
        dev = grid_response(pl.A, pl.B, gear_torque_row(p) - (J2 * Tm + J1 * Tl) / (J1 + J2), self.z)  # 0 at DC
        self.base = dev * U * np.abs(Lf) ** 2
        self.start, self.ramp = 100, r
        self.period = max(1, int(round(1.0 / (p.f0_hz * ts))))

    def settling_s(self, S: np.ndarray) -> float:
        x = np.real(np.fft.ifft(self.base * S))
        env = peak_envelope(x, self.ts, self.f0_hz)[self.start : self.start + self.n // 2 - self.period]
        return decay_time(env, self.ts, slice(0, self.ramp + 2 * self.period))


def reference_weight(p: NominalPlant, ts: float, w: np.ndarray, zeta_ref: float = 1.0) -> np.ndarray:
    """The comfort weight of the convex design on plant ``p``: its open-loop shaft-torque
    response (T_ctrl or T_driver -> T_gear) relative to the value at low frequency, over that of
    a reference mode at the same frequency with damping ``zeta_ref``. ``weight * |S| <= 1`` then
    says the closed loop's shaft-torque response stays within the reference's."""
    G = np.abs(plant_torque_response(p, ts, w))
    w0 = 2.0 * math.pi * p.f0_hz
    M = np.abs(w0 * w0 / (w0 * w0 - w * w + 2j * zeta_ref * w0 * w))
    return G / G[0] / M
