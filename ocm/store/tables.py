"""Recorded data files (``ocm identify``'s input, the time series of a results folder): Parquet (pyarrow) or CSV (pyarrow's reader), as columns of float64.

A file that cannot be read, a column that is not numeric: :class:`RecordFileError` naming the
file and the column. Nothing is written here that loses data: tables are written whole, with
the column names given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

__all__ = ["RecordFileError", "read_table", "write_table"]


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


def write_table(path: Path, columns: dict[str, np.ndarray]) -> Path:
    """Write equal-length columns as Parquet (or CSV for a ``.csv`` path)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table({k: np.asarray(v) for k, v in columns.items()})
    if path.suffix.lower() == ".csv":
        pacsv.write_csv(table, path)
    else:
        pq.write_table(table, path)
    return path
