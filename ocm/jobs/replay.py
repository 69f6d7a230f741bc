"""``ocm replay``: a parameter set's real-time layer run on recorded signals, open loop, as in
shadow mode. This is how a set is checked on real data before it goes into a vehicle.

The observer and G_c see the record's w1, the CAN w2 with its validity and the T_mot estimate as
the vehicle's controller saw them (held between frames; NaN in a gap is a bad input, as on
board; when the data resumes after a gap the monitor starts again, as at the start of a drive);
the driver's demand is the record's T_ref (or T_mot without one). What the set would
have commanded, T_ctrl, is computed but acts on nothing: the recorded drive train never felt
it. The monitor runs on the same signals every ``period_s``: its faults, the oscillation gain
and the drift verdict of the set's model against the data. The faults that blame the set in the
loop (:data:`reflective.faults.SET_FAULTS`: the envelope at its limit, the mode pumped) are not
judged: open loop, the set closes no loop on the recorded drive train (an undamped car's record
makes the replayed set saturate wherever it oscillates; the record's own oscillation is its own
controller's).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from controller import rt
from controller.params import ParameterSet
from ocm.store.files import ParameterSetFileError, read_parameter_set
from ocm.store.tables import read_table, read_table_metadata, write_table
from reflective.faults import SET_FAULTS
from reflective.monitor import MonitorConfig, monitor_init, monitor_restart, monitor_step

__all__ = ["ReplayError", "replay", "replay_file"]

_NOT_JUDGED = frozenset(SET_FAULTS)  # the faults that blame the set in a loop it closes


class ReplayError(ValueError):
    """A record or parameter set that cannot be replayed; the message names what is wrong."""


def _f0(ps: ParameterSet) -> float:
    o = ps.observer
    return math.sqrt(o.stiffness_Nm_per_rad * (1.0 / o.J1_kgm2 + 1.0 / o.J2_kgm2)) / (2.0 * math.pi)


def replay(cols: dict[str, np.ndarray], ps: ParameterSet, *, period_s: float = 0.1, w1_quantum_rad_s: float = 0.0,
           frame_ticks: dict[str, float] | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict]:  # fmt: skip
    """(per-tick columns, per-period monitor columns, summary) of ``ps`` replayed on ``cols``
    (``t_s``, ``w1_rad_s``, ``w2_rad_s``, ``T_mot_Nm``, optional ``w2_valid``, ``w2_frame``,
    ``T_ref_Nm``, ``w2_age_samples``). ``w2_frame`` (an imported log's, :mod:`ocm.jobs.canlog`) marks the ticks a
    wheel-speed frame arrived; without it every row's w2 is taken as a new value.
    ``w2_age_samples`` (a simulated record's) is the age of the CAN value in ticks: a frame
    that arrived late is compared with the estimate of its age; an imported log's
    ``w2_late_samples`` (how late each frame came against its sender's schedule,
    :func:`ocm.jobs.canlog.frame_lateness`) gives the age as the set's CAN delay plus it
    (without either, or NaN: the set's CAN delay).

    ``frame_ticks``: the frame period in ticks of ``w1_rad_s``, ``w2_rad_s`` and ``T_mot_Nm``
    (an imported log's): the monitor's stuck and lost detections then wait at least three
    frame periods (a value held between frames is not a stuck sensor)."""
    missing = [c for c in ("t_s", "w1_rad_s", "w2_rad_s", "T_mot_Nm") if c not in cols]
    if missing:
        raise ReplayError(f"the record lacks the column(s) {missing}; it has {sorted(cols)}")
    t = np.asarray(cols["t_s"], dtype=np.float64)
    n = t.size
    if n < 2:
        raise ReplayError(f"the record has {n} rows")
    ts = ps.sample_time_s
    step = float(np.median(np.diff(t)))
    if abs(step - ts) > 1e-6 * ts:
        raise ReplayError(f"the record is sampled every {step:g} s, the parameter set runs every {ts:g} s")
    Td = np.asarray(cols.get("T_ref_Nm", cols["T_mot_Nm"]), dtype=np.float64)
    valid = np.asarray(cols.get("w2_valid", np.ones(n)), dtype=np.float64)
    w2 = np.where(valid > 0.5, np.asarray(cols["w2_rad_s"], dtype=np.float64), 0.0)
    new = np.asarray(cols["w2_frame"], dtype=np.float64) if "w2_frame" in cols else np.ones(n)
    N = ps.observer.delay_samples
    if "w2_age_samples" in cols:
        age = np.asarray(cols["w2_age_samples"], dtype=np.float64)
    elif "w2_late_samples" in cols:  # an imported log's: the set's CAN delay plus how late the frame came
        age = N + np.round(np.asarray(cols["w2_late_samples"], dtype=np.float64))
    else:
        age = np.full(n, np.nan)
    U = np.column_stack([cols["w1_rad_s"], w2, valid, new, cols["T_mot_Nm"], np.nan_to_num(Td), age])
    # the delay ring long enough for the latest frame's age (arrivals only; a held value is not compared by age)
    late = age[(new != 0.0) & np.isfinite(age)]
    jitter = int(min(max(late.max() - N, 0.0), 10 * N + 100)) if late.size and N > 0 else 0
    m = max(1, int(round(period_s / ts)))
    t0 = time.perf_counter()
    Y, E, counters = _run_periods(ps, U, m, jitter)
    t_rt = time.perf_counter() - t0
    ticks = (dict(zip(rt.RT_OUTPUTS, Y.T)) | {"t_s": t, "w1_innovation_rad_s": E})
    ticks.pop("T_ref_Nm")  # the driver's demand plus T_ctrl: what the set would have asked the motor for
    ticks["T_ref_would_be_Nm"] = Y[:, 0]
    # the monitor, every period
    mcfg = MonitorConfig(ts=ts, f0_hz=_f0(ps), J1_kgm2=ps.observer.J1_kgm2, w1_quantum_rad_s=w1_quantum_rad_s)
    if frame_ticks:
        wait = {k: int(math.ceil(3.0 * v)) for k, v in frame_ticks.items() if math.isfinite(v)}
        mcfg = replace(mcfg, w1_stuck_ticks=max(mcfg.w1_stuck_ticks, wait.get("w1_rad_s", 0)),
                       w2_stuck_ticks=max(mcfg.w2_stuck_ticks, wait.get("w2_rad_s", 0)),
                       w2_lost_ticks=max(mcfg.w2_lost_ticks, wait.get("w2_rad_s", 0)),
                       T_mot_stuck_ticks=max(mcfg.T_mot_stuck_ticks, wait.get("T_mot_Nm", 0)))  # fmt: skip
    w1 = U[:, 0]
    first = int(np.argmax(np.isfinite(w1))) if np.isfinite(w1).any() else 0
    st = monitor_init(mcfg, float(np.nan_to_num(w1[first])), float(Td[first]) if math.isfinite(Td[first]) else 0.0)
    sig_all = {"w1_meas_rad_s": w1, "w2_meas_rad_s": w2, "w2_valid": valid, "T_mot_est_Nm": U[:, 4],
               "T_driver_Nm": U[:, 5], "T_gear_hat_Nm": Y[:, 2], "w1_innovation_rad_s": E}  # fmt: skip
    if "T_ref_Nm" in cols:  # the command the motor had (not T_driver + T_ctrl: that never reached it)
        sig_all["T_ref_Nm"] = Td
    rows = {"t_s": [], "faults": [], "oscillation_gain": [], "drifted": [], "model_error_gain": [], "degraded": []}
    fault_ticks: dict[str, int] = {}
    t1 = time.perf_counter()
    gap, base = False, dict.fromkeys(rt.COUNTERS, 0.0)
    for p, k in enumerate(range(0, n, m)):
        sig = {name: v[k : k + m] for name, v in sig_all.items()}
        if gap and np.isfinite(sig["w1_meas_rad_s"]).all() and np.isfinite(sig["T_mot_est_Nm"]).all():
            # the data resumes after a gap (a bus-off, a lost buffer): the monitor starts again
            # from the signals' levels, as at the start of a drive (its baselines kept)
            st = monitor_restart(st, float(sig["w1_meas_rad_s"][0]), float(sig["T_driver_Nm"][0]))
            gap, base = False, counters[p - 1]  # the monitor's counter totals restart too
        st, obs = monitor_step(mcfg, st, sig, {c: v - base[c] for c, v in counters[p].items()})
        judged = obs.faults - _NOT_JUDGED  # (open loop: no loop of the set's to judge)
        gap = gap or "nonfinite_input" in judged
        rows["t_s"].append(t[min(k + m, n) - 1])
        rows["faults"].append(";".join(sorted(judged)))
        rows["oscillation_gain"].append(obs.oscillation_gain)
        rows["drifted"].append(float(obs.drifted))
        rows["model_error_gain"].append(obs.model_error_gain)
        rows["degraded"].append(float(obs.degraded))
        for f in judged:
            fault_ticks[f] = fault_ticks.get(f, 0) + min(m, n - k)
    t_mon = time.perf_counter() - t1
    periods = {k: np.asarray(v) if k != "faults" else np.asarray(v, dtype=object) for k, v in rows.items()}
    total = counters[-1]
    Tc = Y[:, 1]
    drifted = periods["drifted"] > 0.5
    summary = {
        "parameter_set": ps.id, "ticks": n, "duration_s": n * ts, "first_mode_hz_of_set": _f0(ps),
        "elapsed_s": {"real_time_layer": t_rt, "monitor": t_mon},
        "times_real_time": n * ts / max(t_rt + t_mon, 1e-12),
        "T_ctrl_rms_Nm": float(np.sqrt(np.mean(Tc**2))), "T_ctrl_max_abs_Nm": float(np.max(np.abs(Tc))),
        "envelope": {k: int(v) for k, v in total.items()},
        "saturated_share": float(total["n_saturated"] / n),
        "faults_s": {f: c * ts for f, c in sorted(fault_ticks.items())},
        "faults_not_judged_open_loop": list(SET_FAULTS),
        "drifted_share": float(np.mean(drifted)) if drifted.size else 0.0,
        "first_drift_s": float(periods["t_s"][np.argmax(drifted)]) if drifted.any() else None,
        "w1_innovation_rms_rad_s": float(np.sqrt(np.nanmean(E[np.isfinite(E)] ** 2))) if np.isfinite(E).any() else None,
    }  # fmt: skip
    return ticks, periods, summary


def _run_periods(ps: ParameterSet, U: np.ndarray, m: int, jitter: int = 0):
    """The real-time layer with ``ps`` on ``U``, compiled, a period of ``m`` ticks per call:
    (outputs, w1 innovations, the counters' totals at the end of each period, which the
    monitor reads). ``jitter``: the ticks a frame may arrive later than the CAN delay."""
    layer = rt.make_realtime(ps, w2_jitter_samples=jitter)
    state = rt.initial_rt_state(layer)
    idx = [rt.RT_SLOT_STATE.index(c) for c in rt.COUNTERS]
    n = U.shape[0]
    Y, E, out = np.empty((n, 3)), np.empty(n), []
    for k in range(0, n, m):
        Y[k : k + m], E[k : k + m] = rt.run(layer, state, U[k : k + m])
        out.append({c: float(state.S[i]) for c, i in zip(rt.COUNTERS, idx)})
    return Y, E, out


def replay_file(record: Path, params: Path, out: Path, *, period_s: float = 0.1, figure: bool = True) -> dict:
    """Replay ``params`` (a parameter-set JSON) on ``record`` (Parquet or CSV; an imported log
    gives the w1 resolution to the monitor); writes ``out/replay.parquet`` (per tick),
    ``out/monitor.parquet`` (per period), ``out/replay.json``, ``out/report.md`` and
    ``out/figures/replay.png``; returns the summary. Nothing is written when an input is bad."""
    try:
        ps = read_parameter_set(params)
    except ParameterSetFileError as e:
        raise ReplayError(str(e)) from None
    cols = read_table(record)
    meta = read_table_metadata(record).get("ocm.import")
    q, frames = 0.0, None
    if meta:
        sigs = json.loads(meta)["signals"]
        q = float(sigs["w1_rad_s"]["resolution"])
        frames = {c: float(v["period_s"]) / ps.sample_time_s for c, v in sigs.items()}
    ticks, periods, summary = replay(cols, ps, period_s=period_s, w1_quantum_rad_s=q, frame_ticks=frames)
    summary = {"record": str(record), "params": str(params)} | summary
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_table(out / "replay.parquet", ticks)
    write_table(out / "monitor.parquet", {k: (v.astype(str) if k == "faults" else v) for k, v in periods.items()})
    (out / "replay.json").write_text(json.dumps(summary, indent=2))
    (out / "report.md").write_text(_report(summary))
    if figure:
        from ocm.report.figures import plot_replay

        (out / "figures").mkdir(exist_ok=True)
        plot_replay(cols, ticks, periods, out / "figures" / "replay.png", title=f"{ps.id} on {Path(record).name}")
    return summary


def _report(s: dict) -> str:
    env = s["envelope"]
    faults = ", ".join(f"{k} {v:.1f} s" for k, v in s["faults_s"].items()) or "none"
    drift = (f"from {s['first_drift_s']:.1f} s, {100 * s['drifted_share']:.0f} % of the periods" if s["first_drift_s"]
             is not None else "never")  # fmt: skip
    return "\n".join([
        f"# Replay of {s['parameter_set']} on {s['record']}", "",
        f"- {s['duration_s']:.1f} s of data ({s['ticks']} ticks), replayed at {s['times_real_time']:.0f}x real time",
        f"- T_ctrl it would have commanded: RMS {s['T_ctrl_rms_Nm']:.2f} Nm, max |T_ctrl| {s['T_ctrl_max_abs_Nm']:.1f} Nm",
        f"- envelope: saturated {env['n_saturated']} ticks ({100 * s['saturated_share']:.2f} %), rate-limited "
        f"{env['n_rate_limited']}, faded {env['n_faded']}, bad input {env['n_bad_input']}, observer restarts {env['n_bad_state']}",
        f"- monitor faults: {faults}",
        f"- the set's model drifted from the data: {drift}",
        f"- w1 innovation RMS: {s['w1_innovation_rms_rad_s']} rad/s", "",
    ])  # fmt: skip
