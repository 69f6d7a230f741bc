"""KPIs over a vehicle's life: the shaft's fatigue damage, the oscillation left in the first
mode's band, and the life's summary per mode from its epoch tables."""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from ocm.config import ExperimentConfig
from ocm.evaluate.kpi import band_of
from sim.analysis import miner_sum

__all__ = ["fatigue_damage", "band_rms", "life_summary"]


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
    lo, hi = band_of(f0)
    sos = butter(2, [lo, min(hi, 0.45 / ts)], btype="band", fs=1.0 / ts, output="sos")
    y = sosfiltfilt(sos, np.asarray(T_gear, float) - float(np.mean(T_gear)))
    return float(np.sqrt(np.mean(y * y)))


def life_summary(cfg: ExperimentConfig, ep: dict[str, np.ndarray]) -> dict:
    """Per mode over the life: peak reduction at the start and the end (mean over the first and
    the last tenth of the epochs) and the share kept, the residual oscillation, damage, switches,
    fallbacks, re-identifications; the drive train at the start and the end."""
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
            "settling_end_s": mean_of("settling_time_s", n - w, n),
            "damage_total": float(ep["damage_total"][sel][-1]),
            "switches": int(ep["switches"][sel].sum()), "fallbacks": int(ep["fallbacks"][sel].sum()),
            "rollbacks": int(ep["rollbacks"][sel].sum()), "reidentifications": int(ep["reidentifications"][sel].sum()),
            "final_set": str(ep["active_set"][sel][-1]),
        }  # fmt: skip
    first = ep["epoch"] == ep["epoch"].min()
    last = ep["epoch"] == ep["epoch"].max()
    out["drive_train"] = {k: {"start": float(ep[f"true_{k}"][first][0]), "end": float(ep[f"true_{k}"][last][0])}
                          for k in ("stiffness_Nm_per_rad", "backlash_half_width_rad", "damping_Nms_per_rad", "f0_hz")}  # fmt: skip
    return out
