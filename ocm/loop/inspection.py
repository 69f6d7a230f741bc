"""Reading a closed loop's state: sections per vehicle, envelope counters, statistics."""

from __future__ import annotations

import numpy as np

from controller.rt import COUNTERS, RT_SLOT_STATE, RT_XFADE_STATE
from ocm.loop.build import ClosedLoop, LoopState
from ocm.loop.layout import NP, NS, PARAM_LAYOUT, STATE_LAYOUT, STATS
from sim.layout import unpack_lanes

__all__ = ["rt_counters", "lane_values", "lane_values_params", "plant_state", "stats"]


def _counter_columns():
    r0, r1, rx = (STATE_LAYOUT[n].offset for n in ("rt0", "rt1", "rtx"))
    cols = tuple((c, r0 + RT_SLOT_STATE.index(c), r1 + RT_SLOT_STATE.index(c)) for c in COUNTERS)
    return cols, rx + RT_XFADE_STATE.index("n_swaps"), rx + RT_XFADE_STATE.index("active")


# the state columns of the envelope counters (both slots), the swap count and the active slot
_COUNTER_COLUMNS, _SWAPS_COLUMN, _ACTIVE_COLUMN = _counter_columns()


def rt_counters(loop: ClosedLoop, state: LoopState) -> dict[str, np.ndarray]:
    """Envelope interventions per vehicle (summed over both slots), swaps and the active slot."""
    rows = unpack_lanes(state.S, NS, loop.W, loop.n_lanes)
    out = {c: rows[:, i0] + rows[:, i1] for c, i0, i1 in _COUNTER_COLUMNS}
    out["n_swaps"] = rows[:, _SWAPS_COLUMN]
    out["active_slot"] = rows[:, _ACTIVE_COLUMN]
    return out


def lane_values(loop: ClosedLoop, state: LoopState, section: str) -> np.ndarray:
    """Copy of one state section, shape (n_vehicles, n_fields)."""
    rows = unpack_lanes(state.S, NS, loop.W, loop.n_lanes)
    sec = STATE_LAYOUT[section]
    return rows[:, sec.offset : sec.offset + sec.size]


def lane_values_params(loop: ClosedLoop, section: str) -> np.ndarray:
    """Copy of one parameter section, shape (n_vehicles, n_fields)."""
    rows = unpack_lanes(loop.P, NP, loop.W, loop.n_lanes)
    sec = PARAM_LAYOUT[section]
    return rows[:, sec.offset : sec.offset + sec.size]


def plant_state(loop: ClosedLoop, state: LoopState) -> np.ndarray:
    """Plant states (n_vehicles, n_state) of the loop's model."""
    return lane_values(loop, state, "plant")[:, : len(loop.state_fields)]


def stats(loop: ClosedLoop, state: LoopState) -> dict[str, np.ndarray]:
    """Running statistics per vehicle since tick 0 (STATS)."""
    v = lane_values(loop, state, "stats")
    return {name: v[:, j] for j, name in enumerate(STATS)}
