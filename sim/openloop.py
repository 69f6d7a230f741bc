"""Open-loop runs of the two-mass model on recorded inputs, for identification.

The plant equations are :func:`sim.plant.two_mass_step`, the same compiled kernel the closed
loop runs (DESIGN.md: one model). Two input kinds:

- ``"T_ref"``: the torque reference drives the motor's torque loop, as in the closed loop;
- ``"T_mot"``: the (estimated) motor torque is the input, first-order hold between ticks: the
  kernel sets the motor states to ``T_mot(k)`` and ``(T_mot(k+1) - T_mot(k))/ts`` and the
  parameter record has no torque loop (``wm2 = zw2 = 0``), so T_mot ramps linearly over the
  tick.

``T_load`` is the torque resisting w2, held over each tick (the record's own values, or an
estimate); the speed-dependent loads of the record are not applied (``full = False``).

Timing as in the closed loop: the outputs at tick k are the state x_k; then the step with the
inputs of tick k gives x_{k+1}.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim.config import PlantConfig, TimingConfig
from sim.layout import at
from sim.plant import DPHI, DTM, PLANT_FIELDS, TM, W1, W2, plant_record, two_mass_step

__all__ = ["INPUT_KINDS", "identification_record", "run_segments", "run_segments_lanes", "run_free", "N_STATE", "LANES"]

#: input kinds: 0 torque reference through the motor loop, 1 motor torque (first-order hold)
INPUT_KINDS = {"T_ref": 0, "T_mot": 1}
#: two-mass states (w1, w2, dphi, Tm, dTm)
N_STATE = 5
#: the runs :func:`run_segments_lanes` makes at once (a tile of lanes the compiler vectorises)
LANES = 8

_F = {n: i for i, n in enumerate(PLANT_FIELDS)}


def identification_record(cfg: PlantConfig, timing: TimingConfig, input_kind: str) -> np.ndarray:
    """The plant record (:func:`sim.plant.plant_record`) of ``cfg`` for an open-loop run: without
    the wheel-side load coefficients (the run's ``T_load`` input is the whole resisting torque)
    and, for ``input_kind = "T_mot"``, without the torque loop."""
    if input_kind not in INPUT_KINDS:
        raise ValueError(f"input_kind must be one of {list(INPUT_KINDS)}, got {input_kind!r}")
    if cfg.model != "two_mass":
        raise ValueError(f"open-loop runs use the two_mass model, got model = {cfg.model!r}")
    P = plant_record(cfg, timing).copy()
    for name in ("c0", "c1", "c2", "cc2"):
        P[_F[name]] = 0.0
    if input_kind == "T_mot":
        P[_F["wm2"]] = P[_F["zw2"]] = 0.0
    return P


@njit(forceinline=True)
def _step(P, X, u, Tl, k, kind, ts, substeps):
    """The tick k of an open-loop run on state X, in place: for kind 1 the motor states set to
    T_mot(k) and its slope to the next tick (first-order hold; the last tick held), then
    ``substeps`` RK4 steps with the inputs of tick k."""
    n = u.shape[0]
    if kind == 1:
        X[TM] = u[k]
        X[DTM] = (u[k + 1] - u[k]) / ts if k + 1 < n else 0.0
    h = ts / substeps
    for _ in range(substeps):
        two_mass_step(P, 0, X, 0, 1, 0, u[k], Tl[k], 0.0, h, False)


@njit(cache=True)
def run_segments(P, X0, u, Tl, starts, length, kind, ts, substeps, w1_out, w2_out, dphi_out):
    """Run each segment s from state ``X0[s]`` (N_STATE values) at tick ``starts[s]`` for
    ``length`` ticks on the inputs ``u`` and ``Tl`` (per tick of the record); write w1, w2 and
    dphi of ticks ``starts[s] .. starts[s] + length - 1`` to row s of the outputs.

    Kind 0: ``u`` is T_ref and the motor states of X0 are used. Kind 1: ``u`` is T_mot (the
    motor states of X0 are ignored; the last tick of the record is held)."""
    X = np.empty(N_STATE)
    for s in range(starts.shape[0]):
        for j in range(N_STATE):
            X[j] = X0[s, j]
        k0 = starts[s]
        for j in range(length):
            w1_out[s, j] = X[W1]
            w2_out[s, j] = X[W2]
            dphi_out[s, j] = X[DPHI]
            _step(P, X, u, Tl, k0 + j, kind, ts, substeps)


@njit(cache=True)
def run_free(P, x0, u, Tl, kind, ts, substeps, out):
    """One free run over the whole record from state ``x0``: row k of ``out`` (n x N_STATE) is
    the state x_k (its motor states are those of the torque loop for kind 0; for kind 1 they are
    the previous tick's hold). Kind as in :func:`run_segments`."""
    X = np.empty(N_STATE)
    for j in range(N_STATE):
        X[j] = x0[j]
    for k in range(u.shape[0]):
        for j in range(N_STATE):
            out[k, j] = X[j]
        _step(P, X, u, Tl, k, kind, ts, substeps)


def run_segments_lanes(P, X0, u, Tl, starts, length, kind, ts, substeps, w1_out, w2_out):
    """:func:`run_segments` for :data:`LANES` runs at once, each on its own plant record and
    segment start states and load (the runs of a forward-difference Jacobian), the lanes
    innermost so that the tick's RK4 is vectorised over them; each lane's values are those
    :func:`run_segments` gives for its run, bit for bit (the same operations; the branch-free
    dead zone has the same bits as the branches).

    ``P``: (n_fields, LANES) the plant records; ``X0``: (LANES, S, N_STATE); ``Tl``: (LANES, n)
    the loads per tick; outputs (LANES, S, length) of w1 and w2."""
    # the lanes' states, the tick's loads and the plant records in one array at constant
    # offsets, passed in: LLVM then proves the lanes independent and vectorises the RK4 over
    # them (with separate arrays it needs run-time alias checks, as the closed loop's run_tiles
    # explains, and an array allocated inside is reached through its NRT struct)
    WS = np.empty((N_STATE + 1 + P.shape[0]) * LANES)
    _segments_lanes(WS, np.ascontiguousarray(P, dtype=np.float64), X0, u, Tl, starts, length, kind, ts, substeps,
                    w1_out, w2_out)  # fmt: skip


@njit(cache=True, error_model="numpy", _nrt=False)
def _segments_lanes(WS, P, X0, u, Tl, starts, length, kind, ts, substeps, w1_out, w2_out):
    W = LANES
    n = u.shape[0]
    xb = 0  # the states, then the tick's loads, then the plant records
    lb = N_STATE * W
    pb = lb + W
    for f in range(P.shape[0]):
        for i in range(W):
            WS[at(pb, f, W, i)] = P[f, i]
    h = ts / substeps
    for s in range(starts.shape[0]):
        for j in range(N_STATE):
            for i in range(W):
                WS[at(xb, j, W, i)] = X0[i, s, j]
        k0 = starts[s]
        for j in range(length):
            k = k0 + j
            for i in range(W):
                w1_out[i, s, j] = WS[at(xb, W1, W, i)]
                w2_out[i, s, j] = WS[at(xb, W2, W, i)]
                WS[at(lb, 0, W, i)] = Tl[i, k]
            if kind == 1:
                slope = (u[k + 1] - u[k]) / ts if k + 1 < n else 0.0
                for i in range(W):
                    WS[at(xb, TM, W, i)] = u[k]
                    WS[at(xb, DTM, W, i)] = slope
            uk = u[k]
            for _ in range(substeps):
                for i in range(W):
                    two_mass_step(WS, pb, WS, xb, W, i, uk, WS[at(lb, 0, W, i)], 0.0, h, False)
