"""Memory layout shared by every compiled kernel: tiles of lanes, banks and sections.

A *lane* is one vehicle. Lanes are grouped in *tiles* of ``W`` lanes (W = 1 for a single
vehicle, a small constant such as 8 for batches, so that the compiler vectorises over lanes).
Everything per lane lives in two flat float64 arrays, the parameter *bank* (read only) and the
state *bank* (read and written), laid out tile-major, field-major inside a tile::

    bank[tile * (n_fields * W) + field * W + lane]

Each component (plant, sensors, controller, ...) owns a *section*: a contiguous range of fields
starting at an offset. A kernel receives the bank, the base index of its section in the current
tile (``tile * n_fields * W + offset * W``), ``W`` and the lane, and addresses a field with
:func:`at`. This is the Context of a composite system: one block of memory, every subsystem a
view of it. Ring buffers (delay lines) are separate arrays with the same tile-major layout.

Indices are converted to unsigned integers before use, so that numba emits no negative-index
wrap-around and LLVM can prove that lanes are independent (and vectorise the lane loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

__all__ = ["at", "Section", "Layout", "pack_lanes", "unpack_lanes"]


def _at_py(base, field, W, lane):
    """Flat index of ``(field, lane)`` in the section starting at ``base`` (an unsigned int)."""
    return np.uint64(base + field * W + lane)


@intrinsic
def _at_intrinsic(typingctx, base, field, W, lane):
    # emitted in place (three integer instructions): no call for the compiler to type, lower
    # and inline at each of the hundreds of places a kernel addresses a field
    sig = types.uint64(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        b, f, w, i = args
        return builder.add(builder.add(b, builder.mul(f, w)), i)

    return sig, codegen


#: flat index of ``(field, lane)`` in the section starting at ``base``, as an unsigned integer
#: (numba then emits no negative-index wrap-around, and LLVM sees affine indices)
at = _at_py if numba.config.DISABLE_JIT else _at_intrinsic


@dataclass(frozen=True)
class Section:
    """A component's range of fields in a bank."""

    name: str
    offset: int
    fields: tuple[str, ...]

    @property
    def size(self) -> int:
        return len(self.fields)

    def index(self, field: str) -> int:
        """Absolute field index of ``field`` in the bank."""
        return self.offset + self.fields.index(field)


@dataclass(frozen=True)
class Layout:
    """Sections of one bank, in order, without gaps."""

    sections: tuple[Section, ...]

    @classmethod
    def of(cls, **fields: tuple[str, ...]) -> "Layout":
        secs, off = [], 0
        for name, f in fields.items():
            secs.append(Section(name, off, tuple(f)))
            off += len(f)
        return cls(tuple(secs))

    @property
    def n_fields(self) -> int:
        return sum(s.size for s in self.sections)

    def __getitem__(self, name: str) -> Section:
        for s in self.sections:
            if s.name == name:
                return s
        raise KeyError(f"no section {name!r}; sections are {[s.name for s in self.sections]}")


def n_tiles(n_lanes: int, W: int) -> int:
    return -(-n_lanes // W)


def pack_lanes(rows: np.ndarray, W: int) -> np.ndarray:
    """Pack per-lane records ``rows`` of shape (B, n_fields) into a flat tiled bank.

    Padding lanes of the last tile repeat the last record, so that they compute valid physics
    (and never NaN) without affecting the real lanes.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2:
        raise ValueError(f"rows must have shape (lanes, fields), got shape {rows.shape}")
    B, F = rows.shape
    if B < 1:
        raise ValueError("need at least one lane")
    T = n_tiles(B, W)
    pad = T * W - B
    if pad:
        rows = np.concatenate([rows, np.repeat(rows[-1:], pad, axis=0)], axis=0)
    return np.ascontiguousarray(rows.reshape(T, W, F).transpose(0, 2, 1)).ravel()


def unpack_lanes(bank: np.ndarray, n_fields: int, W: int, n_lanes: int) -> np.ndarray:
    """Inverse of :func:`pack_lanes`: a (B, n_fields) copy of the first ``n_lanes`` lanes."""
    T = bank.size // (n_fields * W)
    if T * n_fields * W != bank.size:
        raise ValueError(f"bank of size {bank.size} is not a whole number of tiles of {n_fields}x{W}")
    return bank.reshape(T, n_fields, W).transpose(0, 2, 1).reshape(T * W, n_fields)[:n_lanes].copy()
