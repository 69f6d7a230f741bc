"""The monitor: online estimates of the objectives and fault detection from signals the vehicle
has, once per supervisor period (M ticks), as a pure function of an explicit state.

- Oscillation gain: w1 (the motor encoder, not delayed) and the driver's torque, both
  band-passed around the first mode (second-order Butterworth, f0/r .. f0 r with r =
  ``band_ratio``, sqrt 2 by default; a candidate for a moved mode widens it to both; states
  carried across periods), mean squares smoothed with the time constant ``energy_tau_s``; the
  gain is sqrt(E_w1 / E_driver), in rad/s per Nm: how much the drive train oscillates per unit
  of excitation, a property of the damping rather than of the drive (NaN while the excitation
  is below ``min_excitation_Nm``). ``degraded`` when it exceeds ``degraded_factor`` times the
  baseline learnt after the last reset (what the active set reached), or when the envelope
  saturates in more than ``max_saturated_share`` of the ticks.
- Model drift: the active observer's w1 innovation (``w1_innovation_rad_s``, w1 - w1_hat
  before the update) and the driver's torque, both band-passed over f0/2 .. 2 f0 (r sqrt 2; the mode of
  a drifted drive train moves), give a model-error gain sqrt(E_innovation / E_driver) the same
  way, with the energies smoothed over ``drift_tau_s`` (long enough that a drive's tip-ins
  average out); ``drifted`` when it exceeds ``drift_factor`` times its baseline (learnt after the last
  reset, like the oscillation gain) and the drive has run ``drift_tau_s`` (at the start of a
  drive the energies hold only its first tip-in; :func:`monitor_restart`). A wrong stiffness or backlash in the observer's model
  shows in the innovation long before the damping suffers (the design is robust): it is the
  trigger for re-identification, not a verdict on the objectives.
- Faults, each detectable within one period of its onset (plus its own persistence time):
  ``nonfinite_input`` (a non-finite w1 or T_mot, a non-finite w2 marked valid, or the
  real-time layer counted a bad input),
  ``w2_lost`` (w2 invalid for ``w2_lost_ticks`` while the motor turns faster than
  ``w2_min_speed_rad_s``), ``w2_stuck`` / ``w1_stuck`` (the value held exactly for
  ``w2_stuck_ticks`` / ``w1_stuck_ticks`` while the other speed is more than
  ``plausible_slip_rad_s`` away; for w2, w1 averaged over the held run, so that a shaft
  oscillation does not count, and the slip integrated over the run beyond ``max_twist_rad``
  (the most the shaft can twist: a soft shaft unwinding after a tip-out slips for a while, a
  vehicle driving away from a frozen w2 slips without bound): a held value alone is no fault, a quantised speed holds at a
  steady speed; a stuck sensor is detectable once the speeds part; with ``J1_kgm2``
  a frozen w1 is also a fault when the net torque T_mot - T_gear_hat on J1 over the frozen ticks
  would have moved it by three quanta), ``T_mot_stuck`` (the T_mot estimate frozen for
  ``T_mot_stuck_ticks`` while T_ref is on average more than ``T_mot_stuck_Nm`` away),
  ``observer_divergence`` (the real-time
  layer restarted its state, or |T_gear_hat| beyond ``max_gear_torque_Nm``, a bound of the drive
  train; the brakes can load the shaft with little motor torque, so T_mot is no bound).
  ``set_unstable`` (the share of ticks the envelope saturates, smoothed over the longer of
  ``unstable_tau_s`` and ``unstable_mode_periods`` periods of the first mode, above
  ``unstable_share``, and in this period too, while the driver's band excitation has gone,
  below half its mean over 4 ``energy_tau_s`` or below ``min_excitation_Nm``, and w1's band
  energy stays within 1 dB of its peak since the excitation last rose): the loop closed by the
  set oscillates by itself, at the envelope's limit. A set that damps saturates for a
  transient (a smoothed share of at most 0.12 on the demo's drives, 0.28 for a stable set of
  damping 0.26), or, with a small authority (2 - 5 Nm for 110 Nm tip-outs through the
  backlash), for a second or more while it takes the oscillation down from its peak: the
  saturation alone said unstable there, and switched such dampers off. One that destabilises
  the drive train it runs on (designed for a model far from it: a motor inertia ten times too
  high) keeps saturating in about 70 % of the ticks at a constant oscillation while the shaft
  torque swings 150 Nm; a G_c ten times too strong chatters at 31 Hz at +-100 Nm. Without this
  fault such a set stayed in the loop for good (DEGRADED only asks for a re-identification). The
  observer diverging while the smoothed share is above half ``unstable_share`` is
  ``set_unstable`` too: a sensor glitch makes the observer diverge first and the envelope
  saturate after (the fault matrix's w1 glitch: a share of 0.03 when it is seen), a set that
  pumps the mode at the envelope's limit saturates for a while first (0.3 - 0.4).
  ``oscillation_growth`` (w1's band energy, smoothed as for the oscillation gain, up by
  ``growth_db`` or more in each of ``growth_windows`` successive windows of a mode period or a
  supervisor period, the longer, from at least ``growth_floor_rad_s`` RMS, while the driver's
  band excitation grew less than 3 dB or stayed below ``min_excitation_Nm``): the loop pumps
  the mode. 10 dB of energy a mode period is a damping ratio of -0.18 at any first mode; the
  energy smoothed over ``energy_tau_s`` grows less from one window to the next after a bump
  (at most 3 dB: it rises like t) or during a resonant build-up (like t^3: at most 9 dB in the
  second window whatever the phase of the windows), and slower pumping ends at the envelope's
  limit (``set_unstable``). A sign-flipped G_c on the paper drive grows 21 - 26 dB a 0.1 s from
  the drive's own uneven pedal, where the oscillation gain is undefined (the excitation far
  below ``min_excitation_Nm``): it was caught only when the estimated gear torque passed
  ``max_gear_torque_Nm``, with the shaft ringing at 500 Nm RMS.
- ``switch_ok``: the driver torque below ``switch_torque_Nm`` and |T_gear_hat| above
  ``gap_torque_Nm`` (the shaft in contact, not traversing the backlash).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numba
import numpy as np
from numba import njit
from scipy.signal import butter, sosfilt_zi

import controller  # noqa: F401  (sets numba's cache folder before the first cached kernel)
from reflective.faults import FAULT_NAMES, bit
from reflective.supervisor import Observation

__all__ = ["MonitorConfig", "MonitorState", "monitor_init", "monitor_retune", "monitor_step", "monitor_periods", "observation",
           "observation_flags", "reset_baseline", "innovations", "monitor_restart", "FAULT_NAMES"]  # fmt: skip


@dataclass(frozen=True)
class MonitorConfig:
    ts: float
    f0_hz: float
    energy_tau_s: float = 0.5
    band_ratio: float = math.sqrt(2.0)  # the oscillation band is f0 / band_ratio .. f0 * band_ratio
    min_excitation_Nm: float = 0.5
    degraded_factor: float = 2.0
    baseline_after_s: float = 2.0
    max_saturated_share: float = 0.5
    w2_lost_ticks: int = 10
    w2_min_speed_rad_s: float = 1.0
    w1_stuck_ticks: int = 15
    w2_stuck_ticks: int = 60
    plausible_slip_rad_s: float = 10.0
    max_twist_rad: float = 0.0  # w2_stuck also needs the slip integrated over the held run beyond this
    J1_kgm2: float | None = None  # with it, a frozen w1 is also checked against the net torque on J1
    w1_quantum_rad_s: float = 0.0
    T_mot_stuck_ticks: int = 30
    T_mot_stuck_Nm: float = 10.0
    max_gear_torque_Nm: float = 1000.0
    switch_torque_Nm: float = 30.0
    gap_torque_Nm: float = 5.0
    drift_factor: float = 2.0
    recent_tau_s: float = 5.0  # smoothing of the recent oscillation gain (the rollback's reference)
    drift_tau_s: float = 8.0  # smoothing of the innovation and excitation energies (a drive's tip-ins average out)
    drift_baseline_s: float = 8.0  # the baseline is the mean gain over this long after a reset
    unstable_share: float = 0.5  # set_unstable: the smoothed share of saturated ticks above this
    unstable_tau_s: float = 0.5  # smoothed over this long at least
    unstable_mode_periods: float = 4.0  # and over this many periods of the first mode (slow drives)
    growth_db: float = 10.0  # oscillation_growth: w1's band energy up this much in each window
    growth_windows: int = 2  # of this many windows in a row
    growth_floor_rad_s: float = 0.02  # from an oscillation of at least this RMS

    def unstable_time_constant_s(self) -> float:
        """The smoothing of the saturated share that ``set_unstable`` reads."""
        return max(self.unstable_tau_s, self.unstable_mode_periods / self.f0_hz)

    def growth_window_ticks(self) -> int:
        """The window of ``oscillation_growth``: a mode period (a supervisor period is longer
        where it is: the kernel checks at the end of a period)."""
        return max(1, int(round(1.0 / (self.f0_hz * self.ts))))


# the fault bits of the kernel's output, from the table of fault kinds (reflective.faults)
F_NONFINITE, F_W2_LOST, F_W2_STUCK, F_W1_STUCK, F_TMOT_STUCK, F_DIVERGENCE, F_UNSTABLE, F_GROWTH = (
    bit(n) for n in ("nonfinite_input", "w2_lost", "w2_stuck", "w1_stuck", "T_mot_stuck", "observer_divergence",
                     "set_unstable", "oscillation_growth"))  # fmt: skip

# the configuration as the kernel reads it (MonitorConfig's fields but f0 and band_ratio, which
# make the filters, and the unstable_ pair that makes the smoothing's time constant; J1 NaN for None)
_DERIVED = ("unstable_time_constant_s", "growth_window_ticks")
_CV = tuple(f.name for f in fields(MonitorConfig) if f.name not in ("f0_hz", "band_ratio", "unstable_tau_s",
                                                                     "unstable_mode_periods")) + _DERIVED  # fmt: skip
(TS, TAU_E, MIN_EXC, DEG_F, BASE_AFTER, MAX_SAT, W2_LOST, W2_MIN_SPEED, W1_STUCK, W2_STUCK, SLIP, MAX_TWIST, J1, W1_Q,
 TM_STUCK, TM_STUCK_NM, MAX_GEAR, SWITCH_T, GAP_T, DRIFT_F, TAU_R, TAU_D, DRIFT_BASE, UNST_SHARE, GROWTH_DB, GROWTH_N,
 GROWTH_FLOOR, TAU_U, GROWTH_WIN) = range(len(_CV))  # fmt: skip
if (_CV[UNST_SHARE], _CV[GROWTH_FLOOR], _CV[GROWTH_WIN]) != ("unstable_share", "growth_floor_rad_s", "growth_window_ticks"):
    raise RuntimeError("the monitor kernel's configuration indices do not match MonitorConfig")  # pragma: no cover

#: the monitor's scalar state (the filter states are an array of their own)
STATE_FIELDS = ("energy", "excitation", "gain_sum", "gain_weight", "baseline", "since_reset", "invalid_run", "w1_last",
                "w1_run", "w2_last", "w2_run", "tm_last", "tm_run", "n_bad_input", "n_bad_state", "n_saturated",
                "innovation_energy", "excitation_wide", "drift_sum", "drift_weight", "drift_baseline", "recent_gain",
                "w1_run_sum", "w1_run_n", "since_start", "saturated_share", "growth_energy0", "growth_excitation0",
                "growth_ticks", "growth_run", "energy_peak", "excitation_slow")  # fmt: skip
(E, EXC, GS, GW, BASE, SINCE, INV_RUN, W1_LAST, W1_RUN, W2_LAST, W2_RUN, TM_LAST, TM_RUN, C0, C1, C2, IE, EXW, DS, DW, DB,
 RECENT, W1R_SUM, W1R_N, SINCE_START, SAT_SHARE, G_E0, G_X0, G_T, G_RUN, E_PEAK, X_SLOW) = range(len(STATE_FIELDS))  # fmt: skip
_NAN_AT_REST = (BASE, W1_LAST, W2_LAST, TM_LAST, DB, RECENT)
# the filter states: oscillation band (w1, driver), drift band (innovation, driver)
ZX, ZD, ZE, ZDW = range(4)
#: the kernel's output per period
OUT_FIELDS = ("faults", "degraded", "oscillation_gain", "switch_ok", "reference_gain", "drifted", "model_error_gain",
              "recent_gain")  # fmt: skip


@dataclass(frozen=True)
class MonitorState:
    """The monitor's state: the band-pass filters (``sos``, ``sos_wide``, fixed by the first
    mode), the scalars of :data:`STATE_FIELDS` (``x``) and the filter states (``z``, shape
    (4, sections, 2): oscillation band w1 and driver, drift band innovation and driver). Read a
    scalar by name: ``st["baseline"]``."""

    sos: np.ndarray
    sos_wide: np.ndarray
    x: np.ndarray
    z: np.ndarray

    def __getitem__(self, name: str) -> float:
        return float(self.x[STATE_FIELDS.index(name)])


@lru_cache(maxsize=256)
def _config_vector(cfg: MonitorConfig) -> np.ndarray:
    """The configuration as the kernel reads it (read-only; one per configuration)."""
    at = [getattr(cfg, n) for n in _CV[: -len(_DERIVED)]] + [getattr(cfg, n)() for n in _DERIVED]
    v = np.array([a if a is not None else math.nan for a in at], dtype=np.float64)
    v.setflags(write=False)
    return v


def monitor_init(cfg: MonitorConfig, w1_rad_s: float = 0.0, T_driver_Nm: float = 0.0) -> MonitorState:
    """The monitor at rest, its band-pass filters in steady state for a constant ``w1_rad_s``
    and ``T_driver_Nm`` (a monitor started while driving sees no start-up transient)."""
    nyq = 0.5 / cfg.ts
    lo, hi = cfg.f0_hz / cfg.band_ratio, min(cfg.f0_hz * cfg.band_ratio, 0.95 * nyq)
    wr = cfg.band_ratio * math.sqrt(2.0)  # the drift check's wider band
    sos = butter(2, [lo, hi], btype="band", fs=1.0 / cfg.ts, output="sos")
    wide = butter(2, [cfg.f0_hz / wr, min(cfg.f0_hz * wr, 0.95 * nyq)], btype="band", fs=1.0 / cfg.ts, output="sos")
    x = np.zeros(len(STATE_FIELDS))
    x[list(_NAN_AT_REST)] = math.nan
    return MonitorState(sos, wide, x, _filters_at(sos, wide, w1_rad_s, T_driver_Nm))


def _filters_at(sos: np.ndarray, wide: np.ndarray, w1_rad_s: float, T_driver_Nm: float) -> np.ndarray:
    """The filter states (:data:`ZX` ..) in steady state for a constant w1 and driver torque
    (the innovation's at 0); non-finite levels count as 0."""
    w1 = w1_rad_s if math.isfinite(w1_rad_s) else 0.0
    Td = T_driver_Nm if math.isfinite(T_driver_Nm) else 0.0
    zi = sosfilt_zi(sos)
    z = np.zeros((4,) + zi.shape)
    z[ZX], z[ZD], z[ZDW] = zi * w1, zi * Td, sosfilt_zi(wide) * Td
    return z


#: what a retuned monitor keeps: the fault detectors' memory (runs, counters)
_KEEP = [STATE_FIELDS.index(n) for n in ("invalid_run", "w1_last", "w1_run", "w2_last", "w2_run", "tm_last", "tm_run",
                                         "n_bad_input", "n_bad_state", "n_saturated", "w1_run_sum", "w1_run_n",
                                         "saturated_share")]  # fmt: skip


def monitor_retune(cfg: MonitorConfig, st: MonitorState, w1_rad_s: float, T_driver_Nm: float) -> MonitorState:
    """The monitor on a new first mode (``cfg.f0_hz``): new filters in steady state, the
    baselines to learn again, the fault detectors' memory (runs, counters) kept."""
    new = monitor_init(cfg, w1_rad_s, T_driver_Nm)
    new.x[_KEEP] = st.x[_KEEP]
    return new


def monitor_restart(st: MonitorState, w1_rad_s: float, T_driver_Nm: float) -> MonitorState:
    """The monitor at the start of a new drive of the same vehicle: its filters in steady state
    for ``w1_rad_s`` and ``T_driver_Nm`` (energies and runs from rest), the baselines, their
    sums and the counters' totals kept (the counters restart with the real-time layer)."""
    z = _filters_at(st.sos, st.sos_wide, w1_rad_s, T_driver_Nm)
    x = st.x.copy()
    x[[E, EXC, IE, EXW, INV_RUN, W1_RUN, W2_RUN, TM_RUN, C0, C1, C2, W1R_SUM, W1R_N, SINCE_START, SAT_SHARE, G_E0, G_X0, G_T,
       G_RUN, E_PEAK, X_SLOW]] = 0.0
    x[[W1_LAST, W2_LAST, TM_LAST]] = math.nan
    return replace(st, x=x, z=z)


def drift_baseline_learnt(st: MonitorState) -> bool:
    """The drift check has its baseline: learnt since the last reset (a switch, an accepted
    model), long enough after it."""
    return math.isfinite(st.x[DB])


def reset_baseline(st: MonitorState) -> MonitorState:
    """After a switch: learn the new set's gain again."""
    x = st.x.copy()
    x[[BASE, DB]] = math.nan
    x[[SINCE, GS, GW, DS, DW]] = 0.0
    return replace(st, x=x)


@njit(cache=True, forceinline=True)
def _finite0(v):
    """numpy's nan_to_num: NaN to 0, infinities to the largest finite values."""
    if v != v:
        return 0.0
    if v == np.inf:
        return 1.7976931348623157e308
    if v == -np.inf:
        return -1.7976931348623157e308
    return v


@njit(cache=True)
def _band_gain(sos, zx, zd, x, d, energy, excitation, smooth, min_exc, valid):
    """One period of a gain per excitation: ``x`` and the driver's torque ``d`` band-passed by
    ``sos`` (the states ``zx``, ``zd`` carried, updated in place; scipy's sosfilt, operation
    for operation), their mean squares smoothed by the factor ``smooth``; sqrt(E_x / E_driver),
    NaN while the excitation is below ``min_exc`` or not ``valid``. Returns (gain, energy,
    excitation)."""
    n = x.size
    acc = 0.0
    accd = 0.0
    for i in range(n):
        for which in range(2):
            z = zx if which == 0 else zd
            cur = x[i] if which == 0 else d[i]
            for s in range(sos.shape[0]):
                y = sos[s, 0] * cur + z[s, 0]
                z[s, 0] = sos[s, 1] * cur - sos[s, 4] * y + z[s, 1]
                z[s, 1] = sos[s, 2] * cur - sos[s, 5] * y
                cur = y
            if which == 0:
                acc += cur * cur
            else:
                accd += cur * cur
    ms = acc / n if n else 0.0
    if math.isfinite(ms):
        energy = smooth * energy + (1.0 - smooth) * ms
    excitation = smooth * excitation + (1.0 - smooth) * (accd / n if n else 0.0)
    gain = math.sqrt(energy / excitation) if valid and excitation > min_exc * min_exc else np.nan
    return gain, energy, excitation


@njit(cache=True, forceinline=True)
def _learn(X, i_sum, i_w, i_base, gain, n, due):
    """The running sum of a gain weighted by ticks since the last reset, and its baseline: the
    mean so far, fixed once ``due`` (long enough after the reset) if not learnt yet."""
    if math.isfinite(gain):
        X[i_sum] += gain * n
        X[i_w] += n
    if not math.isfinite(X[i_base]) and due and X[i_w] > 0:
        X[i_base] = max(X[i_sum] / X[i_w], 1e-12)


@njit(cache=True, forceinline=True)
def _run(values, valid, use_valid, last, run):
    """Length of the run of exactly equal values at the end of ``values`` (those not ``valid``
    count as NaN when ``use_valid``), continuing the run of ``last`` from the previous period;
    returns (last value, run)."""
    n = values.size
    if n == 0:
        return last, run
    v = values[n - 1] if (not use_valid or valid[n - 1]) else np.nan
    i = n - 1
    while i >= 0:
        u = values[i] if (not use_valid or valid[i]) else np.nan
        if u != v:
            return v, n - 1 - i
        i -= 1
    return v, (run + n if v == last else n)


@njit(cache=True)
def monitor_kernel(cv, sos, sosw, X, Z, w1, w2, w2v, Tm, Td, Tgh, Tref, e, has_e, has_tref, c0, c1, c2, out):
    """One period of the monitor (see the module docstring), compiled: ``cv`` the configuration
    (:data:`_CV`), ``X`` and ``Z`` the state (updated in place), the period's signals, the
    real-time layer's counter totals ``c0..c2`` (bad inputs, bad states, saturated ticks);
    writes :data:`OUT_FIELDS` to ``out``."""
    n = w1.size
    ts = cv[TS]
    faults = 0
    valid = np.empty(n, dtype=np.bool_)
    fin = np.empty(n, dtype=np.bool_)
    x = np.empty(n)
    d = np.empty(n)
    all_fin = True
    w2_bad = False
    for i in range(n):
        valid[i] = w2v[i] > 0.5
        fin[i] = math.isfinite(w1[i]) and math.isfinite(Tm[i])
        all_fin = all_fin and fin[i]
        w2_bad = w2_bad or (valid[i] and not math.isfinite(w2[i]))
        x[i] = w1[i] if fin[i] else 0.0
        d[i] = _finite0(Td[i])
    if not all_fin or c0 > X[C0] or w2_bad:
        faults |= F_NONFINITE
    # oscillation energy of w1 around the first mode, per driver excitation there
    a = math.exp(-n * ts / cv[TAU_E])
    gain, X[E], X[EXC] = _band_gain(sos, Z[ZX], Z[ZD], x, d, X[E], X[EXC], a, cv[MIN_EXC], True)
    # the loop pumping the mode: the band energy up by growth_db in each of growth_windows windows
    # in a row, the excitation not (an impulse's response or a build-up slows from window to window)
    X[G_T] += n
    if X[G_T] >= cv[GROWTH_WIN]:
        e0, x0 = X[G_E0], X[G_X0]
        grew = e0 > cv[GROWTH_FLOOR] * cv[GROWTH_FLOOR] and X[E] >= e0 * 10.0 ** (0.1 * cv[GROWTH_DB]) and \
            (X[EXC] < 2.0 * x0 or X[EXC] < cv[MIN_EXC] * cv[MIN_EXC])  # fmt: skip
        X[G_RUN] = X[G_RUN] + 1.0 if grew else 0.0
        X[G_E0], X[G_X0], X[G_T] = X[E], X[EXC], 0.0
    if X[G_RUN] >= cv[GROWTH_N]:
        faults |= F_GROWTH
    X[SINCE] += n
    X[SINCE_START] += n
    _learn(X, GS, GW, BASE, gain, n, X[SINCE] * ts >= cv[BASE_AFTER])
    if math.isfinite(gain):
        r = math.exp(-n * ts / cv[TAU_R])
        X[RECENT] = gain if not math.isfinite(X[RECENT]) else r * X[RECENT] + (1.0 - r) * gain
    # model drift: the innovation over the wide band, per driver excitation there
    drift_gain = np.nan
    drifted = False
    if has_e and n:
        e_fin = True
        for i in range(n):
            ok = math.isfinite(e[i])
            e_fin = e_fin and ok
            x[i] = e[i] if ok else 0.0
        b = math.exp(-n * ts / cv[TAU_D])
        drift_gain, X[IE], X[EXW] = _band_gain(sosw, Z[ZE], Z[ZDW], x, d, X[IE], X[EXW], b, cv[MIN_EXC], e_fin)
        _learn(X, DS, DW, DB, drift_gain, n, X[SINCE] * ts >= cv[DRIFT_BASE])
        # (not before the energies have settled since the drive started: its first tip-in is all they hold)
        drifted = math.isfinite(X[DB]) and math.isfinite(drift_gain) and drift_gain > cv[DRIFT_F] * X[DB] and \
            X[SINCE_START] * ts >= cv[TAU_D]  # fmt: skip
    # CAN w2 lost: invalid while the motor turns
    run = X[INV_RUN]
    for i in range(n):
        run = run + 1.0 if (not valid[i] and abs(_finite0(w1[i])) > cv[W2_MIN_SPEED]) else 0.0
    X[INV_RUN] = run
    if run >= cv[W2_LOST]:
        faults |= F_W2_LOST
    # frozen sensors: a value held exactly while the other speed runs away from it (a held
    # value alone is no fault: a quantised speed holds at a steady speed)
    w2_last, w2_run = _run(w2, valid, True, X[W2_LAST], X[W2_RUN])
    # w1 averaged over the whole held run of w2 (a shaft oscillation averages out, a vehicle
    # that keeps accelerating away from a frozen w2 does not)
    if w2_run <= n:
        s, c = 0.0, 0.0
        for i in range(n - int(w2_run), n):
            s += w1[i] if fin[i] else 0.0
            c += 1.0 if fin[i] else 0.0
    else:
        s, c = X[W1R_SUM], X[W1R_N]
        for i in range(n):
            s += w1[i] if fin[i] else 0.0
            c += 1.0 if fin[i] else 0.0
    X[W1R_SUM], X[W1R_N] = s, c
    slip = abs(s / c - w2_last) if c > 0 else np.nan
    if w2_run >= cv[W2_STUCK] and math.isfinite(w2_last) and slip > cv[SLIP] and slip * w2_run * ts > cv[MAX_TWIST]:
        faults |= F_W2_STUCK
    X[W2_LAST], X[W2_RUN] = w2_last, w2_run
    w1_last, w1_run = _run(w1, valid, False, X[W1_LAST], X[W1_RUN])
    X[W1_LAST], X[W1_RUN] = w1_last, w1_run
    s, c = 0.0, 0.0
    for i in range(n):
        if valid[i] and math.isfinite(w2[i]):
            s += w2[i]
            c += 1.0
    if w1_run >= cv[W1_STUCK] and c > 0 and abs(w1_last - s / c) > cv[SLIP]:
        faults |= F_W1_STUCK
    if math.isfinite(cv[J1]) and w1_run >= cv[W1_STUCK]:
        # the net torque on J1 over the run's ticks of this period would move w1 by this much
        m = int(min(w1_run, n))
        net = 0.0
        for i in range(n - m, n):
            v = Tm[i] - Tgh[i]
            if v == v:
                net += v
        if abs(net) * ts / cv[J1] > 3.0 * max(cv[W1_Q], 0.05):
            faults |= F_W1_STUCK
    # the T_mot estimate frozen while the torque reference is far from it
    tm_last, tm_run = _run(Tm, valid, False, X[TM_LAST], X[TM_RUN])
    X[TM_LAST], X[TM_RUN] = tm_last, tm_run
    if has_tref and tm_run >= cv[TM_STUCK] and n:
        s, c = 0.0, 0.0
        for i in range(n):
            v = abs(Tref[i] - tm_last)
            if v == v:
                s += v
                c += 1.0
        if c > 0 and s / c > cv[TM_STUCK_NM]:
            faults |= F_TMOT_STUCK
    # observer divergence
    big = c1 > X[C1]
    for i in range(n):
        big = big or not math.isfinite(Tgh[i]) or abs(Tgh[i]) > cv[MAX_GEAR]
    if big:
        faults |= F_DIVERGENCE
    sat_share = (c2 - X[C2]) / max(n, 1)
    X[C0], X[C1], X[C2] = c0, c1, c2
    # the loop oscillating by itself: the envelope at its limit in most ticks for seconds
    u = math.exp(-n * ts / cv[TAU_U])
    X[SAT_SHARE] = u * X[SAT_SHARE] + (1.0 - u) * min(max(sat_share, 0.0), 1.0)
    # a damper at its limit takes the oscillation down from where the last excitation left it
    # (the band energy's peak since the driver's excitation last rose above its slow mean),
    # however slowly its authority allows; a loop oscillating by itself keeps it up, with the
    # excitation gone (below half its slow mean, or none at all)
    w = math.exp(-n * ts / (4.0 * cv[TAU_E]))
    X[X_SLOW] = w * X[X_SLOW] + (1.0 - w) * X[EXC]
    X[E_PEAK] = X[E] if X[EXC] > X[X_SLOW] else max(X[E_PEAK], X[E])
    quiet = X[EXC] <= 0.5 * X[X_SLOW] or X[EXC] < cv[MIN_EXC] * cv[MIN_EXC]
    by_itself = sat_share > cv[UNST_SHARE] and X[E] >= 0.8 * X[E_PEAK] and quiet
    if (X[SAT_SHARE] > cv[UNST_SHARE] and by_itself) or (faults & F_DIVERGENCE and X[SAT_SHARE] > 0.5 * cv[UNST_SHARE]):
        faults |= F_UNSTABLE  # (a set that diverges after saturating for a while is the cause, not a glitch)
    base = X[BASE]
    degraded = (math.isfinite(base) and math.isfinite(gain) and gain > cv[DEG_F] * base) or sat_share > cv[MAX_SAT]
    switch_ok = n > 0 and abs(Td[n - 1]) < cv[SWITCH_T] and abs(_finite0(Tgh[n - 1])) > cv[GAP_T]
    out[0] = faults
    out[1] = 1.0 if degraded else 0.0
    out[2] = gain
    out[3] = 1.0 if switch_ok else 0.0
    out[4] = base
    out[5] = 1.0 if drifted else 0.0
    out[6] = drift_gain
    out[7] = X[RECENT]


@lru_cache(maxsize=64)
def _fault_set(mask: int) -> frozenset:
    return frozenset(name for i, name in enumerate(FAULT_NAMES) if mask >> i & 1)


_EMPTY = np.empty(0)


def _f64(a) -> np.ndarray:
    """A C-contiguous, writeable float64 array (one signature of the kernel for every call)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


_ENTRY = None  # the kernel's compiled entry point once its one signature exists


def _kernel(*args) -> None:
    """``monitor_kernel(*args)``; numba's dispatch types 19 arguments per call, which costs more
    than the kernel: the arguments always have the same types (``monitor_step`` makes them
    so), so after the first call its compiled entry point is called directly."""
    global _ENTRY
    if _ENTRY is not None:
        return _ENTRY(*args)
    monitor_kernel(*args)
    if not numba.config.DISABLE_JIT and len(monitor_kernel.overloads) == 1:
        _ENTRY = next(iter(monitor_kernel.overloads.values())).entry_point


def _check_state(st: MonitorState) -> None:
    """The compiled kernel indexes the state without bounds checks: a state of another version
    of the monitor (a pickled checkpoint) is refused by name."""
    if st.x.shape != (len(STATE_FIELDS),):
        raise ValueError(f"monitor state has {st.x.size} fields, this version's has {len(STATE_FIELDS)} "
                         f"({', '.join(STATE_FIELDS)}): a state saved by another version of the tool")


def monitor_step(cfg: MonitorConfig, st: MonitorState, sig: dict[str, np.ndarray], counters: dict[str, float]
                 ) -> tuple[MonitorState, Observation]:  # fmt: skip
    """One period: ``sig`` holds this period's ``w1_meas_rad_s``, ``w2_meas_rad_s``,
    ``w2_valid``, ``T_mot_est_Nm``, ``T_driver_Nm``, ``T_gear_hat_Nm`` (and, when recorded,
    ``T_ref_Nm`` and ``w1_innovation_rad_s``); ``counters`` the real-time layer's totals
    ``n_bad_input``, ``n_bad_state``, ``n_saturated``. The given state is not modified."""
    _check_state(st)
    X, Z = st.x.copy(), st.z.copy()
    out = np.empty(len(OUT_FIELDS))
    _kernel(_config_vector(cfg), st.sos, st.sos_wide, X, Z, *_inputs(sig, counters), out)
    return replace(st, x=X, z=Z), observation(out)


#: the signals the monitor reads (the last two optional)
MONITOR_SIGNALS = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_driver_Nm", "T_gear_hat_Nm", "T_ref_Nm",
                   "w1_innovation_rad_s")  # fmt: skip


def _inputs(sig: dict[str, np.ndarray], counters: dict[str, float], n: int | None = None) -> tuple:
    """The kernel's inputs from the signals (their first ``n`` ticks; default all) and the
    counters: w1 .. T_gear_hat, T_ref and the innovation (empty when not recorded), the flags
    that they are, the three counter totals."""
    e, Tref = sig.get("w1_innovation_rad_s"), sig.get("T_ref_Nm")
    arrays = [_f64(sig[name][:n]) for name in MONITOR_SIGNALS[:6]]
    arrays += [_EMPTY if v is None else _f64(v[:n]) for v in (Tref, e)]
    return (*arrays, e is not None, Tref is not None, float(counters.get("n_bad_input", 0.0)),
            float(counters.get("n_bad_state", 0.0)), float(counters.get("n_saturated", 0.0)))  # fmt: skip


def observation(out: np.ndarray) -> Observation:
    """The supervisor's observation from a period's kernel output (:data:`OUT_FIELDS`)."""
    return Observation(_fault_set(int(out[0])), bool(out[1]), float(out[2]), bool(out[3]), reference_gain=float(out[4]),
                       drifted=bool(out[5]), model_error_gain=float(out[6]), recent_gain=float(out[7]))  # fmt: skip


def observation_flags(outs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per period of kernel outputs (rows of :data:`OUT_FIELDS`): whether :func:`observation`
    has faults, is degraded, has drifted (what :meth:`reflective.supervisor.Supervisor.quiet_run`
    reads)."""
    outs = np.asarray(outs, dtype=float).reshape(-1, len(OUT_FIELDS))
    return outs[:, 0].astype(np.int64) != 0, outs[:, 1] != 0.0, outs[:, 5] != 0.0


@njit(cache=True)
def _periods_kernel(cv, sos, sosw, X, Z, w1, w2, w2v, Tm, Td, Tgh, Tref, e, has_e, has_tref, c0, c1, c2, p, outs, Xs, Zs):
    """:func:`monitor_kernel` over the periods j = 0 .. K-1 of ``p`` ticks of the signals
    (K = ``outs.shape[0]``), the state carried; period j's output in ``outs[j]``, the state after
    it in ``Xs[j]``, ``Zs[j]``. The states are copied element by element: a slice assignment
    compiles numba's shape check, whose error message compiled its string formatting, 3 s of
    this kernel's first compile."""
    for j in range(outs.shape[0]):
        a, b = j * p, (j + 1) * p
        monitor_kernel(cv, sos, sosw, X, Z, w1[a:b], w2[a:b], w2v[a:b], Tm[a:b], Td[a:b], Tgh[a:b],
                       Tref[a:b] if has_tref else Tref, e[a:b] if has_e else e, has_e, has_tref, c0, c1, c2, outs[j])  # fmt: skip
        for q in range(X.size):
            Xs[j, q] = X[q]
        for f in range(Z.shape[0]):  # the filters' states: (filter, section, 2)
            for q in range(Z.shape[1]):
                for r in range(Z.shape[2]):
                    Zs[j, f, q, r] = Z[f, q, r]


def monitor_periods(cfg: MonitorConfig, st: MonitorState, sig: dict[str, np.ndarray], counters: dict[str, float],
                    period_ticks: int, n_periods: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``n_periods`` consecutive :func:`monitor_step` periods of ``period_ticks`` ticks each in one
    compiled call, the counters the same in all of them: ``sig`` holds the signals of
    :func:`monitor_step` for at least ``n_periods * period_ticks`` ticks. Returns (outputs,
    states, filter states): row j is period j's kernel output (:func:`observation` makes its
    observation) and the state after it (``replace(st, x=states[j], z=filters[j])``), the
    same bits as the periods one by one. The given state is not modified."""
    K, p = int(n_periods), int(period_ticks)
    n = K * p
    short = [name for name in MONITOR_SIGNALS if name in sig and len(sig[name]) < n]
    if K < 0 or p < 1 or short:
        raise ValueError(f"monitor_periods needs {K} periods of {p} ticks ({n} ticks) of every signal; "
                         f"shorter: {short}" if short else f"need n_periods >= 0 and period_ticks >= 1, got {K}, {p}")
    _check_state(st)
    X, Z = st.x.copy(), st.z.copy()
    outs = np.empty((K, len(OUT_FIELDS)))
    Xs = np.empty((K, X.size))
    Zs = np.empty((K,) + Z.shape)
    _periods_kernel(_config_vector(cfg), st.sos, st.sos_wide, X, Z, *_inputs(sig, counters, n), np.int64(p), outs, Xs, Zs)
    return outs, Xs, Zs


def innovations(layer, state, inputs: np.ndarray) -> np.ndarray:
    """The w1 innovations (w1 - w1_hat before the update) of a per-tick real-time layer
    (:func:`controller.rt.make_realtime`) replayed on ``inputs`` (rows of RT_INPUTS), advancing
    ``state`` in place: the shadow run of a candidate's observer on live signals."""
    from controller import rt

    j = rt.RT_SLOT_STATE.index("w1h")
    e = np.empty(inputs.shape[0])
    y = np.empty(3)
    for i, u in enumerate(inputs):
        e[i] = u[0] - state.S[j]
        rt.step(layer, state, u, y)
    return e
