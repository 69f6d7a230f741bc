"""Compiled closed-loop runner: plant (sim) + sensors (sim) + real-time step (controller).

The composed system is a fixed recipe (:class:`ClosedLoop`: parameter bank, structural
integers, drive); its state is an explicit bundle (:class:`LoopState`). :func:`advance` runs N
ticks in compiled code, with no Python per tick, and returns the new state and the recorded
signals; the input state is never modified. A run cut into chunks of any size gives the same
bits as one straight run, and a batch of B vehicles gives the same bits as B single runs.

Order at tick k, per vehicle (the one clock of DESIGN.md):

1. plant outputs at x_k: T_gear(x_k), T_load(x_k), T_mot(k) (max |T_gear| accumulated here);
2. sensors sample x_k (CAN ring written with w2(k), the frame of k - delay read);
3. real-time step: observer and controller give T_ctrl(k); T_ref(k) = T_driver(k) + T_ctrl(k);
4. plant: ``rk4_substeps`` RK4 steps from x_k to x_{k+1} with T_ref(k), T_load and T_brake held;
5. on recorded ticks (k a multiple of the decimation) the signals of tick k are stored.

Vehicles are lanes of tiles (:mod:`sim.layout`); a batch runs steps outer and vehicles inner,
one chunk of tiles per thread.

Modules, bottom up: :mod:`~ocm.loop.layout` (the banks' fields and offsets),
:mod:`~ocm.loop.kernel` (the compiled tick), :mod:`~ocm.loop.build` (:class:`ClosedLoop`,
:class:`LoopState`), :mod:`~ocm.loop.inspection` (reading a state), :mod:`~ocm.loop.edits`
(swaps, faults, the drive train at a tick boundary), :mod:`~ocm.loop.run` (:func:`advance`,
:func:`simulate`). This module re-exports their public API.
"""

from ocm.loop.build import ClosedLoop, LoopState, initial_state, make_closed_loop
from ocm.loop.edits import abort_crossfade, crossfade_running, inject_sensor_fault, set_plant, start_fading_slot, swap_parameters
from ocm.loop.inspection import lane_values, lane_values_params, plant_state, rt_counters, stats
from ocm.loop.layout import BATCH_TILE, CONTROLLERS, I_NOBS, I_NRING, SIGNALS, STATS
from ocm.loop.run import SimResult, advance, simulate

__all__ = [
    "SIGNALS", "STATS", "CONTROLLERS", "BATCH_TILE", "I_NOBS", "I_NRING", "ClosedLoop", "LoopState", "make_closed_loop",
    "initial_state", "advance", "simulate", "SimResult", "swap_parameters", "crossfade_running", "start_fading_slot",
    "abort_crossfade", "inject_sensor_fault", "set_plant", "rt_counters", "lane_values", "lane_values_params",
    "plant_state", "stats",
]  # fmt: skip
