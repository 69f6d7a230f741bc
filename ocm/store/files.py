"""Files of a results folder: atomic, durable writes, and the resolved config's bytes."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

__all__ = ["ResultsFolderError", "write_atomic", "write_text", "config_bytes", "check_results_folder",
           "ParameterSetFileError", "read_parameter_set"]


class ResultsFolderError(ValueError):
    """The results folder cannot be used (it exists and is not empty, and no --overwrite)."""


class ParameterSetFileError(ValueError):
    """A parameter-set file that cannot be read; the message names the file and what is wrong."""


def read_parameter_set(path: Path):
    """The :class:`controller.params.ParameterSet` of a JSON file (as ``paramsets/<id>.json``
    holds it), or :class:`ParameterSetFileError` naming the file and, for an invalid set, its
    first five problems by key."""
    from pydantic import ValidationError

    from controller.params import ParameterSet

    path = Path(path)
    if not path.is_file():
        raise ParameterSetFileError(f"{path}: no such parameter-set file")
    try:
        return ParameterSet.model_validate_json(path.read_text())
    except OSError as e:
        raise ParameterSetFileError(f"{path}: cannot read it ({e.strerror})") from None
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors()[:5])
        raise ParameterSetFileError(f"{path} is not a valid parameter set: {errs}") from None
    except UnicodeDecodeError:
        raise ParameterSetFileError(f"{path} is not a text (JSON) file") from None


def write_atomic(path: Path, data: bytes) -> None:
    """Write atomically and durably: a temporary file in the same folder, flushed to disk,
    renamed over ``path``, the rename flushed too. A reader sees the old file or the new one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    try:  # the rename itself to disk
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def write_text(path: Path, text: str) -> None:
    """:func:`write_atomic` of a text (UTF-8)."""
    write_atomic(path, text.encode())


def config_bytes(cfg) -> bytes:
    """The resolved config of a long run as ``config.json`` holds it (sorted keys: the bytes
    a resume compares)."""
    return json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True).encode()


def check_results_folder(out: Path, overwrite: bool, hint: str = "") -> None:
    """Raise :class:`ResultsFolderError` unless ``out`` is absent, an empty folder, or a folder
    to ``overwrite``; ``hint`` is added to the message (another way to go on)."""
    if out.exists() and not out.is_dir():
        raise ResultsFolderError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ResultsFolderError(f"{out} exists and is not empty; pass --overwrite to write into it{hint}")
