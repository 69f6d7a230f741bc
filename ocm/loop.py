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
"""

from __future__ import annotations

import functools
import math
import types

from dataclasses import dataclass, field, replace
from typing import Sequence

import numba
import numpy as np
from numba import literally, njit, prange
from numba.extending import overload

from controller.kernels import CTRL_FIELDS, CTRL_STATE_FIELDS, _seed_step, initial_controller_state, seed_step
from controller.params import RT_FIELDS, ParameterSet, rt_record
from controller.rt import RT_SLOT_STATE, RT_XFADE_STATE, _rt_step, place_set, rt_step
from sim.config import DriveConfig, PlantConfig, SensorConfig, TimingConfig
from sim.layout import Layout, at, n_tiles, pack_lanes, unpack_lanes
from sim.plant import (
    MODELS,
    PLANT_FIELDS,
    STATE_FIELDS,
    _extended_outputs,
    _extended_step,
    plant_record,
    two_mass_outputs,
    two_mass_step,
)
from sim.plant import C0 as _C0
from sim.profiles import Drive, _drive_at, drive_has_brake, make_drive
from sim.sensors import (
    SENSOR_FIELDS,
    SENSOR_STATE_FIELDS,
    initial_sensor_state,
    sensor_keys,
    sensor_record,
    sensor_timing,
    sense,
    can_transfer,
    next_counters,
    tick_counters,
)

__all__ = [
    "SIGNALS",
    "CONTROLLERS",
    "ClosedLoop",
    "LoopState",
    "make_closed_loop",
    "initial_state",
    "advance",
    "simulate",
    "SimResult",
    "swap_parameters",
    "rt_counters",
    "inject_sensor_fault",
    "set_plant",
    "crossfade_running",
    "abort_crossfade",
]

#: recordable signals (column names of the time series)
SIGNALS = (
    "T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm",
    "w1_rad_s", "w2_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_load_meas_Nm",
    "T_brake_Nm", "T_dist_Nm", "dphi_rad", "w1_meas_rad_s", "w2_age_samples", "w3_rad_s",
    "w1_innovation_rad_s",
)  # fmt: skip
STATS = ("max_abs_T_gear_Nm", "max_abs_T_ctrl_Nm")
#: real-time step in the loop: "none" (T_ref = T_driver), "seed" (the seed's observer and an
#: expanded G_c(z), the SPEC workload) or "rt" (controller.rt: two parameter slots, envelope)
CONTROLLERS = {"none": 0, "seed": 1, "rt": 2}
#: w1_innovation_rad_s: w1_meas - w1_hat of the active observer before its update (NaN without one)

PARAM_LAYOUT = Layout.of(
    plant=PLANT_FIELDS, sensors=SENSOR_FIELDS, controller=CTRL_FIELDS, rt0=RT_FIELDS, rt1=RT_FIELDS
)
STATE_LAYOUT = Layout.of(
    plant=STATE_FIELDS["extended"],  # the widest model; two_mass leaves the last fields at 0
    sensors=SENSOR_STATE_FIELDS,
    controller=CTRL_STATE_FIELDS,
    rt0=RT_SLOT_STATE,
    rt1=RT_SLOT_STATE,
    rtx=RT_XFADE_STATE,
    signals=SIGNALS,
    stats=STATS,
)
# compile-time constants of the banks (kernels need constant section offsets to vectorise)
NP = PARAM_LAYOUT.n_fields
NS = STATE_LAYOUT.n_fields
NW = NP + NS  # fields per lane of the workspace bank
OP_PLANT, OP_SENS, OP_CTRL, OP_RT0, OP_RT1 = (
    PARAM_LAYOUT[n].offset for n in ("plant", "sensors", "controller", "rt0", "rt1")
)
OS_PLANT, OS_SENS, OS_CTRL, OS_RT0, OS_RT1, OS_RTX, OS_SIG, OS_STAT = (
    STATE_LAYOUT[n].offset for n in ("plant", "sensors", "controller", "rt0", "rt1", "rtx", "signals", "stats")
)
(G_TDRV, G_TREF, G_TMOT, G_TCTRL, G_TGEAR, G_TGH, G_TLOAD, G_W1, G_W2, G_W2M, G_W2V, G_TME, G_TLM,
 G_TB, G_TDIST, G_DPHI, G_W1M, G_AGE, G_W3, G_INNOV) = range(len(SIGNALS))  # fmt: skip
# where the active observer's w1 estimate lives (for the recorded innovation w1_meas - w1_hat)
_CTRL_NONE, _CTRL_SEED, _CTRL_RT = 0, 1, 2
_RT_W1H = RT_SLOT_STATE.index("w1h")
_SEED_W1H = CTRL_STATE_FIELDS.index("w1h")
_RTX_ACTIVE = RT_XFADE_STATE.index("active")
# compile-time feature flags of a run
F_JITTER = 1  # CAN latency jitter: each lane reads its own ring slot
F_FULL_LOAD = 2  # quadratic, sign-dependent or brake load terms are present
F_NOISE = 4  # some lane has sensor noise or CAN frame loss
# structural integers shared by all lanes
I_N, I_J, I_PF, I_L, I_TIMEOUT, I_NOBS, I_NSUB = range(7)

#: lanes per tile for batches (measured: 16 vectorises the whole tick, 8 did not pay off)
BATCH_TILE = 16


# ---------------------------------------------------------------------------------------------
# compiled core
# ---------------------------------------------------------------------------------------------


def realtime_step(ctrl, P, S, CR, tb, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td):
    """The real-time step of kind ``ctrl`` (CONTROLLERS) for lane i of the tile at ``tb``:
    returns (T_ref, T_ctrl, T_gear_hat). Compiled, ``ctrl`` must be a compile-time constant:
    only that kind is typed and compiled (numba ``overload``)."""
    if ctrl == CONTROLLERS["seed"]:
        return seed_step(P, tb + OP_CTRL * W, S, tb + (NP + OS_CTRL) * W, CR, rc0, W, i, oslot, nobs, w1m, w2m, w2v,
                         tme, Td)  # fmt: skip
    if ctrl == CONTROLLERS["rt"]:
        return rt_step(P, tb + OP_RT0 * W, tb + OP_RT1 * W, S, tb + (NP + OS_RT0) * W, tb + (NP + OS_RT1) * W,
                       tb + (NP + OS_RTX) * W, CR, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td)  # fmt: skip
    return Td, 0.0, 0.0


@overload(realtime_step, inline="always")
def _ol_realtime_step(ctrl, P, S, CR, tb, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td):
    if not isinstance(ctrl, numba.types.IntegerLiteral):
        raise numba.errors.TypingError(f"the controller kind must be a compile-time constant, got {ctrl}")
    kind = ctrl.literal_value
    if kind == CONTROLLERS["seed"]:

        def impl(ctrl, P, S, CR, tb, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td):
            return _seed_step(P, tb + OP_CTRL * W, S, tb + (NP + OS_CTRL) * W, CR, rc0, W, i, oslot, nobs, w1m, w2m,
                             w2v, tme, Td)  # fmt: skip

    elif kind == CONTROLLERS["rt"]:

        def impl(ctrl, P, S, CR, tb, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td):
            return _rt_step(P, tb + OP_RT0 * W, tb + OP_RT1 * W, S, tb + (NP + OS_RT0) * W, tb + (NP + OS_RT1) * W,
                           tb + (NP + OS_RTX) * W, CR, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td)  # fmt: skip

    else:

        def impl(ctrl, P, S, CR, tb, rc0, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td):
            return Td, 0.0, 0.0

    return impl


# A user plant's kernels (sim.userplant): the loop's code compiled again with these names bound
# to the model's kernels (:func:`_user_runners`). The built-in models never reach them (the
# branches on the literal ``model`` are pruned); the bodies here only keep the names typed.
@njit(cache=True, no_cpython_wrapper=True)
def _user_outputs(P, pb, X, xb, W, i, Tl, Tb):
    return 0.0, 0.0, 0.0


@njit(cache=True, no_cpython_wrapper=True)
def _user_step(P, pb, X, xb, W, i, Tref, Tl, Tb, h):
    pass


@njit(cache=True, no_cpython_wrapper=True)
def _user_recorded(X, xb, W, i):
    return np.nan, np.nan


@njit(cache=True, error_model="numpy", _nrt=False)
def _run_tiles(W, model, ctrl, features, WS, SR, CR, D, k0, n, ints, ts, REC, sel, rec_every, rec_first, g0):
    """Run every tile of the workspace bank WS (per tile: the parameter fields, then the state
    fields) over ticks k0 .. k0+n-1 of the drive record D, in place.

    Parameters and state share one array so that LLVM can prove their lanes independent from
    constant offsets alone (separate arrays need run-time alias checks, too many to vectorise).
    """
    # compile-time constants; not reassigned, so that numba prunes the dead branches
    literally(W)
    literally(model)
    literally(ctrl)
    literally(features)
    jitter = (features & F_JITTER) != 0
    full = (features & F_FULL_LOAD) != 0
    noise = (features & F_NOISE) != 0
    P = WS
    S = WS
    NT = WS.size // (NW * W)
    N = ints[I_N]
    J = ints[I_J]
    Pf = ints[I_PF]
    L = ints[I_L]
    timeout = ints[I_TIMEOUT]
    nobs = ints[I_NOBS]
    nsub = ints[I_NSUB]
    h = ts / nsub
    nrings = max(nobs, 1)
    n_sel = sel.size
    Bp = REC.shape[2]
    # tick counters, advanced without integer division (see sim.sensors.next_counters)
    wslot, s_nj, rslot_nj = tick_counters(k0, N, Pf, L)
    fph = (k0 - N) % Pf
    oslot = k0 % nrings
    rec_in = (rec_first - k0) if rec_every > 0 else -1  # ticks until the next recorded one
    j_rec = 0
    for k in range(n):
        kk = k0 + k
        Td, Tb, Tdist = _drive_at(D, kk)
        rec_now = rec_in == 0
        for t in range(NT):
            pp = t * NW * W + OP_PLANT * W
            ps = t * NW * W + OP_SENS * W
            sp = t * NW * W + (NP + OS_PLANT) * W
            ss = t * NW * W + (NP + OS_SENS) * W
            sg = t * NW * W + (NP + OS_SIG) * W
            st = t * NW * W + (NP + OS_STAT) * W
            rs = t * L * W
            rc = t * 2 * nrings * W
            rc1 = rc + nrings * W
            for i in range(W):
                can_transfer(
                    P, ps, S, ss, SR, rs, W, i, kk, S[at(sp, 1, W, i)], wslot, s_nj, rslot_nj, N, J, Pf, L,
                    jitter, noise,
                )  # fmt: skip
            for i in range(W):
                Tl = P[at(pp, _C0, W, i)] + Tdist
                if model == 0:
                    Tg, TL, Tm = two_mass_outputs(P, pp, S, sp, W, i, Tl, Tb, full)
                elif model == 1:
                    Tg, TL, Tm = _extended_outputs(P, pp, S, sp, W, i, Tl, Tb)
                else:
                    Tg, TL, Tm = _user_outputs(P, pp, S, sp, W, i, Tl, Tb)
                w1 = S[at(sp, 0, W, i)]
                w2 = S[at(sp, 1, W, i)]
                w1m, w2m, w2v, tme, tlm, age = sense(P, ps, S, ss, W, i, kk, w1, Tm, TL, timeout, noise)
                if rec_now:  # the active observer's innovation, before its update
                    tb = t * NW * W
                    if ctrl == _CTRL_RT:
                        sb = tb + (NP + OS_RT1) * W if S[at(tb + (NP + OS_RTX) * W, _RTX_ACTIVE, W, i)] > 0.5 \
                            else tb + (NP + OS_RT0) * W  # fmt: skip
                        S[at(sg, G_INNOV, W, i)] = w1m - S[at(sb, _RT_W1H, W, i)]
                    elif ctrl == _CTRL_SEED:
                        S[at(sg, G_INNOV, W, i)] = w1m - S[at(tb + (NP + OS_CTRL) * W, _SEED_W1H, W, i)]
                    else:
                        S[at(sg, G_INNOV, W, i)] = np.nan
                Tref, Tc, Tgh = realtime_step(
                    ctrl, P, S, CR, t * NW * W, rc, rc1, W, i, oslot, nobs, w1m, w2m, w2v, tme, Td
                )
                S[at(sg, G_TREF, W, i)] = Tref
                S[at(st, 0, W, i)] = max(S[at(st, 0, W, i)], abs(Tg))
                S[at(st, 1, W, i)] = max(S[at(st, 1, W, i)], abs(Tc))
                if rec_now:
                    S[at(sg, G_TDRV, W, i)] = Td
                    S[at(sg, G_TMOT, W, i)] = Tm
                    S[at(sg, G_TCTRL, W, i)] = Tc
                    S[at(sg, G_TGEAR, W, i)] = Tg
                    S[at(sg, G_TGH, W, i)] = Tgh
                    S[at(sg, G_TLOAD, W, i)] = TL
                    S[at(sg, G_W1, W, i)] = w1
                    S[at(sg, G_W2, W, i)] = w2
                    S[at(sg, G_W2M, W, i)] = w2m
                    S[at(sg, G_W2V, W, i)] = w2v
                    S[at(sg, G_TME, W, i)] = tme
                    S[at(sg, G_TLM, W, i)] = tlm
                    S[at(sg, G_TB, W, i)] = Tb
                    S[at(sg, G_TDIST, W, i)] = Tdist
                    S[at(sg, G_W1M, W, i)] = w1m
                    S[at(sg, G_AGE, W, i)] = age
                    if model == 2:
                        dph, w3 = _user_recorded(S, sp, W, i)
                        S[at(sg, G_DPHI, W, i)] = dph
                        S[at(sg, G_W3, W, i)] = w3
                    else:
                        S[at(sg, G_DPHI, W, i)] = S[at(sp, 2, W, i)]
                        S[at(sg, G_W3, W, i)] = S[at(sp, 5, W, i)]
            for _ in range(nsub):
                for i in range(W):
                    Tl = P[at(pp, _C0, W, i)] + Tdist
                    Tref = S[at(sg, G_TREF, W, i)]
                    if model == 0:
                        two_mass_step(P, pp, S, sp, W, i, Tref, Tl, Tb, h, full)
                    elif model == 1:
                        _extended_step(P, pp, S, sp, W, i, Tref, Tl, Tb, h)
                    else:
                        _user_step(P, pp, S, sp, W, i, Tref, Tl, Tb, h)
            if rec_now:
                for i in range(W):
                    g = g0 + t * W + i
                    if g < Bp:
                        for r in range(n_sel):
                            REC[r, j_rec, g] = S[at(sg, sel[r], W, i)]
        wslot, s_nj, rslot_nj, fph = next_counters(wslot, s_nj, rslot_nj, fph, kk, N, Pf, L)
        oslot += 1
        if oslot == nrings:
            oslot = 0
        if rec_now:
            j_rec += 1
            rec_in = rec_every
        rec_in -= 1


@njit(cache=True, parallel=True, error_model="numpy")
def _run_batch(W, model, ctrl, features, WS, SR, CR, D, k0, n, ints, ts, REC, sel, rec_every, rec_first, n_chunks):
    """The tiles split into ``n_chunks`` contiguous chunks, one per thread."""
    literally(W)
    literally(model)
    literally(ctrl)
    literally(features)
    NT = WS.size // (NW * W)
    L = ints[I_L]
    nrings = max(ints[I_NOBS], 1)
    per = (NT + n_chunks - 1) // n_chunks
    for c in prange(n_chunks):
        t0 = c * per
        t1 = min(NT, t0 + per)
        if t1 > t0:
            _run_tiles(
                W, model, ctrl, features,
                WS[t0 * NW * W : t1 * NW * W],
                SR[t0 * L * W : t1 * L * W], CR[t0 * 2 * nrings * W : t1 * 2 * nrings * W],
                D, k0, n, ints, ts, REC, sel, rec_every, rec_first, t0 * W,
            )  # fmt: skip


def _call_specialised(dispatcher, literals: tuple, args: tuple, typed: tuple | None = None):
    """Call ``dispatcher(*literals, *args)`` with ``literals`` as compile-time constants.
    ``typed``: the arguments whose types can vary between calls (the caller guarantees the
    types of the others: arrays it allocated itself); default all.

    numba's ``literally`` re-runs type inference on every call (about a second); once the
    specialisation exists, its compiled entry point is called directly instead.
    """
    if numba.config.DISABLE_JIT:  # plain Python, for debugging: the same code, interpreted
        return dispatcher(*literals, *args)
    # numba.typeof of every argument costs more than a short run: the entry point is looked up
    # by a cheap key of the argument types (dtype, dimensions, layout, writability of arrays)
    # and of the literals with their types (True == 1 == 1.0 as keys, not as numba types)
    key = (id(dispatcher), tuple((type(v), v) for v in literals), len(args)) + tuple(
        (a.dtype.num, a.ndim, a.flags.c_contiguous, a.flags.f_contiguous, a.flags.writeable)
        if isinstance(a, np.ndarray) else type(a) for a in (args if typed is None else typed))  # fmt: skip
    entry = _ENTRY_POINTS.get(key)
    if entry is None:
        sig = tuple(numba.types.literal(v) for v in literals) + tuple(numba.typeof(a) for a in args)
        cres = dispatcher.overloads.get(sig)
        if cres is None:
            dispatcher.compile(sig)  # straight to the literal signature (or load it from the cache)
            cres = dispatcher.overloads[sig]
        entry = _ENTRY_POINTS[key] = cres.entry_point
    return entry(*literals, *args)


_ENTRY_POINTS: dict[tuple, object] = {}


@functools.cache  # per model object (sim.userplant.PlantModel hashes by identity)
def _user_runners(model) -> tuple:
    """(run_tiles, run_batch) for a user plant: the same code as :func:`_run_tiles` and
    :func:`_run_batch`, its plant names bound to the model's kernels. Compiled once per model
    and process (numba cannot cache a function that calls a user's function)."""
    from sim.userplant import kernels

    k = kernels(model)

    def rebind(f, **names):
        g = dict(f.py_func.__globals__, **names)
        return types.FunctionType(f.py_func.__code__, g, f.py_func.__name__, f.py_func.__defaults__)

    tiles = njit(error_model="numpy", _nrt=False)(
        rebind(_run_tiles, _user_outputs=k.outputs, _user_step=k.step, _user_recorded=k.recorded)
    )
    batch = njit(parallel=True, error_model="numpy")(rebind(_run_batch, _run_tiles=tiles))
    return tiles, batch


# ---------------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClosedLoop:
    """A composed closed loop of one or more vehicles: the recipe of a run (immutable).

    Build it with :func:`make_closed_loop`. ``P`` is the parameter bank (read only), ``ints``
    the structural integers shared by all vehicles.
    """

    n_lanes: int
    W: int
    model: int
    ctrl: int
    features: int
    P: np.ndarray
    ints: np.ndarray
    ts: float
    drive: Drive
    n_threads: int
    #: a user plant's :class:`sim.userplant.PlantModel` (model "user"), else None
    plant_model: object = None

    @property
    def n_ticks(self) -> int:
        """Ticks of the configured drive."""
        return self.drive.n_ticks

    @property
    def model_name(self) -> str:
        return next(m for m, c in MODELS.items() if c == self.model)

    @property
    def state_fields(self) -> tuple[str, ...]:
        """Names of the plant state of the loop's model."""
        return self.plant_model.state_fields if self.plant_model is not None else STATE_FIELDS[self.model_name]


@dataclass(frozen=True)
class LoopState:
    """State of a closed loop at tick ``k``: the state bank and the two delay lines."""

    k: int
    S: np.ndarray
    SR: np.ndarray
    CR: np.ndarray

    def copy(self) -> "LoopState":
        return LoopState(self.k, self.S.copy(), self.SR.copy(), self.CR.copy())


def _as_list(x, n: int, name: str) -> list:
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ValueError(f"{name}: got {len(x)} entries for {n} vehicles")
        return list(x)
    return [x] * n


def make_closed_loop(
    plants: PlantConfig | Sequence[PlantConfig],
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    controller: ParameterSet | np.ndarray | Sequence[ParameterSet | np.ndarray] | None = None,
    *,
    observer_delay_samples: int | None = None,
    seed: int = 0,
    vehicle_ids: Sequence[int] | None = None,
    n_threads: int | None = None,
) -> ClosedLoop:
    """Compose plant(s), sensors, drive and a real-time step into a runnable closed loop.

    ``controller`` is a :class:`controller.params.ParameterSet` (the real-time layer of
    :mod:`controller.rt`), a record of :func:`controller.kernels.seed_record` (the seed's
    structure without envelope, as in the SPEC workload), one for all vehicles or one per
    vehicle, or None to run without control. ``observer_delay_samples``
    is the CAN delay the observer assumes (default: the sensors' delay). ``seed`` seeds the
    sensor noise: vehicle ``vehicle_ids[j]`` (default ``j``) gets that child of
    ``SeedSequence(seed)``, so a vehicle has the same noise alone and in any batch.
    """
    plants = list(plants) if isinstance(plants, (list, tuple)) else [plants]
    B = len(plants)
    if B < 1:
        raise ValueError("need at least one plant")
    models = {p.model for p in plants}
    if len(models) != 1:
        raise ValueError(f"all vehicles of a batch must use the same plant model, got {sorted(models)}")
    model = MODELS[models.pop()]
    plant_model = None
    if model == MODELS["user"]:
        from sim.userplant import resolve

        specs = {p.user.model for p in plants}
        if len(specs) != 1:
            raise ValueError(f"all vehicles of a batch must use the same user plant model, got {sorted(specs)}")
        plant_model = resolve(plants[0])
    W = 1 if B == 1 else BATCH_TILE
    ctrl_recs = _as_list(controller, B, "controller") if controller is not None else [None] * B
    kinds = {type(c) for c in ctrl_recs}
    if controller is None:
        ctrl = CONTROLLERS["none"]
    elif kinds == {ParameterSet}:
        ctrl = CONTROLLERS["rt"]
        delays = {c.observer.delay_samples for c in ctrl_recs}
        if len(delays) != 1:
            raise ValueError(f"all parameter sets of a batch must assume the same CAN delay, got {sorted(delays)}")
        if observer_delay_samples is None:
            observer_delay_samples = delays.pop()
        elif delays != {observer_delay_samples}:
            raise ValueError(f"observer_delay_samples={observer_delay_samples} but the parameter sets assume {delays}")
        bad_ts = {c.sample_time_s for c in ctrl_recs} - {timing.sample_time_s}
        if bad_ts:
            raise ValueError(f"parameter sets are for sample time {bad_ts}, the loop runs {timing.sample_time_s} s")
    elif all(isinstance(c, np.ndarray) for c in ctrl_recs):
        ctrl = CONTROLLERS["seed"]
    else:
        raise ValueError("controller must be None, seed records (arrays) or ParameterSet objects, not a mix")
    ids = list(range(B)) if vehicle_ids is None else [int(v) for v in vehicle_ids]
    if len(ids) != B or min(ids) < 0:
        raise ValueError(f"vehicle_ids must be {B} integers >= 0, got {vehicle_ids}")
    keys = sensor_keys(seed, ids)
    rows = np.zeros((B, NP))
    for i, (p, c) in enumerate(zip(plants, ctrl_recs)):
        rows[i, PARAM_LAYOUT["plant"].offset : OP_PLANT + len(PLANT_FIELDS)] = plant_record(p, timing)
        rows[i, OP_SENS : OP_SENS + len(SENSOR_FIELDS)] = sensor_record(sensors, timing, keys[i])
        if isinstance(c, ParameterSet):
            rec = rt_record(c)
            rows[i, OP_RT0 : OP_RT0 + len(RT_FIELDS)] = rec
            rows[i, OP_RT1 : OP_RT1 + len(RT_FIELDS)] = rec
        elif c is not None:
            c = np.asarray(c, dtype=np.float64)
            if c.shape != (len(CTRL_FIELDS),):
                raise ValueError(f"controller record must have shape ({len(CTRL_FIELDS)},), got {c.shape}")
            rows[i, OP_CTRL : OP_CTRL + len(CTRL_FIELDS)] = c
    P = pack_lanes(rows, W)
    P.flags.writeable = False
    N, J, Pf, L, timeout = sensor_timing(sensors)
    nobs = N if observer_delay_samples is None else int(observer_delay_samples)
    if nobs < 0:
        raise ValueError(f"observer_delay_samples must be >= 0, got {nobs}")
    ints = np.array([N, J, Pf, L, timeout, nobs, timing.rk4_substeps], dtype=np.int64)
    ints.flags.writeable = False
    threads = n_threads or numba.get_num_threads()
    drv = make_drive(drive, timing.sample_time_s)
    pl = PARAM_LAYOUT["plant"]
    nonlinear = rows[:, [pl.index("c2"), pl.index("cc2")]].any() or drive_has_brake(drv)
    sl = PARAM_LAYOUT["sensors"]
    noisy = rows[:, [sl.index(f) for f in ("sd_w1", "sd_w2", "sd_tl", "p_loss")]].any()
    features = (
        (F_JITTER if J > 0 else 0)
        | (F_FULL_LOAD if nonlinear or model != MODELS["two_mass"] else 0)
        | (F_NOISE if noisy else 0)
    )
    return ClosedLoop(
        n_lanes=B,
        W=W,
        model=model,
        ctrl=ctrl,
        features=features,
        P=P,
        ints=ints,
        ts=timing.sample_time_s,
        drive=drv,
        n_threads=max(1, min(threads, n_tiles(B, W))),
        plant_model=plant_model,
    )


def initial_state(loop: ClosedLoop, plant_state: np.ndarray | None = None) -> LoopState:
    """State at tick 0: empty delay lines, observer and controller at 0, the plants at rest or at
    ``plant_state`` (shape (n_state,) for all vehicles or (n_vehicles, n_state); fields
    :attr:`ClosedLoop.state_fields`, see also :func:`sim.plant.initial_plant_state`)."""
    B = loop.n_lanes
    n_x = len(loop.state_fields)
    rows = np.zeros((B, NS))
    if plant_state is not None:
        x = np.asarray(plant_state, dtype=np.float64)
        if x.shape not in ((n_x,), (B, n_x)):
            raise ValueError(f"plant_state must have shape ({n_x},) or ({B}, {n_x}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("plant_state must be finite")
        rows[:, OS_PLANT : OS_PLANT + n_x] = x
    rows[:, OS_SENS : OS_SENS + len(SENSOR_STATE_FIELDS)] = initial_sensor_state()
    rows[:, OS_CTRL : OS_CTRL + len(CTRL_STATE_FIELDS)] = initial_controller_state()
    S = pack_lanes(rows, loop.W)
    T = n_tiles(B, loop.W)
    SR = np.zeros(T * int(loop.ints[I_L]) * loop.W)
    CR = np.zeros(T * 2 * max(int(loop.ints[I_NOBS]), 1) * loop.W)
    return LoopState(0, S, SR, CR)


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
    run_tiles, run_batch = (_run_tiles, _run_batch) if loop.plant_model is None else _user_runners(loop.plant_model)
    if loop.n_threads > 1:
        _call_specialised(run_batch, literals, args + (loop.n_threads,), typed)
    else:
        _call_specialised(run_tiles, literals, args + (0,), typed)
    S = np.ascontiguousarray(tiles[:, NP:, :]).ravel()
    return LoopState(k0 + n, S, SR, CR), {name: REC[r] for r, name in enumerate(record)}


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
    news = _as_list(new, len(lanes), "new")
    for ps in news:
        if ps.sample_time_s != loop.ts:
            raise ValueError(f"set {ps.id!r} is for a sample time of {ps.sample_time_s} s, the loop runs {loop.ts} s")
    P = unpack_lanes(loop.P, NP, W, B)
    S = unpack_lanes(state.S, NS, W, B)
    T = n_tiles(B, W)
    n = max(int(loop.ints[I_NOBS]), 1)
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
    from controller.rt import NSAT

    if not crossfade_running(loop, state)[_lanes(loop, vehicles)].all():
        raise ValueError("no cross-fade is running: the incoming slot is the active one")
    B, W = loop.n_lanes, loop.W
    S = unpack_lanes(state.S, NS, W, B)
    n = max(int(loop.ints[I_NOBS]), 1)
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
    from sim.sensors import FAULT_CODES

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
    return _with_params(loop, P)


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
        from sim.userplant import resolve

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


def _counter_columns():
    from controller.rt import COUNTERS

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

