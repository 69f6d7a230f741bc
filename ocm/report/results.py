"""The report of an experiment's results folder (``ocm run``): its figures and ``report.html``,
rebuilt from the folder alone."""

from __future__ import annotations

import html
import json
from pathlib import Path

from cognitive import design as ds
from ocm.report.figures import (plot_bode, plot_identification, plot_pareto, plot_root_locus, plot_spectrum,
                               plot_supervision, plot_time_series)  # fmt: skip
from ocm.report.html import ReportError, fmt, head, img, table
from ocm.store.events import read_events
from ocm.store.files import write_text

__all__ = ["KPI_ROWS", "results_figures", "results_report"]

KPI_ROWS = ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "out_of_band_excess_level_db",
            "settling_time_s", "settling_time_uncontrolled_s", "stationary_torque_change", "max_abs_T_ctrl_Nm",
            "f0_hz")  # fmt: skip
#: what the report calls them (the summary's keys beside): the scenario's settling time is the
#: longest after any of its tip-ins and tip-outs, with whatever else the drive does then (uneven
#: pedal, zero crossings, braking), not the clean tip-in's of "At the end of each scenario"
KPI_LABELS = {
    "peak_reduction_db": "peak reduction in the band [dB]",
    "peak_reduction_at_f0_db": "reduction at the uncontrolled peak [dB]",
    "out_of_band_excess_db": "rise outside the band, 1 - 40 Hz [dB]",
    "out_of_band_excess_level_db": "its level re the uncontrolled peak [dB]",
    "settling_time_s": "scenario settling: longest after its tip-ins/outs [s]",
    "settling_time_uncontrolled_s": "the same without control [s]",
    "stationary_torque_change": "stationary torque change (relative)",
    "max_abs_T_ctrl_Nm": "largest |T_ctrl| [Nm]",
    "f0_hz": "first mode [Hz]",
}


def results_figures(res, fig: Path) -> None:
    """The figures of an experiment's results (:class:`ocm.jobs.experiment.Results`) into ``fig``."""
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
    if res.pareto is not None:
        plot_pareto(res.pareto, fig / "pareto_front.png", res.pareto_used)
    for name, sr in res.scenarios.items():
        f0 = res.summary["scenarios"][name]["kpis"].get("f0_hz") or res.summary["first_mode_hz"]
        plot_time_series(sr.uncontrolled, sr.signals, fig / f"time_series_{name}.png", f"scenario {name}")
        plot_spectrum(sr.uncontrolled, sr.signals, ts, f0, fig / f"spectrum_{name}.png")
        if sr.run is not None and cfg.ocm.mode != "off":
            plot_supervision(sr.signals, sr.run.transitions, ts, fig / f"supervision_{name}.png", sr.fixed,
                             f"scenario {name}: supervisor mode, shaft torque, T_ctrl")  # fmt: skip


def results_report(out: Path) -> Path:
    """Build ``out/report.html`` of an experiment's folder from its summary.json, config.json,
    events.parquet, identification.json and figures."""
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
    parts = [head(f"OCM run: {out.name}"),
             f"<h1>OCM run <code>{html.escape(out.name)}</code></h1>",
             f"<p>mode <b>{html.escape(summary['mode'])}</b>, design method <code>{html.escape(summary['design'])}</code>, "
             f"first mode of the design model {summary['first_mode_hz']:.3f} Hz, initial parameter set "
             f"<code>{html.escape(summary['initial_set'])}</code>.</p>"]  # fmt: skip
    if summary.get("damping_off"):
        parts.append(f"<p><b>Damping off:</b> {html.escape(summary['damping_off'])}.</p>")
    # KPI table, one column per scenario (and per fixed / adaptive)
    sc = summary["scenarios"]
    cols, data = [], []
    for name, e in sc.items():
        cols.append(name + (" (OCM)" if "kpis_fixed" in e else ""))
        data.append(e["kpis"])
        if "kpis_fixed" in e:
            cols.append(f"{name} (fixed)")
            data.append(e["kpis_fixed"])
    rows = [[f"{KPI_LABELS[k]} ({k})"] + [d.get(k) for d in data] for k in KPI_ROWS if any(k in d for d in data)]
    parts += ["<h2>KPIs per scenario</h2>", "<p>Against the same drive without control (same driver input, noise and drift).</p>",
              table(rows, ["KPI"] + cols)]  # fmt: skip
    rows = []
    for n, e in sc.items():
        for label, key in ((n, "final_truth"), (f"{n} (fixed)", "final_truth_fixed")):
            t = e.get(key)
            if t:
                rows.append([label, t.get("parameter_set"), t.get("closed_loop_damping_ratio"), t.get("modulus_margin"),
                             t.get("tip_in_settling_time_s"), t.get("tip_in_settling_time_uncontrolled_s"),
                             t.get("tip_in_residual_Nm"), t.get("tip_in_residual_uncontrolled_Nm")])  # fmt: skip
    if rows:
        parts += ["<h2>At the end of each scenario</h2>", "<p>The set active at the end on the drive train as it is "
                  "then (after any drift): the linearised loop's drive-train damping ratio and modulus margin, and the "
                  "settling time after a clean tip-in (until its oscillation stays below 5 % of its first peak; the probe's "
                  "length where it never does) with the oscillation left at the probe's end (its last second).</p>",
                  table(rows, ["scenario", "set", "damping ratio", "modulus margin", "clean tip-in settling [s]",
                                "uncontrolled [s]", "left at the end [Nm]", "uncontrolled [Nm]"])]  # fmt: skip
    after = {n: e["after_last_switch"] for n, e in sc.items() if "after_last_switch" in e}
    if after:
        rows = []
        for n, a in after.items():
            for k in ("peak_reduction_db", "settling_time_s", "max_abs_T_ctrl_Nm"):
                rows.append([n, a["from_s"], k, a["adaptive"].get(k), a["fixed"].get(k)])
        parts += ["<h2>After the last switch</h2>", "<p>The OCM's re-designed set against the first design kept fixed, "
                  "from the switch to the end of the drive.</p>", table(rows, ["scenario", "from [s]", "KPI", "OCM", "fixed"])]  # fmt: skip
    rows = [[n, e["supervision"]["final_mode"], e["supervision"]["final_set"], e["supervision"]["switches"],
             e["supervision"]["fallbacks"], e["supervision"]["rollbacks"], e["supervision"]["rejected"],
             e["supervision"]["reidentification_requests_s"]] for n, e in sc.items()]  # fmt: skip
    parts += ["<h2>Supervision</h2>", table(rows, ["scenario", "final mode", "final set", "switches", "fallbacks",
                                                    "rollbacks", "rejected", "re-identification requests [s]"])]  # fmt: skip
    jobs = [[n, j.get("requested_s"), j.get("window_done_s"), j.get("proposed_s"), j.get("candidate"), j.get("outcome"),
             j.get("identified")] for n, e in sc.items() for j in e["supervision"]["jobs"]]  # fmt: skip
    if jobs:
        parts += ["<h3>Cognitive jobs</h3>", table(jobs, ["scenario", "requested [s]", "window done [s]", "proposed [s]",
                                                          "candidate", "outcome", "identified"])]  # fmt: skip
    fr = summary.get("fault_report")
    if fr:
        rows = [[n, f["fault"], f["time_s"], f["duration_s"], f["fallback_latency_ms"], f["recovered"], f["T_ctrl_finite"],
                 f["T_ctrl_in_envelope"], f["max_abs_T_ctrl_Nm"]] for n, e in sc.items() for f in e.get("faults", ())]  # fmt: skip
        parts += ["<h2>Fault report</h2>",
                  f"<p>{fr['n_faults']} faults of {len(fr['kinds'])} kinds; detected (FALLBACK) {fr['detected']}, "
                  f"{fr['within_20_ms']} of them within 20 ms, the slowest after {fmt(fr['max_fallback_latency_ms'])} ms; "
                  f"recovered {fr['recovered']}; T_ctrl always finite: <b>{fr['T_ctrl_always_finite']}</b>, always inside the "
                  f"envelope: <b>{fr['T_ctrl_always_in_envelope']}</b>. Not detected: {fmt(fr['not_detected']) or 'none'}.</p>",
                  table(rows, ["scenario", "fault", "at [s]", "for [s]", "FALLBACK after [ms]", "recovered",
                                "T_ctrl finite", "T_ctrl in envelope", "max |T_ctrl| [Nm]"])]  # fmt: skip
    for n in sc:
        parts.append(img(fig, f"supervision_{n}.png", f"{n}: supervisor mode, shaft torque and T_ctrl"))
    if "identification" in summary:
        idn = summary["identification"]
        rows = [[k, v, idn["std_errors"].get(k)] for k, v in idn["params"].items()]
        parts += ["<h2>Identification (test drive)</h2>", table(rows, ["parameter", "estimate", "std error"]),
                  f"<p>fit {fmt(idn['fit_percent'])} %; {html.escape(str(idn['identifiable']))}</p>",
                  img(fig, "identification_fit.png", "measured and identified model (seed Fig. 3)")]  # fmt: skip
    if "pareto" in summary:
        pa = summary["pareto"]
        rows = [[pa["sets"][i], pa["settings"][i].get("min_modulus_margin"), pa["settings"][i].get("zeta_ref")]
                + list(pa["F"][i]) + ["front" if i in pa["front"] else "", "chosen" if i == pa["chosen"] else ""]
                for i in range(len(pa["sets"]))]  # fmt: skip
        parts += ["<h2>Multi-objective design</h2>",
                  f"<p>Target vector: {fmt(pa['target'])} (weights of the objectives scaled over the front).</p>",
                  table(rows, ["set", "modulus margin held", "reference damping"] + pa["objectives"] + ["", ""])]  # fmt: skip
        if pa.get("design_used_objectives"):
            parts.append(table([[pa["design_used"]] + list(pa["design_used_objectives"])],
                                ["design used (not of the set)"] + pa["objectives"]))  # fmt: skip
    if "design_report" in summary:
        dr = summary["design_report"]
        keys = ("drive_train_damping", "drive_train_frequency_hz", "min_damping_1_40_hz", "modulus_margin", "gain_margin",
                "phase_margin_deg", "max_abs_pole")  # fmt: skip
        rows = [[p] + [dr[k][i] if i < len(dr.get(k) or ()) else None for k in keys] for i, p in enumerate(dr["plants"])]
        dz = dr.get("dead_zone") or {}
        dz_text = (f"; dead-zone condition (stiffness x 0.02 .. 1) {'met' if dz['met'] else 'NOT met'}: band damping "
                   f"{fmt(min(dz['min_damping']))}, radius {fmt(max(dz['radius']))}") if dz else ""  # fmt: skip
        parts += ["<h2>Design report (initial set)</h2>",
                  f"<p>G_c(1) = {fmt(dr['Gc_at_1'])}; observer spectral radius {fmt(dr['observer_spectral_radius'])}"
                  f"{dz_text}</p>",
                  table(rows, ["plant"] + list(keys)),
                  img(fig, "root_locus.png", "root locus of the damping loop (seed Fig. 5)"),
                  img(fig, "pareto_front.png", "the designs' objectives, the Pareto front and the target vector's choice"),
                  img(fig, "bode.png", "loop transfer with margins")]  # fmt: skip
    parts.append("<h2>Time series and spectra</h2>")
    for n in sc:
        parts.append(img(fig, f"time_series_{n}.png", f"{n}: speeds and torques without and with control (seed Fig. 6/7)"))
        parts.append(img(fig, f"spectrum_{n}.png", f"{n}: spectrum of the shaft torque (seed Fig. 8)"))
    if events:
        rows = [[e["scenario"], e["t_s"], e["kind"], e["src"], e["dst"], e["reason"], e["active_id"], e["candidate_id"]]
                for e in events]  # fmt: skip
        parts += ["<h2>Events</h2>", table(rows, ["scenario", "t [s]", "kind", "from", "to", "reason", "active", "candidate"])]
    parts += ["<h2>Configuration</h2>", f"<pre>{html.escape(json.dumps(config, indent=2))}</pre>", "</body></html>"]
    path = out / "report.html"
    write_text(path, "\n".join(p for p in parts if p))
    return path
