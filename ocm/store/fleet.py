"""A fleet's results folder: ``fleet.json`` (the runs: id and labels), ``runs/<id>/`` (each
run's own results folder with its resolved ``config.json``), ``summary.json``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ocm.config import ExperimentConfig

__all__ = ["FLEET", "Run", "fleet_manifest_bytes", "read_fleet_runs"]

FLEET = "fleet.json"


@dataclass(frozen=True)
class Run:
    """One run of a sweep or fleet: its id (a hash of its resolved config's JSON), the config,
    and its labels (the sweep's values and the vehicle number)."""

    id: str
    config: ExperimentConfig
    labels: dict


def fleet_manifest_bytes(runs: list[Run]) -> bytes:
    """``fleet.json``: the runs' ids and labels."""
    return json.dumps([{"id": r.id, **r.labels} for r in runs], indent=1).encode()


def read_fleet_runs(out: Path) -> list[Run]:
    """The runs of a fleet folder, each with the config its folder holds (OSError or
    ValueError when a file is missing or not readable)."""
    out = Path(out)
    return [Run(r["id"], ExperimentConfig.model_validate_json((out / "runs" / r["id"] / "config.json").read_bytes()),
                {k: v for k, v in r.items() if k != "id"}) for r in json.loads((out / FLEET).read_text())]  # fmt: skip
