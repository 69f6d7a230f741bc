"""The results folder of a run, and its HTML report (rebuilt from the folder alone by
``ocm report DIR``).

Layout: ``config.json`` (the resolved config), ``summary.json`` (per scenario the KPIs,
keyed by scenario name), ``timeseries/<scenario>.parquet`` (the run with the OCM),
``timeseries/uncontrolled/<scenario>.parquet`` and, in adaptive mode,
``timeseries/fixed/<scenario>.parquet``, ``events.parquet`` (supervisor transitions, faults,
re-identifications, ignored proposals), ``paramsets/<id>.json``, ``identification.json``,
``figures/*.png``, ``report.html``.
"""

from __future__ import annotations

import html
import json
import math
import os
import tempfile
from pathlib import Path

from ocm.records import write_table

__all__ = ["write_results", "write_report", "ReportError", "EVENT_COLUMNS"]

EVENT_COLUMNS = ("scenario", "t_s", "tick", "kind", "src", "dst", "reason", "active_id", "candidate_id")


class ReportError(ValueError):
    """A folder that is not a results folder (the message says what is missing)."""


def write_atomic(path: Path, data: bytes) -> None:
    """Write atomically and durably: a temporary file in the same folder, flushed to disk,
    renamed over ``path``, the rename flushed too. A reader sees the old file or the new one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:  # the rename itself to disk
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _write_text(path: Path, text: str) -> None:
    write_atomic(path, text.encode())


def config_bytes(cfg) -> bytes:
    """The resolved config of a long run as ``config.json`` holds it (sorted keys: the bytes
    a resume compares)."""
    return json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True).encode()


def write_events(path: Path, events: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {c: [e[c] for e in events] for c in EVENT_COLUMNS}
    schema = pa.schema([(c, pa.float64() if c == "t_s" else pa.int64() if c == "tick" else pa.string()) for c in EVENT_COLUMNS])
    pq.write_table(pa.table(cols, schema=schema), path)


def read_events(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def write_results(res, out: Path, ident_doc: dict | None, figures: bool = True) -> None:
    """Write :class:`ocm.experiment.Results` into ``out`` (created if needed)."""
    out = Path(out)
    for sub in ("timeseries", "timeseries/uncontrolled", "paramsets", "figures"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    cfg = res.config
    _write_text(out / "config.json", json.dumps(cfg.model_dump(mode="json"), indent=2))
    for ps in res.parameter_sets.values():
        _write_text(out / "paramsets" / f"{ps.id}.json", ps.model_dump_json(indent=2))
    if ident_doc is not None:
        _write_text(out / "identification.json", json.dumps(ident_doc, indent=2))
    for name, sr in res.scenarios.items():
        write_table(out / "timeseries" / f"{name}.parquet", sr.signals)
        write_table(out / "timeseries" / "uncontrolled" / f"{name}.parquet", sr.uncontrolled)
        if sr.fixed is not None:
            (out / "timeseries" / "fixed").mkdir(exist_ok=True)
            write_table(out / "timeseries" / "fixed" / f"{name}.parquet", sr.fixed)
    write_events(out / "events.parquet", res.events)
    if figures:
        _figures(res, out / "figures")
    _write_text(out / "summary.json", json.dumps(res.summary, indent=2))
    write_report(out)


def _figures(res, fig: Path) -> None:
    from cognitive import design as ds
    from ocm.figures import plot_bode, plot_identification, plot_root_locus, plot_spectrum, plot_supervision, plot_time_series

    cfg = res.config
    ts = cfg.timing.sample_time_s
    if res.identification is not None:
        plot_identification(res.identification, ts, fig / "identification_fit.png")
    ps0 = res.parameter_sets[res.summary["initial_set"]]
    if res.design_report is not None:
        nominal = ds.NominalPlant(**res.summary["design_model"])
        plot_root_locus(nominal.linear(ts), ps0, fig / "root_locus.png")
        plants = {"design model": nominal} | {f"corner {i}": q for i, q in enumerate(ds.uncertainty_corners(nominal))}
        plot_bode(plants, ps0, fig / "bode.png")
    if getattr(res, "pareto", None) is not None:
        from ocm.figures import plot_pareto

        plot_pareto(res.pareto, fig / "pareto_front.png", getattr(res, "pareto_used", None))
    for name, sr in res.scenarios.items():
        f0 = res.summary["scenarios"][name]["kpis"].get("f0_hz") or res.summary["first_mode_hz"]
        plot_time_series(sr.uncontrolled, sr.signals, fig / f"time_series_{name}.png", f"scenario {name}")
        plot_spectrum(sr.uncontrolled, sr.signals, ts, f0, fig / f"spectrum_{name}.png")
        if sr.run is not None and cfg.ocm.mode != "off":
            plot_supervision(sr.signals, sr.run.transitions, ts, fig / f"supervision_{name}.png", sr.fixed,
                             f"scenario {name}: supervisor mode, shaft torque, T_ctrl")  # fmt: skip


# ---------------------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------------------

_CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}
th{background:#f3f3f3;text-align:left}td.n{text-align:right;font-family:monospace}img{max-width:100%;margin:0.5em 0}
h2{border-bottom:1px solid #ddd;padding-bottom:3px}code{background:#f5f5f5;padding:1px 4px}"""

KPI_ROWS = ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "settling_time_s",
            "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm", "f0_hz")  # fmt: skip


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _table(rows: list[list], head: list[str]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td class='n'>{_fmt(c)}</td>" if isinstance(c, (int, float)) or c is None
                                    else f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)  # fmt: skip
    return f"<table><tr>{h}</tr>{body}</table>"


def _img(fig: Path, name: str, caption: str) -> str:
    if not (fig / name).is_file():
        return ""
    return f"<figure><img src='figures/{html.escape(name)}' alt='{html.escape(caption)}'><figcaption>{html.escape(caption)}</figcaption></figure>"


def write_report(out: Path) -> Path:
    """Build ``out/report.html`` from the folder's summary.json, config.json, events.parquet,
    identification.json and figures. A life's folder (``manifest.json``): from its committed
    epochs (a run still going or killed gets the report of what it has); a fleet's
    (``fleet.json``): from its summary and its runs' epoch tables."""
    out = Path(out)
    if (out / "manifest.json").is_file() or (out / "fleet.json").is_file():
        return _report_long_run(out)
    need = [n for n in ("summary.json", "config.json") if not (out / n).is_file()]
    if need:
        raise ReportError(f"{out} is not a results folder of `ocm run`: missing {', '.join(need)}")
    try:
        summary = json.loads((out / "summary.json").read_text())
        config = json.loads((out / "config.json").read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{out}: summary.json or config.json is not valid JSON: {e}") from None
    events = read_events(out / "events.parquet") if (out / "events.parquet").is_file() else []
    fig = out / "figures"
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>OCM run: {html.escape(out.name)}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>OCM run <code>{html.escape(out.name)}</code></h1>",
             f"<p>mode <b>{html.escape(summary['mode'])}</b>, design method <code>{html.escape(summary['design'])}</code>, "
             f"first mode of the design model {summary['first_mode_hz']:.3f} Hz, initial parameter set "
             f"<code>{html.escape(summary['initial_set'])}</code>.</p>"]  # fmt: skip
    # KPI table, one column per scenario (and per fixed / adaptive)
    sc = summary["scenarios"]
    cols, data = [], []
    for name, e in sc.items():
        cols.append(name + (" (OCM)" if "kpis_fixed" in e else ""))
        data.append(e["kpis"])
        if "kpis_fixed" in e:
            cols.append(f"{name} (fixed)")
            data.append(e["kpis_fixed"])
    rows = [[k] + [d.get(k) for d in data] for k in KPI_ROWS if any(k in d for d in data)]
    parts += ["<h2>KPIs per scenario</h2>", "<p>Against the same drive without control (same driver input, noise and drift).</p>",
              _table(rows, ["KPI"] + cols)]  # fmt: skip
    rows = []
    for n, e in sc.items():
        for label, key in ((n, "final_truth"), (f"{n} (fixed)", "final_truth_fixed")):
            t = e.get(key)
            if t:
                rows.append([label, t.get("parameter_set"), t.get("closed_loop_damping_ratio"), t.get("modulus_margin"),
                             t.get("tip_in_settling_time_s"), t.get("tip_in_settling_time_uncontrolled_s")])  # fmt: skip
    if rows:
        parts += ["<h2>At the end of each scenario</h2>", "<p>The set active at the end on the drive train as it is "
                  "then (after any drift): the linearised loop's drive-train damping ratio and modulus margin, and the "
                  "settling time after a clean tip-in.</p>",
                  _table(rows, ["scenario", "set", "damping ratio", "modulus margin", "tip-in settling [s]",
                                "uncontrolled [s]"])]  # fmt: skip
    after = {n: e["after_last_switch"] for n, e in sc.items() if "after_last_switch" in e}
    if after:
        rows = []
        for n, a in after.items():
            for k in ("peak_reduction_db", "settling_time_s", "max_abs_T_ctrl_Nm"):
                rows.append([n, a["from_s"], k, a["adaptive"].get(k), a["fixed"].get(k)])
        parts += ["<h2>After the last switch</h2>", "<p>The OCM's re-designed set against the first design kept fixed, "
                  "from the switch to the end of the drive.</p>", _table(rows, ["scenario", "from [s]", "KPI", "OCM", "fixed"])]  # fmt: skip
    rows = [[n, e["supervision"]["final_mode"], e["supervision"]["final_set"], e["supervision"]["switches"],
             e["supervision"]["fallbacks"], e["supervision"]["rollbacks"], e["supervision"]["rejected"],
             e["supervision"]["reidentification_requests_s"]] for n, e in sc.items()]  # fmt: skip
    parts += ["<h2>Supervision</h2>", _table(rows, ["scenario", "final mode", "final set", "switches", "fallbacks",
                                                    "rollbacks", "rejected", "re-identification requests [s]"])]  # fmt: skip
    jobs = [[n, j.get("requested_s"), j.get("window_done_s"), j.get("proposed_s"), j.get("candidate"), j.get("outcome"),
             j.get("identified")] for n, e in sc.items() for j in e["supervision"]["jobs"]]  # fmt: skip
    if jobs:
        parts += ["<h3>Cognitive jobs</h3>", _table(jobs, ["scenario", "requested [s]", "window done [s]", "proposed [s]",
                                                          "candidate", "outcome", "identified"])]  # fmt: skip
    fr = summary.get("fault_report")
    if fr:
        rows = [[n, f["fault"], f["time_s"], f["duration_s"], f["fallback_latency_ms"], f["recovered"], f["T_ctrl_finite"],
                 f["T_ctrl_in_envelope"], f["max_abs_T_ctrl_Nm"]] for n, e in sc.items() for f in e.get("faults", ())]  # fmt: skip
        parts += ["<h2>Fault report</h2>",
                  f"<p>{fr['n_faults']} faults of {len(fr['kinds'])} kinds; detected (FALLBACK) {fr['detected']}, "
                  f"{fr['within_20_ms']} of them within 20 ms, the slowest after {_fmt(fr['max_fallback_latency_ms'])} ms; "
                  f"recovered {fr['recovered']}; T_ctrl always finite: <b>{fr['T_ctrl_always_finite']}</b>, always inside the "
                  f"envelope: <b>{fr['T_ctrl_always_in_envelope']}</b>. Not detected: {_fmt(fr['not_detected']) or 'none'}.</p>",
                  _table(rows, ["scenario", "fault", "at [s]", "for [s]", "FALLBACK after [ms]", "recovered",
                                "T_ctrl finite", "T_ctrl in envelope", "max |T_ctrl| [Nm]"])]  # fmt: skip
    for n in sc:
        parts.append(_img(fig, f"supervision_{n}.png", f"{n}: supervisor mode, shaft torque and T_ctrl"))
    if "identification" in summary:
        idn = summary["identification"]
        rows = [[k, v, idn["std_errors"].get(k)] for k, v in idn["params"].items()]
        parts += ["<h2>Identification (test drive)</h2>", _table(rows, ["parameter", "estimate", "std error"]),
                  f"<p>fit {_fmt(idn['fit_percent'])} %; {html.escape(str(idn['identifiable']))}</p>",
                  _img(fig, "identification_fit.png", "measured and identified model (seed Fig. 3)")]  # fmt: skip
    if "pareto" in summary:
        pa = summary["pareto"]
        rows = [[pa["sets"][i], pa["settings"][i].get("min_modulus_margin"), pa["settings"][i].get("zeta_ref")]
                + list(pa["F"][i]) + ["front" if i in pa["front"] else "", "chosen" if i == pa["chosen"] else ""]
                for i in range(len(pa["sets"]))]  # fmt: skip
        parts += ["<h2>Multi-objective design</h2>",
                  f"<p>Target vector: {_fmt(pa['target'])} (weights of the objectives scaled over the front).</p>",
                  _table(rows, ["set", "modulus margin held", "reference damping"] + pa["objectives"] + ["", ""])]  # fmt: skip
        if pa.get("design_used_objectives"):
            parts.append(_table([[pa["design_used"]] + list(pa["design_used_objectives"])],
                                ["design used (not of the set)"] + pa["objectives"]))  # fmt: skip
    if "design_report" in summary:
        dr = summary["design_report"]
        keys = ("drive_train_damping", "drive_train_frequency_hz", "min_damping_1_40_hz", "modulus_margin", "gain_margin",
                "phase_margin_deg", "max_abs_pole")  # fmt: skip
        rows = [[p] + [dr[k][i] if i < len(dr.get(k) or ()) else None for k in keys] for i, p in enumerate(dr["plants"])]
        parts += ["<h2>Design report (initial set)</h2>",
                  f"<p>G_c(1) = {_fmt(dr['Gc_at_1'])}; observer spectral radius {_fmt(dr['observer_spectral_radius'])}</p>",
                  _table(rows, ["plant"] + list(keys)),
                  _img(fig, "root_locus.png", "root locus of the damping loop (seed Fig. 5)"),
                  _img(fig, "pareto_front.png", "the designs' objectives, the Pareto front and the target vector's choice"),
                  _img(fig, "bode.png", "loop transfer with margins")]  # fmt: skip
    parts.append("<h2>Time series and spectra</h2>")
    for n in sc:
        parts.append(_img(fig, f"time_series_{n}.png", f"{n}: speeds and torques without and with control (seed Fig. 6/7)"))
        parts.append(_img(fig, f"spectrum_{n}.png", f"{n}: spectrum of the shaft torque (seed Fig. 8)"))
    if events:
        rows = [[e["scenario"], e["t_s"], e["kind"], e["src"], e["dst"], e["reason"], e["active_id"], e["candidate_id"]]
                for e in events]  # fmt: skip
        parts += ["<h2>Events</h2>", _table(rows, ["scenario", "t [s]", "kind", "from", "to", "reason", "active", "candidate"])]
    parts += ["<h2>Configuration</h2>", f"<pre>{html.escape(json.dumps(config, indent=2))}</pre>", "</body></html>"]
    path = out / "report.html"
    _write_text(path, "\n".join(p for p in parts if p))
    return path



_LIFE_ROWS = (("peak_reduction_start_db", "peak reduction, start of life [dB]"),
              ("peak_reduction_end_db", "peak reduction, end of life [dB]"),
              ("peak_reduction_kept", "share of the start-of-life peak reduction kept"),
              ("residual_oscillation_start_Nm", "residual oscillation, start [Nm RMS]"),
              ("residual_oscillation_end_Nm", "residual oscillation, end [Nm RMS]"),
              ("settling_end_s", "settling after tip-ins, end [s]"), ("damage_total", "shaft fatigue damage (Miner)"),
              ("switches", "switches"), ("rollbacks", "rollbacks"), ("fallbacks", "fallbacks"),
              ("reidentifications", "re-identifications"), ("final_set", "set at the end"))  # fmt: skip


def write_life_report(out: Path, cfg, summary: dict, epochs: dict) -> Path:
    """Figures of a life (true and identified parameters, KPIs per mode, damage) and its
    report.html."""
    from ocm.figures import plot_life_damage, plot_life_kpis, plot_life_parameters

    out = Path(out)
    fig = out / "figures"
    fig.mkdir(exist_ok=True)
    modes = list(cfg.aging.modes)
    plot_life_parameters(epochs, modes, fig / "life_parameters.png")
    plot_life_kpis(epochs, modes, fig / "life_kpis.png")
    plot_life_damage(epochs, modes, fig / "life_damage.png")
    m = summary["modes"]
    rows = [[label] + [m[x].get(k) for x in modes] for k, label in _LIFE_ROWS]
    dt = summary.get("drive_train", {})
    dt_rows = [[k, v["start"], v["end"]] for k, v in dt.items()]
    ag = cfg.aging
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>OCM life: {html.escape(out.name)}</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>Vehicle life <code>{html.escape(out.name)}</code></h1>",
             f"<p>{ag.years:g} years, {ag.km:,.0f} km in {ag.epochs} epochs; each epoch drives the scenario "
             f"<code>{html.escape(cfg.scenario[0].name)}</code> ({cfg.scenario[0].duration_s:g} s at 1/{cfg.timing.sample_time_s:g} Hz) "
             f"on the drive train as it has aged, in the modes {', '.join(modes)}. Epoch tables: "
             "<code>epochs/*.parquet</code>; decimated time series: <code>timeseries.zarr</code>.</p>",
             "<h2>Over the life, per mode</h2>", _table(rows, ["KPI"] + modes),
             "<h2>The drive train</h2>", _table(dt_rows, ["parameter", "start of life", "end of life"]),
             _img(fig, "life_parameters.png", "true and identified parameters over the life"),
             _img(fig, "life_kpis.png", "KPIs over the life for the modes"),
             _img(fig, "life_damage.png", "accumulated fatigue damage of the shaft"), "</body></html>"]  # fmt: skip
    _write_text(out / "report.html", "\n".join(parts))
    return out / "report.html"


def _report_long_run(out: Path) -> Path:
    from ocm.config import ExperimentConfig

    try:
        cfg = ExperimentConfig.model_validate_json((out / "config.json").read_bytes())
    except (OSError, ValueError) as e:
        raise ReportError(f"{out}: config.json cannot be read as this version's configuration: {e}") from None
    if (out / "fleet.json").is_file():
        from ocm.fleet import Run, _fleet_report

        try:
            summary = json.loads((out / "summary.json").read_text())
            runs = [Run(r["id"], ExperimentConfig.model_validate_json((out / "runs" / r["id"] / "config.json").read_bytes()),
                        {k: v for k, v in r.items() if k != "id"}) for r in json.loads((out / "fleet.json").read_text())]  # fmt: skip
        except (OSError, ValueError) as e:
            raise ReportError(f"{out}: the fleet's summary or a run's config cannot be read ({e}); "
                              "complete it with ocm run --resume") from None  # fmt: skip
        _fleet_report(out, runs, summary)
        return out / "report.html"
    from ocm.life import ResumeError, life_summary, read_epochs

    try:
        epochs = read_epochs(out)
    except ResumeError as e:
        raise ReportError(str(e)) from None
    if not epochs["epoch"].size:
        raise ReportError(f"{out}: no epoch committed yet")
    return write_life_report(out, cfg, life_summary(cfg, epochs), epochs)
