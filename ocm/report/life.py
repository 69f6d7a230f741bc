"""The report of a life's results folder: its figures and ``report.html``."""

from __future__ import annotations

import html
from pathlib import Path

from ocm.report.figures import plot_life_damage, plot_life_kpis, plot_life_parameters
from ocm.report.html import head, img, table
from ocm.store.files import write_text

__all__ = ["life_report"]

_LIFE_ROWS = (("peak_reduction_start_db", "peak reduction, start of life [dB]"),
              ("peak_reduction_end_db", "peak reduction, end of life [dB]"),
              ("peak_reduction_kept", "share of the start-of-life peak reduction kept"),
              ("residual_oscillation_start_Nm", "residual oscillation, start [Nm RMS]"),
              ("residual_oscillation_end_Nm", "residual oscillation, end [Nm RMS]"),
              ("probe_settling_start_s", "settling after a clean tip-in, start [s]"),
              ("probe_settling_end_s", "settling after a clean tip-in, end [s]"),
              ("damping_ratio_start", "damping ratio (of the probe's settling), start"),
              ("damping_ratio_end", "damping ratio (of the probe's settling), end"),
              ("loss_end_db", "loss of peak reduction against the oracle, end [dB]"),
              ("loss_end_settling_s", "loss of probe settling against the oracle, end [s]"),
              ("loss_end_damping_ratio", "loss of damping ratio against the oracle, end"),
              ("loss_life_damping_ratio", "loss of damping ratio against the oracle, mean over the life"),
              ("damage_total", "shaft fatigue damage (Miner)"),
              ("switches", "switches"), ("rollbacks", "rollbacks"), ("fallbacks", "fallbacks"),
              ("reidentifications", "re-identifications"), ("oracle_designs", "oracle's designs"),
              ("final_set", "set at the end"))  # fmt: skip

_REGRET_ROWS = (("adaptive_of_oracle_damping_ratio", "adaptive mode's damping ratio at the end, of the oracle's"),
                ("fixed_of_oracle_damping_ratio", "fixed mode's damping ratio at the end, of the oracle's"),
                ("fixed_loss_recovered", "share of the fixed mode's loss the adaptive mode recovers"))  # fmt: skip


def life_report(out: Path, cfg, summary: dict, epochs: dict) -> Path:
    """Figures of a life (true and identified parameters, KPIs per mode, damage) and its
    report.html."""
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
    parts = [head(f"OCM life: {out.name}"), f"<h1>Vehicle life <code>{html.escape(out.name)}</code></h1>",
             f"<p>{ag.years:g} years, {ag.km:,.0f} km in {ag.epochs} epochs; each epoch drives the scenario "
             f"<code>{html.escape(cfg.scenario[0].name)}</code> ({cfg.scenario[0].duration_s:g} s at 1/{cfg.timing.sample_time_s:g} Hz) "
             f"on the drive train as it has aged, in the modes {', '.join(modes)}. Epoch tables: "
             "<code>epochs/*.parquet</code>; decimated time series: <code>timeseries.zarr</code>.</p>",
             "<h2>Over the life, per mode</h2>",
             "<p>Start and end: means over the first and the last tenth of the epochs. The probe: one clean "
             "tip-in on the epoch's drive train with the set the mode has active at the end of its drive; its "
             "damping ratio is the one whose envelope decays to 5 % in that settling time. The loss against the "
             "oracle (the design method's set for the true drive train) is positive where the mode is worse.</p>",
             table(rows, ["KPI"] + modes)]
    if "regret" in summary:
        parts += ["<h2>What self-optimisation is worth</h2>",
                  table([[label, summary["regret"].get(k)] for k, label in _REGRET_ROWS], ["at the end of life", ""])]
    parts += ["<h2>The drive train</h2>", table(dt_rows, ["parameter", "start of life", "end of life"]),
              img(fig, "life_parameters.png", "true and identified parameters over the life"),
              img(fig, "life_kpis.png", "KPIs over the life for the modes"),
              img(fig, "life_damage.png", "accumulated fatigue damage of the shaft"), "</body></html>"]  # fmt: skip
    write_text(out / "report.html", "\n".join(parts))
    return out / "report.html"
