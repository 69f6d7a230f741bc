"""The report of a fleet's results folder: its figure and ``report.html``."""

from __future__ import annotations

import html
from pathlib import Path

from ocm.report.figures import plot_fleet
from ocm.report.html import head, img, table
from ocm.store.files import write_text
from ocm.store.fleet import Run
from ocm.store.life import read_epochs

__all__ = ["fleet_report"]


def fleet_report(out: Path, runs: list[Run], summary: dict) -> Path:
    """The fleet's figure (its lives) and ``report.html``: the distributions of the KPIs over the
    runs."""
    fig = out / "figures"
    fig.mkdir(exist_ok=True)
    lives = {}
    for r in runs:
        if r.config.aging is not None and (out / "runs" / r.id / "manifest.json").is_file():
            lives[r.id] = read_epochs(out / "runs" / r.id)
    if lives:
        plot_fleet(lives, fig / "fleet.png")
    parts = [head(f"OCM fleet: {out.name}"), f"<h1>Fleet <code>{html.escape(out.name)}</code></h1>",
             f"<p>{len(runs)} runs, {summary['wall_s']:.1f} s wall clock. Each run's folder: <code>runs/&lt;id&gt;/</code>; "
             "labels in <code>fleet.json</code>.</p>"]  # fmt: skip
    for m, d in summary.get("life", {}).items():
        rows = [[k] + [q.get(x) if q else None for x in ("min", "p10", "median", "p90", "max")] for k, q in d.items()]
        parts += [f"<h2>Lives, mode {html.escape(m)}</h2>", table(rows, ["KPI", "min", "p10", "median", "p90", "max"])]
    if summary.get("regret"):
        rows = [[k] + [q.get(x) if q else None for x in ("min", "p10", "median", "p90", "max")]
                for k, q in summary["regret"].items()]  # fmt: skip
        parts += ["<h2>Regret over the vehicles (end of life, against the oracle)</h2>",
                  "<p>The adaptive and the fixed mode's damping ratio of the clean tip-in probe, of the oracle's, "
                  "and the share of the fixed mode's loss the adaptive mode recovers.</p>",
                  table(rows, ["", "min", "p10", "median", "p90", "max"])]
    for n, d in summary.get("scenarios", {}).items():
        rows = [[k] + [q.get(x) if q else None for x in ("min", "p10", "median", "p90", "max")] for k, q in d.items()]
        parts += [f"<h2>Scenario {html.escape(n)}</h2>", table(rows, ["KPI", "min", "p10", "median", "p90", "max"])]
    parts += [img(fig, "fleet.png", "the fleet over the life"), "</body></html>"]
    write_text(out / "report.html", "\n".join(parts))
    return out / "report.html"
