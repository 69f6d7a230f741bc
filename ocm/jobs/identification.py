"""``ocm identify``: identification from a recorded data file with an experiment config."""

from __future__ import annotations

import json
from pathlib import Path

from cognitive.identify import DEFAULT_ESTIMATE, Record, identify
from ocm import loop as lp
from ocm.config import ExperimentConfig
from ocm.report.figures import plot_identification
from ocm.store.tables import read_table, read_table_metadata

__all__ = ["identify_file", "simulated_record"]


def identify_file(data: Path, cfg: ExperimentConfig, out: Path, *, estimate=DEFAULT_ESTIMATE,
                  horizon_s: float = 0.2, figure: bool = True) -> dict:
    """Identify from ``data`` (Parquet or CSV, the columns of :meth:`Record.from_columns`);
    the config's ``[nominal]`` gives J1, the motor loop and the initial guesses, ``[sensors]``
    the CAN delay and the quantisation. Writes ``out/identification.json`` and
    ``out/figures/identification_fit.png``; returns the JSON object.

    Without a ``T_load_Nm`` column the load is estimated as a constant per segment (as on board).

    A record imported from a vehicle log (``ocm import``, :mod:`ocm.jobs.canlog`) brings its
    frame arrivals (the fit compares each frame once, at its arrival) and the wheel speed's
    resolution, which replaces ``[sensors] w2_quantisation_rad_s``, and each wheel-speed frame's
    lateness against its sender's schedule (``w2_late_samples``: the frame is compared with the
    model at the tick it was sampled; the summary under ``from_import.w2_frame_ages``); what the
    log cannot show, the transport delay before the receive timestamp, is ``[sensors]
    w2_delay_samples``."""
    cols = read_table(data)
    rec = Record.from_columns(cols, cfg.timing.sample_time_s)
    load = "measured" if rec.T_load is not None else "unknown"
    sensors, taken = cfg.sensors, {}
    meta = read_table_metadata(data).get("ocm.import")
    if meta is not None:
        w2 = json.loads(meta)["signals"]["w2_rad_s"]
        sensors = sensors.model_copy(update={"w2_quantisation_rad_s": float(w2["resolution"])})
        # (w2_frame_ages: the import's lateness summary; None for an import of a version before it)
        taken = {"w2_quantisation_rad_s": float(w2["resolution"]), "w2_frame_period_s": w2["period_s"],
                 "w2_jitter_s": w2["jitter_s"], "w2_delay_samples (config)": sensors.w2_delay_samples,
                 "w2_frame_ages": w2.get("lateness")}  # fmt: skip
    res = identify(rec, cfg.nominal_plant, sensors, cfg.timing, estimate=tuple(estimate), horizon_s=horizon_s,
                   load=load)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"data": str(data), "input": rec.input_kind, "load": load, "n_ticks": rec.n} | res.as_dict()
    if taken:
        doc["from_import"] = taken
    (out / "identification.json").write_text(json.dumps(doc, indent=2))
    if figure:
        (out / "figures").mkdir(exist_ok=True)
        plot_identification(res, rec.ts, out / "figures" / "identification_fit.png")
    return doc


def simulated_record(plant, sensors, timing, drive, *, seed: int = 0, input_kind: str = "T_ref",
                     with_load: bool = True) -> dict:
    """The columns a recorder in the vehicle would write during ``drive`` without damping
    control: ``t_s``, ``T_ref_Nm`` (or the T_mot estimate as ``T_mot_Nm``), the measured
    ``w1_rad_s``, the CAN value as ``w2_rad_s`` with ``w2_valid``, and, ``with_load``, the
    measuring wheels' ``T_load_Nm`` (a test drive; on board there is none)."""
    if input_kind not in ("T_ref", "T_mot"):
        raise ValueError(f"input_kind must be 'T_ref' or 'T_mot', got {input_kind!r}")
    names = ("T_ref_Nm", "T_mot_est_Nm", "w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "T_load_meas_Nm")
    res = lp.simulate(lp.make_closed_loop(plant, sensors, timing, drive, None, seed=seed), record=names)
    s = {k: v[:, 0] for k, v in res.signals.items()}
    cols = {"t_s": res.t_s, "w1_rad_s": s["w1_meas_rad_s"], "w2_rad_s": s["w2_meas_rad_s"], "w2_valid": s["w2_valid"]}
    cols[f"{input_kind}_Nm"] = s["T_ref_Nm"] if input_kind == "T_ref" else s["T_mot_est_Nm"]
    if with_load:
        cols["T_load_Nm"] = s["T_load_meas_Nm"]
    return cols
