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
              ("settling_end_s", "settling after tip-ins, end [s]"), ("damage_total", "shaft fatigue damage (Miner)"),
              ("switches", "switches"), ("rollbacks", "rollbacks"), ("fallbacks", "fallbacks"),
              ("reidentifications", "re-identifications"), ("final_set", "set at the end"))  # fmt: skip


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
             "<h2>Over the life, per mode</h2>", table(rows, ["KPI"] + modes),
             "<h2>The drive train</h2>", table(dt_rows, ["parameter", "start of life", "end of life"]),
             img(fig, "life_parameters.png", "true and identified parameters over the life"),
             img(fig, "life_kpis.png", "KPIs over the life for the modes"),
             img(fig, "life_damage.png", "accumulated fatigue damage of the shaft"), "</body></html>"]  # fmt: skip
    write_text(out / "report.html", "\n".join(parts))
    return out / "report.html"
