"""Running a closed loop: :func:`advance` (N ticks in one compiled call) and :func:`simulate`."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ocm.loop.build import ClosedLoop, LoopState, initial_state
from ocm.loop.inspection import plant_state, stats
from ocm.loop.kernel import call_specialised, run_batch, run_tiles, user_runners
from ocm.loop.layout import NP, NS, NW, SIGNALS
from sim.fields import MODELS
from sim.fmu import STATE_FIELDS as FMU_STATE
from sim.layout import n_tiles

__all__ = ["advance", "simulate", "SimResult"]


def _signal_index(names: Sequence[str]) -> np.ndarray:
    return _signal_index_of(tuple(names))


@functools.lru_cache(maxsize=64)
def _signal_index_of(names: tuple[str, ...]) -> np.ndarray:
    bad = [n for n in names if n not in SIGNALS]
    if bad:
        raise ValueError(f"unknown signal(s) {bad}; recordable signals are {list(SIGNALS)}")
    return np.array([SIGNALS.index(n) for n in names], dtype=np.int64)


def advance(
    loop: ClosedLoop,
    state: LoopState,
    n: int,
    *,
    record: Sequence[str] = (),
    decimation: int = 1,
) -> tuple[LoopState, dict[str, np.ndarray]]:
    """Run ticks ``state.k .. state.k + n - 1``; return the new state and the recorded signals.

    Recorded are the ticks that are multiples of ``decimation``; each signal is an array of
    shape (n_recorded, n_vehicles). The given state is not modified.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if decimation < 1:
        raise ValueError(f"decimation must be >= 1, got {decimation}")
    sel = _signal_index(record)
    k0 = state.k
    if loop.fmu is not None:
        loop.fmu.check(k0)
    # One workspace for parameters, state and delay lines: their relative offsets are then
    # fixed and small, so loads never alias stores modulo 4 KiB (which made the speed of a
    # run depend on where the allocator happened to put the arrays).
    T, W = n_tiles(loop.n_lanes, loop.W), loop.W
    sizes = np.cumsum([0, T * NW * W, state.SR.size, state.CR.size])
    work = np.empty(sizes[-1])
    WS, SR, CR = (work[a:b] for a, b in zip(sizes[:-1], sizes[1:]))
    tiles = WS.reshape(T, NW, W)
    tiles[:, :NP, :] = loop.P.reshape(T, NP, W)
    tiles[:, NP:, :] = state.S.reshape(T, NS, W)
    SR[:] = state.SR
    CR[:] = state.CR
    first = -(-k0 // decimation) * decimation
    n_rec = max(0, -(-(k0 + n - first) // decimation)) if sel.size else 0
    REC = np.full((sel.size, n_rec, loop.n_lanes), np.nan)
    if n == 0:
        return state.copy(), {name: REC[r] for r, name in enumerate(record)}
    rec_every = decimation if sel.size else 0
    args = (WS, SR, CR, loop.drive.record, k0, n, loop.ints, loop.ts, REC, sel, rec_every, first)
    literals = (loop.W, loop.model, loop.ctrl, loop.features)
    typed = (loop.drive.record, loop.ints, sel, k0, n)  # the rest: float64 arrays made here, ts a float
    tiles_fn, batch_fn = user_runners(loop.plant_model) if loop.model == MODELS["user"] else (run_tiles, run_batch)
    if loop.n_threads > 1:
        call_specialised(batch_fn, literals, args + (loop.n_threads,), typed)
    else:
        call_specialised(tiles_fn, literals, args + (0,), typed)
    S = np.ascontiguousarray(tiles[:, NP:, :]).ravel()
    new = LoopState(k0 + n, S, SR, CR)
    if loop.fmu is not None:  # a failed doStep stops the run, naming the FMU and the time
        x = plant_state(loop, new)
        loop.fmu.after(k0 + n, x[:, FMU_STATE.index("status")], x[:, FMU_STATE.index("t")])
    return new, {name: REC[r] for r, name in enumerate(record)}


@dataclass(frozen=True)
class SimResult:
    """Outcome of :func:`simulate`: final state, recorded signals, statistics and time axis."""

    state: LoopState
    signals: dict[str, np.ndarray]
    t_s: np.ndarray
    stats: dict[str, np.ndarray] = field(default_factory=dict)


def simulate(
    loop: ClosedLoop,
    state: LoopState | None = None,
    n: int | None = None,
    *,
    record: Sequence[str] = (),
    decimation: int = 1,
    chunk_ticks: int = 1 << 16,
    progress: bool = False,
) -> SimResult:
    """Run ``n`` ticks (default: the whole drive) in chunks; concatenate the recordings."""
    state = initial_state(loop) if state is None else state
    n = loop.n_ticks - state.k if n is None else n
    if chunk_ticks < 1:
        raise ValueError(f"chunk_ticks must be >= 1, got {chunk_ticks}")
    parts: dict[str, list[np.ndarray]] = {name: [] for name in record}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="tick", unit_scale=True, disable=not progress)
    done = 0
    k_start = state.k
    while done < n:
        m = min(chunk_ticks, n - done)
        state, rec = advance(loop, state, m, record=record, decimation=decimation)
        for name in record:
            parts[name].append(rec[name])
        done += m
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    first = -(-k_start // decimation) * decimation
    t = np.arange(first, k_start + n, decimation) * loop.ts if record else np.empty(0)
    signals = {
        name: (np.concatenate(v, axis=0) if v else np.empty((0, loop.n_lanes))) for name, v in parts.items()
    }
    return SimResult(state, signals, t, stats(loop, state))
