"""KPIs over a vehicle's life: the shaft's fatigue damage, the oscillation left in the first
mode's band, the clean tip-in probe of each epoch (settling and the damping ratio it
corresponds to), each mode's loss against the oracle, and the life's summary per mode from its
epoch tables."""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.signal import butter, sosfiltfilt

from ocm.config import ExperimentConfig
from ocm.evaluate.kpi import SETTLING_LEVEL, band_of, run_settling_times
from ocm.evaluate.paper import drive_signals, tip_in_drive
from sim.analysis import miner_sum
from sim.plant import effective_J2

__all__ = ["fatigue_damage", "band_rms", "tip_in_probe", "equivalent_damping_ratio", "SETTLING_LEVEL", "PROBE_RAMP_S", "life_summary"]

#: the ramp of the probe's tip-in
PROBE_RAMP_S = 0.04


def fatigue_damage(T_gear: np.ndarray, fatigue, repetitions: float = 1.0) -> float:
    """Miner's sum over the rainflow cycles of ``T_gear`` (:func:`sim.analysis.miner_sum`, on
    the signal's turning points) with the Basquin S-N curve of ``fatigue``
    (:class:`ocm.config.FatigueConfig`), times ``repetitions``."""
    x = np.asarray(T_gear, dtype=float)
    if x.size < 3:
        return 0.0
    d = np.diff(x)
    keep = np.flatnonzero(d != 0.0)  # plateaus go; the turning points are where the slope changes sign
    if keep.size < 2:
        return 0.0
    s = np.sign(d[keep])
    turn = keep[1:][s[1:] != s[:-1]]
    pts = np.concatenate(([x[0]], x[turn], [x[-1]]))
    m, S, N = fatigue.sn_exponent, fatigue.reference_amplitude_Nm, fatigue.reference_cycles
    return miner_sum(pts, m) * (0.5 / S) ** m / N * repetitions  # amplitude = range / 2


def band_rms(T_gear: np.ndarray, ts: float, f0: float) -> float:
    """RMS of T_gear band-passed over the first mode's band (f0/sqrt 2 .. f0 sqrt 2): the oscillation left."""
    y = sosfiltfilt(_band_sos(float(ts), float(f0)), np.asarray(T_gear, float) - float(np.mean(T_gear)))
    return float(np.sqrt(np.mean(y * y)))


@functools.lru_cache(maxsize=64)
def _band_sos(ts: float, f0: float) -> np.ndarray:
    """The band-pass of :func:`band_rms`, designed once per (ts, f0): an epoch's modes share it."""
    lo, hi = band_of(f0)
    return butter(2, [lo, min(hi, 0.45 / ts)], btype="band", fs=1.0 / ts, output="sos")


def tip_in_probe(plant, sensors, timing, sets: dict, f0_hz: float, seed: int = 0) -> dict[str, float]:
    """The settling time after one clean tip-in (:func:`ocm.evaluate.paper.tip_in_drive`: 60 Nm
    at 0.5 s, no uneven pedal) on ``plant`` with each set of ``sets`` (name -> ParameterSet;
    a set with id ``off`` and the name ``off``: without control), the same noise for all. A
    drive that does not settle within the probe reads the time from the step to two periods
    before the probe's end (about 3.5 s): long, not missing."""
    drive = tip_in_drive(ramp_s=PROBE_RAMP_S)
    ts = timing.sample_time_s
    inertias = (plant.J1_kgm2, effective_J2(plant))
    out: dict[str, float] = {}
    done: dict[str, float] = {}  # by set id: modes with the same set active share a run
    for name, ps in sets.items():
        if ps.id in done:
            out[name] = done[ps.id]
            continue
        sig = drive_signals(plant, sensors, timing, drive, None if ps.id == "off" else ps, ps.observer.delay_samples, seed)
        st = run_settling_times(sig, ts, f0_hz, inertias)
        out[name] = done[ps.id] = float(st.max()) if st.size else math.nan
    return out


def equivalent_damping_ratio(settling_s: float, f0_hz: float, ramp_s: float = PROBE_RAMP_S) -> float:
    """The damping ratio of a mode at ``f0_hz`` whose envelope ``exp(-zeta 2 pi f0 t)`` falls
    from its first peak to :data:`SETTLING_LEVEL` of it in the probe's ``settling_s``: the
    settling counts from the step's start, the decay from the first peak, a quarter period
    after the ramp, so ``zeta = ln(1 / level) / (2 pi f0 (settling - ramp - 1 / (4 f0)))``, at
    most 1 (a measure of the damping the driver feels; the settling time says the same in
    seconds)."""
    if not (math.isfinite(settling_s) and settling_s > 0.0 and f0_hz > 0.0):
        return math.nan
    decay = settling_s - ramp_s - 0.25 / f0_hz
    if decay <= 0.0:
        return 1.0
    return min(1.0, math.log(1.0 / SETTLING_LEVEL) / (2.0 * math.pi * f0_hz * decay))


def life_summary(cfg: ExperimentConfig, ep: dict[str, np.ndarray]) -> dict:
    """Per mode over the life: peak reduction at the start and the end (mean over the first and
    the last tenth of the epochs) and the share kept, the residual oscillation, the probe's
    settling and damping ratio, the loss against the oracle (at the end and over the life), damage, switches,
    fallbacks, re-identifications, the oracle's designs; the drive train at the start and the
    end; with an oracle beside fixed and adaptive, ``regret``: the adaptive mode's damping ratio
    at the end against the oracle's, and the share of the fixed mode's loss it recovers."""
    out: dict = {"kind": "life", "epochs_committed": int(np.unique(ep["epoch"]).size) if ep["epoch"].size else 0,
                 "epochs": cfg.aging.epochs, "years": cfg.aging.years, "km": cfg.aging.km, "modes": {}}  # fmt: skip
    if not ep["epoch"].size:
        return out
    n = int(ep["epoch"].max()) + 1
    w = max(1, n // 10)
    for mode in cfg.aging.modes:
        sel = ep["mode"] == mode
        e = ep["epoch"][sel]
        def mean_of(col, lo, hi):
            v = ep[col][sel][(e >= lo) & (e < hi)]
            v = v[np.isfinite(v)]
            return float(np.mean(v)) if v.size else None
        start, end = mean_of("peak_reduction_db", 0, w), mean_of("peak_reduction_db", n - w, n)
        out["modes"][mode] = {
            "peak_reduction_start_db": start, "peak_reduction_end_db": end,
            "peak_reduction_kept": end / start if start and end is not None and start > 0 else None,
            "residual_oscillation_start_Nm": mean_of("residual_oscillation_Nm", 0, w),
            "residual_oscillation_end_Nm": mean_of("residual_oscillation_Nm", n - w, n),
            "probe_settling_start_s": mean_of("probe_settling_s", 0, w), "probe_settling_end_s": mean_of("probe_settling_s", n - w, n),
            "damping_ratio_start": mean_of("probe_damping_ratio", 0, w), "damping_ratio_end": mean_of("probe_damping_ratio", n - w, n),
            "loss_end_db": mean_of("loss_peak_reduction_db", n - w, n),
            "loss_end_settling_s": mean_of("loss_probe_settling_s", n - w, n),
            "loss_end_damping_ratio": mean_of("loss_damping_ratio", n - w, n),
            "loss_life_damping_ratio": mean_of("loss_damping_ratio", 0, n),
            "oracle_designs": int(ep["oracle_designs"][sel].sum()),
            "damage_total": float(ep["damage_total"][sel][-1]),
            "switches": int(ep["switches"][sel].sum()), "fallbacks": int(ep["fallbacks"][sel].sum()),
            "rollbacks": int(ep["rollbacks"][sel].sum()), "reidentifications": int(ep["reidentifications"][sel].sum()),
            "final_set": str(ep["active_set"][sel][-1]),
        }  # fmt: skip
    m = out["modes"]
    if {"fixed", "adaptive", "oracle"} <= set(m):
        zo, za, lf = m["oracle"]["damping_ratio_end"], m["adaptive"]["damping_ratio_end"], m["fixed"]["loss_end_damping_ratio"]
        la = m["adaptive"]["loss_end_damping_ratio"]
        out["regret"] = {
            "adaptive_of_oracle_damping_ratio": za / zo if za is not None and zo else None,
            "fixed_of_oracle_damping_ratio": m["fixed"]["damping_ratio_end"] / zo if m["fixed"]["damping_ratio_end"] is not None and zo else None,
            "fixed_loss_recovered": 1.0 - la / lf if la is not None and lf is not None and lf > 0 else None,
        }  # fmt: skip
    first = ep["epoch"] == ep["epoch"].min()
    last = ep["epoch"] == ep["epoch"].max()
    out["drive_train"] = {k: {"start": float(ep[f"true_{k}"][first][0]), "end": float(ep[f"true_{k}"][last][0])}
                          for k in ("stiffness_Nm_per_rad", "backlash_half_width_rad", "damping_Nms_per_rad", "f0_hz")}  # fmt: skip
    return out
