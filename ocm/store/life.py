"""A life's results folder: ``manifest.json`` (format, the config's hash, the committed epochs,
the checkpoint, the epoch tables) and ``epochs/epoch_<n>.parquet`` (columns
:data:`ocm.store.columns.EPOCH_COLUMNS`, one row per mode)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ocm.store.columns import EPOCH_COLUMNS

__all__ = ["MANIFEST", "FORMAT", "ResumeError", "read_manifest", "read_epochs", "epoch_table_bytes"]

MANIFEST = "manifest.json"
#: the folder's format (2: the checkpoint holds the layers' state values, the cognitive layer's
#: too; 3: the probe, the oracle and the losses in the epoch tables)
FORMAT = "ocm-life/4"

#: the integer and text columns of an epoch table; the others are float64
_TYPES = {"epoch": pa.int64(), "mode": pa.string(), "active_set": pa.string(), "switches": pa.int64(),
          "fallbacks": pa.int64(), "rollbacks": pa.int64(), "reidentifications": pa.int64(), "oracle_designs": pa.int64()}  # fmt: skip


class ResumeError(ValueError):
    """The folder cannot be resumed (no manifest, another config, a damaged checkpoint)."""


def epoch_table_bytes(rows: list[dict]) -> bytes:
    """An epoch table (one dict per mode with the keys of EPOCH_COLUMNS) as Parquet bytes."""
    cols = {c: [r[c] for r in rows] for c in EPOCH_COLUMNS}
    table = pa.table({c: pa.array(v, type=_TYPES.get(c, pa.float64())) for c, v in cols.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def read_manifest(out: Path) -> dict | None:
    """The manifest of a life folder; None when there is none; :class:`ResumeError` when it
    cannot be read or is of another format."""
    p = Path(out) / MANIFEST
    if not p.exists():
        return None
    try:
        man = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ResumeError(f"{p}: cannot be read ({e})") from None
    if man.get("format") != FORMAT:
        raise ResumeError(f"{p}: format {man.get('format')!r}, expected {FORMAT!r}: the folder was written by "
                          "another version of the tool; run the life again (ocm run CONFIG --out DIR --overwrite)")  # fmt: skip
    return man


def read_epochs(out: str | Path) -> dict[str, np.ndarray]:
    """The committed epochs of a life folder, all modes: column -> array (rows by epoch, mode)."""
    out = Path(out)
    man = read_manifest(out)
    if man is None:
        raise ResumeError(f"{out}: no {MANIFEST}; not a life results folder")
    tables = [pq.read_table(out / f) for f in man["epoch_files"]]
    if not tables:
        return {c: np.array([]) for c in EPOCH_COLUMNS}
    return {c: np.concatenate([t.column(c).to_numpy(zero_copy_only=False) for t in tables]) for c in EPOCH_COLUMNS}
