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
  way; ``drifted`` when it exceeds ``drift_factor`` times its baseline (learnt after the last
  reset, like the oscillation gain). A wrong stiffness or backlash in the observer's model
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
- ``switch_ok``: the driver torque below ``switch_torque_Nm`` and |T_gear_hat| above
  ``gap_torque_Nm`` (the shaft in contact, not traversing the backlash).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from reflective.supervisor import Observation

__all__ = ["MonitorConfig", "MonitorState", "monitor_init", "monitor_retune", "monitor_step", "reset_baseline", "innovations"]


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
    drift_tau_s: float = 2.0  # smoothing of the innovation and excitation energies
    drift_baseline_s: float = 8.0  # the baseline is the mean gain over this long after a reset


@dataclass(frozen=True)
class MonitorState:
    sos: np.ndarray
    zi: np.ndarray
    zi_d: np.ndarray | None = None
    energy: float = 0.0
    excitation: float = 0.0
    gain_sum: tuple[float, float] = (0.0, 0.0)  # gains and their weights since the last reset
    baseline: float = float("nan")
    since_reset: int = 0
    invalid_run: int = 0
    w1_last: float = float("nan")
    w1_run: int = 0
    w2_last: float = float("nan")
    w2_run: int = 0
    tm_last: float = float("nan")
    tm_run: int = 0
    counters: tuple[float, float, float] = (0.0, 0.0, 0.0)  # n_bad_input, n_bad_state, n_saturated
    # model drift: the wide band's filter, its states (innovation, driver), energies, baseline
    sos_wide: np.ndarray | None = None
    zi_e: np.ndarray | None = None
    zi_dw: np.ndarray | None = None
    innovation_energy: float = 0.0
    excitation_wide: float = 0.0
    drift_sum: tuple[float, float] = (0.0, 0.0)
    drift_baseline: float = float("nan")
    recent_gain: float = float("nan")  # the oscillation gain smoothed over recent_tau_s
    w1_during_w2_run: tuple[float, int] = (0.0, 0)  # sum and count of w1 over the current held run of w2


def monitor_init(cfg: MonitorConfig, w1_rad_s: float = 0.0, T_driver_Nm: float = 0.0) -> MonitorState:
    """The monitor at rest, its band-pass filters in steady state for a constant ``w1_rad_s``
    and ``T_driver_Nm`` (a monitor started while driving sees no start-up transient)."""
    nyq = 0.5 / cfg.ts
    lo, hi = cfg.f0_hz / cfg.band_ratio, min(cfg.f0_hz * cfg.band_ratio, 0.95 * nyq)
    wr = cfg.band_ratio * math.sqrt(2.0)  # the drift check's wider band
    sos = butter(2, [lo, hi], btype="band", fs=1.0 / cfg.ts, output="sos")
    wide = butter(2, [cfg.f0_hz / wr, min(cfg.f0_hz * wr, 0.95 * nyq)], btype="band", fs=1.0 / cfg.ts, output="sos")
    z, zw = sosfilt_zi(sos), sosfilt_zi(wide)
    w1 = w1_rad_s if math.isfinite(w1_rad_s) else 0.0
    Td = T_driver_Nm if math.isfinite(T_driver_Nm) else 0.0
    return MonitorState(sos, z * w1, z * Td, sos_wide=wide, zi_e=zw * 0.0, zi_dw=zw * Td)


def monitor_retune(cfg: MonitorConfig, st: MonitorState, w1_rad_s: float, T_driver_Nm: float) -> MonitorState:
    """The monitor on a new first mode (``cfg.f0_hz``): new filters in steady state, the
    baselines to learn again, the fault detectors' memory (runs, counters) kept."""
    new = monitor_init(cfg, w1_rad_s, T_driver_Nm)
    keep = ("invalid_run", "w1_last", "w1_run", "w2_last", "w2_run", "tm_last", "tm_run", "counters", "w1_during_w2_run")
    return replace(new, **{k: getattr(st, k) for k in keep})


def reset_baseline(st: MonitorState) -> MonitorState:
    """After a switch: learn the new set's gain again."""
    return replace(st, baseline=float("nan"), since_reset=0, gain_sum=(0.0, 0.0), drift_sum=(0.0, 0.0),
                   drift_baseline=float("nan"))


def _run(values: np.ndarray, last: float, run: int) -> tuple[float, int]:
    """Length of the run of exactly equal values at the end of ``values`` (continuing the run
    of ``last`` from the previous period)."""
    if values.size == 0:
        return last, run
    v = values[-1]
    diff = np.flatnonzero(values != v)
    if diff.size:
        return float(v), int(values.size - 1 - diff[-1])
    return float(v), run + values.size if v == last else values.size


def _band_gain(sos, x, Td, zi_x, zi_d, energy: float, excitation: float, smooth: float, min_excitation_Nm: float,
               valid: bool = True):  # fmt: skip
    """One period of a gain per excitation: ``x`` and the driver's torque band-passed by
    ``sos`` (filter states carried), their mean squares smoothed by the factor ``smooth``;
    sqrt(E_x / E_driver), NaN while the excitation is below ``min_excitation_Nm`` or not
    ``valid``. Returns (gain, zi_x, zi_d, energy, excitation)."""
    y, zi_x = sosfilt(sos, x, zi=zi_x)
    yd, zi_d = sosfilt(sos, np.nan_to_num(Td), zi=zi_d)
    ms = float(np.mean(y * y)) if x.size else 0.0
    energy = smooth * energy + (1 - smooth) * ms if math.isfinite(ms) else energy
    excitation = smooth * excitation + (1 - smooth) * (float(np.mean(yd * yd)) if x.size else 0.0)
    gain = math.sqrt(energy / excitation) if valid and excitation > min_excitation_Nm**2 else math.nan
    return gain, zi_x, zi_d, energy, excitation


def _learn(total: tuple[float, float], gain: float, n: int, baseline: float, due: bool) -> tuple[tuple[float, float], float]:
    """The running sum of a gain weighted by ticks since the last reset, and its baseline: the
    mean so far, fixed once ``due`` (long enough after the reset) if not learnt yet."""
    s, w = total
    if math.isfinite(gain):
        s, w = s + gain * n, w + n
    if not math.isfinite(baseline) and due and w > 0:
        baseline = max(s / w, 1e-12)
    return (s, w), baseline


def monitor_step(cfg: MonitorConfig, st: MonitorState, sig: dict[str, np.ndarray], counters: dict[str, float]
                 ) -> tuple[MonitorState, Observation]:  # fmt: skip
    """One period: ``sig`` holds this period's ``w1_meas_rad_s``, ``w2_meas_rad_s``,
    ``w2_valid``, ``T_mot_est_Nm``, ``T_driver_Nm``, ``T_gear_hat_Nm``; ``counters`` the real-time
    layer's totals ``n_bad_input``, ``n_bad_state``, ``n_saturated``."""
    w1 = np.asarray(sig["w1_meas_rad_s"], float)
    Tm = np.asarray(sig["T_mot_est_Nm"], float)
    n = w1.size
    faults = set()
    fin = np.isfinite(w1) & np.isfinite(Tm)
    c = (counters.get("n_bad_input", 0.0), counters.get("n_bad_state", 0.0), counters.get("n_saturated", 0.0))
    w2_bad = (np.asarray(sig["w2_valid"], float) > 0.5) & ~np.isfinite(np.asarray(sig["w2_meas_rad_s"], float))
    if not fin.all() or c[0] > st.counters[0] or w2_bad.any():
        faults.add("nonfinite_input")
    # oscillation energy of w1 around the first mode, per driver excitation there
    Td = np.asarray(sig["T_driver_Nm"], float)
    a = math.exp(-n * cfg.ts / cfg.energy_tau_s)
    gain, zi, zi_d, energy, exc = _band_gain(st.sos, np.where(fin, w1, 0.0), Td, st.zi, st.zi_d, st.energy,
                                             st.excitation, a, cfg.min_excitation_Nm)  # fmt: skip
    since = st.since_reset + n
    (gs, gw), baseline = _learn(st.gain_sum, gain, n, st.baseline, since * cfg.ts >= cfg.baseline_after_s)
    recent = st.recent_gain
    if math.isfinite(gain):
        r = math.exp(-n * cfg.ts / cfg.recent_tau_s)
        recent = gain if not math.isfinite(recent) else r * recent + (1 - r) * gain
    # model drift: the innovation over the wide band, per driver excitation there
    drift_gain, drifted = math.nan, False
    ie, exw, ds_, db = st.innovation_energy, st.excitation_wide, st.drift_sum, st.drift_baseline
    zi_e, zi_dw = st.zi_e, st.zi_dw
    if "w1_innovation_rad_s" in sig and n:
        e = np.asarray(sig["w1_innovation_rad_s"], float)
        b = math.exp(-n * cfg.ts / cfg.drift_tau_s)
        drift_gain, zi_e, zi_dw, ie, exw = _band_gain(st.sos_wide, np.where(np.isfinite(e), e, 0.0), Td, zi_e, zi_dw,
                                                      ie, exw, b, cfg.min_excitation_Nm, bool(np.isfinite(e).all()))  # fmt: skip
        ds_, db = _learn(ds_, drift_gain, n, db, since * cfg.ts >= cfg.drift_baseline_s)
        drifted = math.isfinite(db) and math.isfinite(drift_gain) and drift_gain > cfg.drift_factor * db
    # CAN w2 lost
    valid = np.asarray(sig["w2_valid"], float) > 0.5
    moving = np.abs(np.nan_to_num(w1)) > cfg.w2_min_speed_rad_s
    inv = ~valid & moving
    run = st.invalid_run
    for v in inv:  # short arrays (one period)
        run = run + 1 if v else 0
    if run >= cfg.w2_lost_ticks:
        faults.add("w2_lost")
    # frozen sensors: a value held exactly while the other speed runs away from it (a held
    # value alone is no fault: a quantised speed holds at a steady speed)
    w2 = np.asarray(sig["w2_meas_rad_s"], float)
    w2_last, w2_run = _run(np.where(valid, w2, np.nan), st.w2_last, st.w2_run)
    # w1 averaged over the whole held run of w2 (a shaft oscillation averages out, a vehicle
    # that keeps accelerating away from a frozen w2 does not)
    w1f = np.where(fin, w1, 0.0)
    if w2_run <= n:
        w1_run_sum, w1_run_n = float(np.sum(w1f[n - w2_run :])), int(np.sum(fin[n - w2_run :]))
    else:
        w1_run_sum, w1_run_n = st.w1_during_w2_run[0] + float(np.sum(w1f)), st.w1_during_w2_run[1] + int(np.sum(fin))
    w1_mean = w1_run_sum / w1_run_n if w1_run_n else math.nan
    slip = abs(w1_mean - w2_last)
    if w2_run >= cfg.w2_stuck_ticks and math.isfinite(w2_last) and slip > cfg.plausible_slip_rad_s and \
            slip * w2_run * cfg.ts > cfg.max_twist_rad:  # fmt: skip
        faults.add("w2_stuck")
    w1_last, w1_run = _run(w1, st.w1_last, st.w1_run)
    w2_ok = w2[valid & np.isfinite(w2)]
    if w1_run >= cfg.w1_stuck_ticks and w2_ok.size and abs(w1_last - float(np.mean(w2_ok))) > cfg.plausible_slip_rad_s:
        faults.add("w1_stuck")
    Tgh = np.asarray(sig["T_gear_hat_Nm"], float)
    if cfg.J1_kgm2 is not None and w1_run >= cfg.w1_stuck_ticks:
        # the net torque on J1 over the run's ticks of this period would move w1 by this much
        m = min(w1_run, n)
        dw = abs(float(np.nansum(Tm[n - m :] - Tgh[n - m :]))) * cfg.ts / cfg.J1_kgm2
        if dw > 3.0 * max(cfg.w1_quantum_rad_s, 0.05):
            faults.add("w1_stuck")
    # the T_mot estimate frozen while the torque reference is far from it
    tm_last, tm_run = _run(Tm, st.tm_last, st.tm_run)
    Tref = np.asarray(sig["T_ref_Nm"], float) if "T_ref_Nm" in sig else None
    if Tref is not None and tm_run >= cfg.T_mot_stuck_ticks and n and \
            float(np.nanmean(np.abs(Tref - tm_last))) > cfg.T_mot_stuck_Nm:  # fmt: skip
        faults.add("T_mot_stuck")
    # observer divergence
    if c[1] > st.counters[1] or not np.all(np.isfinite(Tgh)) or float(np.max(np.abs(np.nan_to_num(Tgh)))) > cfg.max_gear_torque_Nm:
        faults.add("observer_divergence")
    sat_share = (c[2] - st.counters[2]) / max(n, 1)
    degraded = (math.isfinite(baseline) and math.isfinite(gain) and gain > cfg.degraded_factor * baseline) or \
        sat_share > cfg.max_saturated_share  # fmt: skip
    switch_ok = bool(n and abs(Td[-1]) < cfg.switch_torque_Nm and abs(np.nan_to_num(Tgh[-1])) > cfg.gap_torque_Nm)
    new = replace(st, zi=zi, zi_d=zi_d, energy=energy, excitation=exc, gain_sum=(gs, gw), baseline=baseline, since_reset=since, invalid_run=run, w1_last=w1_last,
                  w1_run=w1_run, w2_last=w2_last, w2_run=w2_run, tm_last=tm_last, tm_run=tm_run, counters=c,
                  zi_e=zi_e, zi_dw=zi_dw, innovation_energy=ie, excitation_wide=exw, drift_sum=ds_, drift_baseline=db,
                  recent_gain=recent, w1_during_w2_run=(w1_run_sum, w1_run_n))  # fmt: skip
    return new, Observation(frozenset(faults), bool(degraded), gain, switch_ok, reference_gain=baseline,
                            drifted=bool(drifted), model_error_gain=drift_gain, recent_gain=recent)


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
