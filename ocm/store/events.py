"""``events.parquet``: the supervisor's transitions, faults, re-identifications and ignored
proposals of a run (columns :data:`ocm.store.columns.EVENT_COLUMNS`)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ocm.store.columns import EVENT_COLUMNS

__all__ = ["write_events", "read_events"]


def write_events(path: Path, events: list[dict]) -> None:
    """Write the events (dicts with the keys of EVENT_COLUMNS) as a Parquet table."""
    cols = {c: [e[c] for e in events] for c in EVENT_COLUMNS}
    schema = pa.schema([(c, pa.float64() if c == "t_s" else pa.int64() if c == "tick" else pa.string()) for c in EVENT_COLUMNS])
    pq.write_table(pa.table(cols, schema=schema), path)


def read_events(path: Path) -> list[dict]:
    """The events of ``path``, one dict per row."""
    return pq.read_table(path).to_pylist()
