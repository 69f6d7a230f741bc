"""Recorded data files (``ocm identify``'s input, the time series of a results folder): Parquet (pyarrow) or CSV (pyarrow's reader), as columns of float64.

A file that cannot be read, a column that is not numeric: :class:`RecordFileError` naming the
file and the column. Nothing is written here that loses data: tables are written whole, with
the column names given.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

__all__ = ["RecordFileError", "read_table", "write_table", "read_table_metadata"]


class RecordFileError(ValueError):
    """A data file that cannot be used; the message names the file and what is wrong."""


def read_table(path: Path) -> dict[str, np.ndarray]:
    """Columns of a Parquet (``.parquet``, ``.pq``) or CSV (``.csv``) file as float64 arrays;
    empty cells and nulls read as NaN."""
    path = Path(path)
    if not path.is_file():
        raise RecordFileError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            table = pq.read_table(path)
        elif suffix == ".csv":
            table = pacsv.read_csv(path)
        else:
            raise RecordFileError(f"{path}: unknown data format {suffix!r}; use .parquet or .csv")
    except (pa.ArrowInvalid, pa.ArrowTypeError, OSError) as e:
        raise RecordFileError(f"{path}: cannot be read as {suffix[1:]}: {e}") from None
    out = {}
    for name in table.column_names:
        col = table.column(name)
        try:
            arr = col.cast(pa.float64()).to_numpy(zero_copy_only=False)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            raise RecordFileError(f"{path}: column {name!r} is not numeric (type {col.type})") from None
        out[name] = np.asarray(arr, dtype=np.float64)
    return out


def write_table(path: Path, columns: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> Path:
    """Write equal-length columns as Parquet (or CSV for a ``.csv`` path), whole or not at all
    (into a temporary file renamed over ``path``); ``metadata``: key-value pairs of the Parquet
    schema (:func:`read_table_metadata`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table({k: np.asarray(v) for k, v in columns.items()})
    if metadata:
        table = table.replace_schema_metadata(metadata)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        if path.suffix.lower() == ".csv":
            pacsv.write_csv(table, tmp)
        else:
            pq.write_table(table, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_table_metadata(path: Path) -> dict[str, str]:
    """The key-value metadata of a Parquet file's schema ({} for CSV or none)."""
    path = Path(path)
    if path.suffix.lower() not in (".parquet", ".pq") or not path.is_file():
        return {}
    try:
        meta = pq.read_schema(path).metadata or {}
    except (pa.ArrowInvalid, OSError) as e:
        raise RecordFileError(f"{path}: cannot be read as parquet: {e}") from None
    return {k.decode(): v.decode() for k, v in meta.items() if not k.startswith(b"ARROW:") and k != b"pandas"}
