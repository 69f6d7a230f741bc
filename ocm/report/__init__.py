"""Figures and HTML reports of results folders (above the layers and the evaluation, below the
jobs that write the folders): a report is rebuilt from its folder alone (``ocm report DIR``).

Modules: :mod:`~ocm.report.figures` (matplotlib), :mod:`~ocm.report.html` (the reports'
pieces), one per kind of folder (:mod:`~ocm.report.results`, :mod:`~ocm.report.life`,
:mod:`~ocm.report.fleet`), :mod:`~ocm.report.text` (the terminal's tables); here
:func:`write_report`, which tells the kinds apart.
"""

from __future__ import annotations

import json
from pathlib import Path

from ocm.config import ExperimentConfig
from ocm.evaluate.life import life_summary
from ocm.report.fleet import fleet_report
from ocm.report.html import ReportError
from ocm.report.life import life_report
from ocm.report.results import results_report
from ocm.store.fleet import FLEET, read_fleet_runs
from ocm.store.life import MANIFEST, ResumeError, read_epochs

__all__ = ["ReportError", "write_report"]


def write_report(out: Path) -> Path:
    """Build ``out/report.html`` from the folder: an experiment's from its summary.json,
    config.json, events.parquet, identification.json and figures; a life's (``manifest.json``)
    from its committed epochs (a run still going or killed gets the report of what it has); a
    fleet's (``fleet.json``) from its summary and its runs' epoch tables. A folder that is none
    of them: :class:`ReportError`."""
    out = Path(out)
    if not ((out / MANIFEST).is_file() or (out / FLEET).is_file()):
        return results_report(out)
    try:
        cfg = ExperimentConfig.model_validate_json((out / "config.json").read_bytes())
    except (OSError, ValueError) as e:
        raise ReportError(f"{out}: config.json cannot be read as this version's configuration: {e}") from None
    if (out / FLEET).is_file():
        try:
            summary = json.loads((out / "summary.json").read_text())
            runs = read_fleet_runs(out)
        except (OSError, ValueError) as e:
            raise ReportError(f"{out}: the fleet's summary or a run's config cannot be read ({e}); "
                              "complete it with ocm run --resume") from None  # fmt: skip
        return fleet_report(out, runs, summary)
    try:
        epochs = read_epochs(out)
    except ResumeError as e:
        raise ReportError(str(e)) from None
    if not epochs["epoch"].size:
        raise ReportError(f"{out}: no epoch committed yet")
    return life_report(out, cfg, life_summary(cfg, epochs), epochs)
