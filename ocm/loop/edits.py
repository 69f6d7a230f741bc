"""Edits of a closed loop at a tick boundary: parameter swaps and cross-fades, sensor faults,
the simulated drive train. Each returns a new loop or state; the given ones are kept."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from controller.params import ParameterSet
from controller.rt import NSAT, RT_XFADE_STATE, place_set
from ocm.loop.build import ClosedLoop, LoopState, as_list
from ocm.loop.inspection import lane_values
from ocm.loop.layout import (CONTROLLERS, F_FAULTS, F_FULL_LOAD, I_NOBS, I_NRING, NP, NS, OP_PLANT, OP_RT0, OP_RT1,
                             OP_SENS, OS_RT0, OS_RT1, OS_RTX, PARAM_LAYOUT)  # fmt: skip
from sim.config import PlantConfig, TimingConfig
from sim.fields import PLANT_FIELDS
from sim.layout import n_tiles, pack_lanes, unpack_lanes
from sim.plant import plant_record
from sim.sensors import FAULT_CODES, SENSOR_FIELDS
from sim.userplant import resolve

__all__ = ["swap_parameters", "crossfade_running", "start_fading_slot", "abort_crossfade", "inject_sensor_fault", "set_plant"]


def _lanes(loop: ClosedLoop, vehicles: Sequence[int] | None) -> list[int]:
    """The vehicles (lanes) an edit applies to: all, or the given ones, each checked."""
    B = loop.n_lanes
    lanes = list(range(B)) if vehicles is None else [int(v) for v in vehicles]
    if any(not 0 <= v < B for v in lanes):
        raise ValueError(f"vehicles must be in 0..{B - 1}, got {vehicles}")
    return lanes


def _with_params(loop: ClosedLoop, P: np.ndarray) -> ClosedLoop:
    """The loop with the per-lane parameter rows ``P`` packed into its (read-only) bank."""
    Pb = pack_lanes(P, loop.W)
    Pb.flags.writeable = False
    return replace(loop, P=Pb)


def swap_parameters(
    loop: ClosedLoop,
    state: LoopState,
    new: ParameterSet | Sequence[ParameterSet],
    crossfade_s: float = 0.0,
    vehicles: Sequence[int] | None = None,
) -> tuple[ClosedLoop, LoopState]:
    """Switch the real-time layer of some vehicles (default: all) to ``new`` at the current
    tick boundary: atomically, or bumplessly with a cross-fade over ``crossfade_s`` (see
    :func:`controller.rt.place_set`). Returns the new loop and state; the given ones are kept."""
    if loop.ctrl != CONTROLLERS["rt"]:
        raise ValueError("parameter sets can be swapped only in a loop built with ParameterSet controllers")
    B, W = loop.n_lanes, loop.W
    lanes = _lanes(loop, vehicles)
    news = as_list(new, len(lanes), "new")
    for ps in news:
        if ps.sample_time_s != loop.ts:
            raise ValueError(f"set {ps.id!r} is for a sample time of {ps.sample_time_s} s, the loop runs {loop.ts} s")
    P = unpack_lanes(loop.P, NP, W, B)
    S = unpack_lanes(state.S, NS, W, B)
    T = n_tiles(B, W)
    n = int(loop.ints[I_NRING])
    CR = state.CR.copy().reshape(T, 2, n, W)
    for v, ps in zip(lanes, news):
        rings = CR[v // W, :, :, v % W].copy()
        place_set(P[v], S[v], rings, (OP_RT0, OP_RT1), (OS_RT0, OS_RT1), OS_RTX, ps, crossfade_s, int(loop.ints[I_NOBS]))
        CR[v // W, :, :, v % W] = rings
    return _with_params(loop, P), LoopState(state.k, pack_lanes(S, W), state.SR.copy(), CR.ravel())


def crossfade_running(loop: ClosedLoop, state: LoopState) -> np.ndarray:
    """Per vehicle: whether a cross-fade between the two slots is running."""
    return lane_values(loop, state, "rtx")[:, RT_XFADE_STATE.index("lam_step")] > 0.0


def start_fading_slot(loop: ClosedLoop, state: LoopState, slot_state: np.ndarray, ring: np.ndarray,
                      vehicles: Sequence[int] | None = None) -> LoopState:  # fmt: skip
    """During a cross-fade just begun: the incoming slot's dynamic state (observer, controller,
    output, fade: :data:`controller.rt.RT_SLOT_STATE` up to the counters) and its delay ring set
    to ``slot_state`` / ``ring``, e.g. those of the candidate's shadow run, which has followed
    the live signals with the candidate's own model (a copy of the outgoing set's state would
    start the new observer off by the models' difference). The given state is kept."""
    if not crossfade_running(loop, state)[_lanes(loop, vehicles)].all():
        raise ValueError("no cross-fade is running: the incoming slot is the active one")
    B, W = loop.n_lanes, loop.W
    S = unpack_lanes(state.S, NS, W, B)
    n = int(loop.ints[I_NRING])
    CR = state.CR.copy().reshape(-1, 2, n, W)
    x = np.asarray(slot_state, dtype=np.float64)
    r = np.asarray(ring, dtype=np.float64)
    if x.shape[0] < NSAT or r.shape != (n,) or not (np.isfinite(x[:NSAT]).all() and np.isfinite(r).all()):
        raise ValueError(f"slot_state needs {NSAT} finite values and ring shape ({n},), got {x.shape} and {r.shape}")
    for v in _lanes(loop, vehicles):
        o = 1 - int(S[v, OS_RTX + RT_XFADE_STATE.index("active")])
        off = OS_RT1 if o else OS_RT0
        S[v, off : off + NSAT] = x[:NSAT]
        CR[v // W, o, :, v % W] = r
    return LoopState(state.k, pack_lanes(S, W), state.SR.copy(), CR.ravel())


def abort_crossfade(loop: ClosedLoop, state: LoopState, vehicles: Sequence[int] | None = None) -> LoopState:
    """Stop a running cross-fade at this tick boundary: the active slot stays active alone (its
    output was never switched off), the other slot's set is dropped. The given state is kept."""
    B, W = loop.n_lanes, loop.W
    lanes = _lanes(loop, vehicles)
    S = unpack_lanes(state.S, NS, W, B)
    for v in lanes:
        S[v, OS_RTX + RT_XFADE_STATE.index("lam")] = 0.0
        S[v, OS_RTX + RT_XFADE_STATE.index("lam_step")] = 0.0
    return LoopState(state.k, pack_lanes(S, W), state.SR.copy(), state.CR.copy())


def inject_sensor_fault(loop: ClosedLoop, sensor: str, kind: str | None, value: float = 0.0,
                        vehicles: Sequence[int] | None = None) -> ClosedLoop:
    """A loop whose sensor ``sensor`` ("w1", "w2", "T_mot") has the fault ``kind`` (see
    :data:`sim.sensors.FAULT_CODES`; None clears it) from the next tick on, for some vehicles
    (default all); ``value`` is the stuck value or the offset. The given loop is kept."""
    if sensor not in FAULT_CODES:
        raise ValueError(f"sensor must be one of {list(FAULT_CODES)}, got {sensor!r}")
    if kind is not None and kind not in FAULT_CODES[sensor]:
        raise ValueError(f"{sensor} faults are {list(FAULT_CODES[sensor])}, got {kind!r}")
    if not math.isfinite(value):
        raise ValueError(f"value must be finite, got {value}")
    B, W = loop.n_lanes, loop.W
    lanes = _lanes(loop, vehicles)
    P = unpack_lanes(loop.P, NP, W, B)
    tag = {"w1": "flt_w1", "w2": "flt_w2", "T_mot": "flt_tm"}[sensor]
    j = OP_SENS + SENSOR_FIELDS.index(tag)
    for v in lanes:
        P[v, j] = 0.0 if kind is None else float(FAULT_CODES[sensor][kind])
        P[v, j + 1] = value
    # the fault selects are compiled in only while some lane has a fault (F_FAULTS)
    codes = [OP_SENS + SENSOR_FIELDS.index(t) for t in ("flt_w1", "flt_w2", "flt_tm")]
    features = (loop.features | F_FAULTS) if P[:, codes].any() else (loop.features & ~F_FAULTS)
    return replace(_with_params(loop, P), features=features)


def set_plant(loop: ClosedLoop, plant: PlantConfig, timing: TimingConfig,
              vehicles: Sequence[int] | None = None) -> ClosedLoop:
    """A loop whose simulated drive train is ``plant`` from the next tick on, for some vehicles
    (default all), the plant state carried over (a drift or an aging step of the truth, not of
    what the controller believes). The model kind must stay, and a linear-load loop cannot take
    a plant with quadratic or sign-dependent load terms (the run's compiled features are fixed).
    The given loop is kept."""
    if plant.model != loop.model_name:
        raise ValueError(f"the loop runs the {loop.model_name} model; cannot switch to {plant.model}")
    if loop.plant_model is not None:
        if resolve(plant) is not loop.plant_model:
            raise ValueError(f"the loop runs the user plant {loop.plant_model.name!r}; cannot switch to {plant.user.model!r}")
    if abs(timing.sample_time_s - loop.ts) > 0:
        raise ValueError(f"the loop runs a sample time of {loop.ts} s, got {timing.sample_time_s}")
    rec = plant_record(plant, timing)
    pl = PARAM_LAYOUT["plant"]
    if not loop.features & F_FULL_LOAD and (rec[pl.index("c2")] or rec[pl.index("cc2")]):
        raise ValueError("this loop was compiled for a linear load; the new plant has quadratic or sign-dependent terms")
    B, W = loop.n_lanes, loop.W
    lanes = _lanes(loop, vehicles)
    P = unpack_lanes(loop.P, NP, W, B)
    for v in lanes:
        P[v, OP_PLANT : OP_PLANT + len(PLANT_FIELDS)] = rec
    return _with_params(loop, P)
