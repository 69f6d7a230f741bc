"""``ocm identify``: identification from a recorded data file with an experiment config."""

from __future__ import annotations

import json
from pathlib import Path

from cognitive.identify import DEFAULT_ESTIMATE, Record, identify
from ocm.config import ExperimentConfig
from ocm.records import read_table

__all__ = ["identify_file"]


def identify_file(data: Path, cfg: ExperimentConfig, out: Path, *, estimate=DEFAULT_ESTIMATE,
                  horizon_s: float = 0.2, figure: bool = True) -> dict:
    """Identify from ``data`` (Parquet or CSV, the columns of :meth:`Record.from_columns`);
    the config's ``[nominal]`` gives J1, the motor loop and the initial guesses, ``[sensors]``
    the CAN delay and the quantisation. Writes ``out/identification.json`` and
    ``out/figures/identification_fit.png``; returns the JSON object.

    Without a ``T_load_Nm`` column the load is estimated as a constant per segment (as on board)."""
    cols = read_table(data)
    rec = Record.from_columns(cols, cfg.timing.sample_time_s)
    load = "measured" if rec.T_load is not None else "unknown"
    res = identify(rec, cfg.nominal_plant, cfg.sensors, cfg.timing, estimate=tuple(estimate), horizon_s=horizon_s,
                   load=load)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"data": str(data), "input": rec.input_kind, "load": load, "n_ticks": rec.n} | res.as_dict()
    (out / "identification.json").write_text(json.dumps(doc, indent=2))
    if figure:
        from ocm.figures import plot_identification

        (out / "figures").mkdir(exist_ok=True)
        plot_identification(res, rec.ts, out / "figures" / "identification_fit.png")
    return doc
