"""The compiled core of the closed loop: one tick of plant, sensors and real-time step per
vehicle lane, over tiles of lanes, and the dispatch of its compile-time specialisations."""

from __future__ import annotations

import functools
import os
import types
from pathlib import Path

import numba
import numpy as np
from numba import literally, njit, prange
from numba.extending import overload

from controller.kernels import seed_step, seed_step_kernel
from controller.rt import rt_step, rt_step_kernel
from ocm.loop.layout import (CONTROLLERS, CTRL_RT, CTRL_SEED, F_FAULTS, F_FULL_LOAD, F_JITTER, F_NOISE, G_AGE, G_DPHI, G_INNOV, G_TB,
                             G_TCTRL, G_TDIST, G_TDRV, G_TGEAR, G_TGH, G_TLM, G_TLOAD, G_TME, G_TMOT, G_TREF, G_W1, G_W1M,
                             G_W2, G_W2M, G_W2NEW, G_W2V, G_W3, I_J, I_L, I_N, I_NOBS, I_NRING, I_NSUB, I_PF, I_TIMEOUT, NP, NW, OP_CTRL,
                             OP_PLANT, OP_RT0, OP_RT1, OP_SENS, OS_CTRL, OS_PLANT, OS_RT0, OS_RT1, OS_RTX, OS_SENS, OS_SIG,
                             OS_STAT, RT_W1H, RTX_ACTIVE, SEED_W1H)  # fmt: skip
from sim.fmu import fmu_outputs, fmu_step
from sim.layout import at
from sim.plant import C0 as LOAD_C0
from sim.plant import extended_outputs_kernel, extended_step_kernel, two_mass_outputs, two_mass_step
from sim.profiles import drive_at_kernel
from sim.sensors import can_transfer, next_counters, sense, tick_counters

__all__ = ["realtime_step", "run_tiles", "run_batch", "call_specialised", "user_runners"]


def realtime_step(ctrl, P, S, CR, tb, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas, w2_valid,
                  w2_new, w2_age, T_mot_est, T_drv):  # fmt: skip
    """The real-time step of kind ``ctrl`` (CONTROLLERS) for lane i of the tile at ``tb``:
    returns (T_ref, T_ctrl, T_gear_hat). Compiled, ``ctrl`` must be a compile-time constant:
    only that kind is typed and compiled (numba ``overload``)."""
    if ctrl == CONTROLLERS["seed"]:
        return seed_step(P, tb + OP_CTRL * W, S, tb + (NP + OS_CTRL) * W, CR, ring0, W, i, ring_slot, n_delay, w1_meas,
                         w2_meas, w2_valid, T_mot_est, T_drv)  # fmt: skip
    if ctrl == CONTROLLERS["rt"]:
        return rt_step(P, tb + OP_RT0 * W, tb + OP_RT1 * W, S, tb + (NP + OS_RT0) * W, tb + (NP + OS_RT1) * W,
                       tb + (NP + OS_RTX) * W, CR, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas,
                       w2_valid, w2_new, w2_age, T_mot_est, T_drv)  # fmt: skip
    return T_drv, 0.0, 0.0


@overload(realtime_step, jit_options={"forceinline": True})
def _ol_realtime_step(ctrl, P, S, CR, tb, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas, w2_valid,
                      w2_new, w2_age, T_mot_est, T_drv):  # fmt: skip
    if not isinstance(ctrl, numba.types.IntegerLiteral):
        raise numba.errors.TypingError(f"the controller kind must be a compile-time constant, got {ctrl}")
    kind = ctrl.literal_value
    if kind == CONTROLLERS["seed"]:

        def impl(ctrl, P, S, CR, tb, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas, w2_valid, w2_new,
                 w2_age, T_mot_est, T_drv):  # fmt: skip
            return seed_step_kernel(P, tb + OP_CTRL * W, S, tb + (NP + OS_CTRL) * W, CR, ring0, W, i, ring_slot, n_delay,
                                    w1_meas, w2_meas, w2_valid, T_mot_est, T_drv)  # fmt: skip

    elif kind == CONTROLLERS["rt"]:

        def impl(ctrl, P, S, CR, tb, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas, w2_valid, w2_new,
                 w2_age, T_mot_est, T_drv):  # fmt: skip
            return rt_step_kernel(P, tb + OP_RT0 * W, tb + OP_RT1 * W, S, tb + (NP + OS_RT0) * W, tb + (NP + OS_RT1) * W,
                                  tb + (NP + OS_RTX) * W, CR, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas,
                                  w2_meas, w2_valid, w2_new, w2_age, T_mot_est, T_drv)  # fmt: skip

    else:

        def impl(ctrl, P, S, CR, tb, ring0, ring1, W, i, ring_slot, n_delay, n_ring, w1_meas, w2_meas, w2_valid, w2_new,
                 w2_age, T_mot_est, T_drv):  # fmt: skip
            return T_drv, 0.0, 0.0

    return impl


# A user plant's kernels (sim.userplant): the loop's code compiled again with these names bound
# to the model's kernels (:func:`user_runners`). The built-in models and FMUs never reach them
# (the branches on the literal ``model`` are pruned); the bodies here only keep the names typed.
@njit(cache=True, no_cpython_wrapper=True)
def _user_outputs(P, pb, X, xb, W, i, T_load_in, T_brake):
    return 0.0, 0.0, 0.0


@njit(cache=True, no_cpython_wrapper=True)
def _user_step(P, pb, X, xb, W, i, T_ref, T_load_in, T_brake, h):
    pass


@njit(cache=True, no_cpython_wrapper=True)
def _user_recorded(X, xb, W, i):
    return np.nan, np.nan


@njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True)
def _record(REC, S, sg, sel, j_rec, g_first, W):
    """Copy the recorded signals of a tile's lanes into column j_rec of REC. A call of its own
    (not inlined): its addressing then runs on recorded ticks only, not on every tick."""
    Bp = REC.shape[2]
    for i in range(W):
        g = g_first + i
        if g < Bp:
            for r in range(sel.size):
                REC[r, j_rec, g] = S[at(sg, sel[r], W, i)]


@njit(cache=True, error_model="numpy", _nrt=False)
def run_tiles(W, model, ctrl, features, WS, SR, CR, D, k0, n, ints, ts, REC, sel, rec_every, rec_first, g0):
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
    faults = (features & F_FAULTS) != 0
    P = WS
    S = WS
    # one lane is one tile (ocm.loop.build): a constant, so that the tile's offsets fold away
    NT = 1 if W == 1 else WS.size // (NW * W)
    N = ints[I_N]
    J = ints[I_J]
    Pf = ints[I_PF]
    L = ints[I_L]
    timeout = ints[I_TIMEOUT]
    n_delay = ints[I_NOBS]
    nsub = ints[I_NSUB]
    h = ts / nsub
    nrings = ints[I_NRING]
    # tick counters, advanced without integer division (see sim.sensors.next_counters)
    wslot, s_nj, rslot_nj = tick_counters(k0, N, Pf, L)
    fph = (k0 - N) % Pf
    ring_slot = k0 % nrings
    rec_in = (rec_first - k0) if rec_every > 0 else -1  # ticks until the next recorded one
    j_rec = 0
    # the drive one tick ahead: its sines (a function of the tick alone) then run beside this
    # tick's sensors, real-time step and RK4 instead of ahead of them on the tick's chain.
    # Inlined by LLVM (sim.profiles.drive_at_kernel): 2 % faster on the SPEC workload than a
    # call; inlined in numba's IR it made every specialisation compile 2 - 3 s longer
    T_drv_n, T_brake_n, T_dist_n = drive_at_kernel(D, k0)
    for k in range(n):
        kk = k0 + k
        T_drv, T_brake, T_dist = T_drv_n, T_brake_n, T_dist_n
        T_drv_n, T_brake_n, T_dist_n = drive_at_kernel(D, kk + 1)
        rec_now = rec_in == 0
        for t in range(NT):
            pp = t * NW * W + OP_PLANT * W
            ps = t * NW * W + OP_SENS * W
            sp = t * NW * W + (NP + OS_PLANT) * W
            ss = t * NW * W + (NP + OS_SENS) * W
            sg = t * NW * W + (NP + OS_SIG) * W
            st = t * NW * W + (NP + OS_STAT) * W
            rs = t * L * W
            ring0 = t * 2 * nrings * W
            ring1 = ring0 + nrings * W
            for i in range(W):
                can_transfer(
                    P, ps, S, ss, SR, rs, W, i, kk, S[at(sp, 1, W, i)], wslot, s_nj, rslot_nj, N, J, Pf, L,
                    jitter, noise,
                )  # fmt: skip
            for i in range(W):
                T_load_in = P[at(pp, LOAD_C0, W, i)] + T_dist
                if model == 0:
                    T_gear, T_load, T_mot = two_mass_outputs(P, pp, S, sp, W, i, T_load_in, T_brake, full)
                elif model == 1:
                    T_gear, T_load, T_mot = extended_outputs_kernel(P, pp, S, sp, W, i, T_load_in, T_brake)
                elif model == 2:
                    T_gear, T_load, T_mot = _user_outputs(P, pp, S, sp, W, i, T_load_in, T_brake)
                else:
                    T_gear, T_load, T_mot = fmu_outputs(P, pp, S, sp, W, i, T_load_in, T_brake)
                w1 = S[at(sp, 0, W, i)]
                w2 = S[at(sp, 1, W, i)]
                w1_meas, w2_meas, w2_valid, T_mot_est, T_load_meas, w2_age, w2_new = sense(
                    P, ps, S, ss, W, i, kk, w1, T_mot, T_load, timeout, noise, faults)
                if rec_now:  # the active observer's innovation, before its update
                    tb = t * NW * W
                    if ctrl == CTRL_RT:
                        sb = tb + (NP + OS_RT1) * W if S[at(tb + (NP + OS_RTX) * W, RTX_ACTIVE, W, i)] > 0.5 \
                            else tb + (NP + OS_RT0) * W  # fmt: skip
                        S[at(sg, G_INNOV, W, i)] = w1_meas - S[at(sb, RT_W1H, W, i)]
                    elif ctrl == CTRL_SEED:
                        S[at(sg, G_INNOV, W, i)] = w1_meas - S[at(tb + (NP + OS_CTRL) * W, SEED_W1H, W, i)]
                    else:
                        S[at(sg, G_INNOV, W, i)] = np.nan
                T_ref, T_ctrl, T_gear_hat = realtime_step(
                    ctrl, P, S, CR, t * NW * W, ring0, ring1, W, i, ring_slot, n_delay, nrings, w1_meas, w2_meas, w2_valid,
                    w2_new, np.float64(w2_age), T_mot_est, T_drv,
                )
                S[at(sg, G_TREF, W, i)] = T_ref
                S[at(st, 0, W, i)] = max(S[at(st, 0, W, i)], abs(T_gear))
                S[at(st, 1, W, i)] = max(S[at(st, 1, W, i)], abs(T_ctrl))
                if rec_now:
                    S[at(sg, G_TDRV, W, i)] = T_drv
                    S[at(sg, G_TMOT, W, i)] = T_mot
                    S[at(sg, G_TCTRL, W, i)] = T_ctrl
                    S[at(sg, G_TGEAR, W, i)] = T_gear
                    S[at(sg, G_TGH, W, i)] = T_gear_hat
                    S[at(sg, G_TLOAD, W, i)] = T_load
                    S[at(sg, G_W1, W, i)] = w1
                    S[at(sg, G_W2, W, i)] = w2
                    S[at(sg, G_W2M, W, i)] = w2_meas
                    S[at(sg, G_W2V, W, i)] = w2_valid
                    S[at(sg, G_TME, W, i)] = T_mot_est
                    S[at(sg, G_TLM, W, i)] = T_load_meas
                    S[at(sg, G_TB, W, i)] = T_brake
                    S[at(sg, G_TDIST, W, i)] = T_dist
                    S[at(sg, G_W1M, W, i)] = w1_meas
                    S[at(sg, G_AGE, W, i)] = w2_age
                    S[at(sg, G_W2NEW, W, i)] = w2_new
                    if model == 2:
                        dph, w3 = _user_recorded(S, sp, W, i)
                        S[at(sg, G_DPHI, W, i)] = dph
                        S[at(sg, G_W3, W, i)] = w3
                    elif model == 3:  # an FMU's twist and third mass are its own
                        S[at(sg, G_DPHI, W, i)] = np.nan
                        S[at(sg, G_W3, W, i)] = np.nan
                    else:
                        S[at(sg, G_DPHI, W, i)] = S[at(sp, 2, W, i)]
                        S[at(sg, G_W3, W, i)] = S[at(sp, 5, W, i)]
            for _ in range(nsub):
                for i in range(W):
                    T_load_in = P[at(pp, LOAD_C0, W, i)] + T_dist
                    if W != 1:  # one lane: T_ref stays in a register (no store-to-load on the tick's chain)
                        T_ref = S[at(sg, G_TREF, W, i)]
                    if model == 0:
                        two_mass_step(P, pp, S, sp, W, i, T_ref, T_load_in, T_brake, h, full)
                    elif model == 1:
                        extended_step_kernel(P, pp, S, sp, W, i, T_ref, T_load_in, T_brake, h)
                    elif model == 2:
                        _user_step(P, pp, S, sp, W, i, T_ref, T_load_in, T_brake, h)
                    else:
                        fmu_step(P, pp, S, sp, W, i, T_ref, T_load_in, T_brake, h)
            if rec_now:
                _record(REC, S, sg, sel, j_rec, g0 + t * W, W)
        wslot, s_nj, rslot_nj, fph = next_counters(wslot, s_nj, rslot_nj, fph, kk, N, Pf, L)
        ring_slot += 1
        if ring_slot == nrings:
            ring_slot = 0
        if rec_now:
            j_rec += 1
            rec_in = rec_every
        rec_in -= 1


@njit(cache=True, parallel=True, error_model="numpy")
def run_batch(W, model, ctrl, features, WS, SR, CR, D, k0, n, ints, ts, REC, sel, rec_every, rec_first, n_chunks):
    """The tiles split into ``n_chunks`` contiguous chunks, one per thread."""
    literally(W)
    literally(model)
    literally(ctrl)
    literally(features)
    NT = WS.size // (NW * W)
    L = ints[I_L]
    nrings = ints[I_NRING]
    per = (NT + n_chunks - 1) // n_chunks
    for c in prange(n_chunks):
        t0 = c * per
        t1 = min(NT, t0 + per)
        if t1 > t0:
            run_tiles(
                W, model, ctrl, features,
                WS[t0 * NW * W : t1 * NW * W],
                SR[t0 * L * W : t1 * L * W], CR[t0 * 2 * nrings * W : t1 * 2 * nrings * W],
                D, k0, n, ints, ts, REC, sel, rec_every, rec_first, t0 * W,
            )  # fmt: skip


def call_specialised(dispatcher, literals: tuple, args: tuple, typed: tuple | None = None):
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
def user_runners(model) -> tuple:
    """(run_tiles, run_batch) for a user plant: the same code as :func:`run_tiles` and
    :func:`run_batch`, its plant names bound to the model's kernels, from a module generated for
    the model and cached by numba (:func:`_generated_runners`); where the model's functions are
    not importable by name (a closure, a function made at run time), compiled once per model
    and process. (An FMU runs in :func:`run_tiles` itself: ``sim.fmu``.)"""
    from sim.userplant import kernels

    generated = _generated_runners(model)
    if generated is not None:
        return generated
    k = kernels(model)

    def rebind(f, **names):
        g = dict(f.py_func.__globals__, **names)
        return types.FunctionType(f.py_func.__code__, g, f.py_func.__name__, f.py_func.__defaults__)

    tiles = njit(error_model="numpy", _nrt=False)(
        rebind(run_tiles, _user_outputs=k.outputs, _user_step=k.step, _user_recorded=k.recorded)
    )
    batch = njit(parallel=True, error_model="numpy")(rebind(run_batch, run_tiles=tiles))
    return tiles, batch


_GENERATED_HEADER = '''"""The closed loop's runners for the user plant {name}, generated by
ocm.loop.kernel.user_runners (this file's name: a digest of it and of the model's source files;
numba caches its functions by it). Do not edit."""
from ocm.loop import kernel as _kernel

globals().update({{k: v for k, v in vars(_kernel).items() if not k.startswith("__")}})

from {deriv_module} import {deriv_name} as deriv  # noqa: E402
from {outs_module} import {outs_name} as outs  # noqa: E402
from sim.userplant import KERNEL_OPTIONS as _OPTIONS  # noqa: E402
'''

_GENERATED_KERNELS = '''

_user_step = njit(cache=True, **_OPTIONS)(step)
_user_outputs = njit(cache=True, **_OPTIONS)(outputs)
_user_recorded = njit(cache=True, **_OPTIONS)(recorded)

'''


def _importable(f):
    """(module, name, source file) of a dispatcher that its module holds by its name, else None."""
    import inspect
    import sys

    py = getattr(f, "py_func", None)
    mod = sys.modules.get(getattr(py, "__module__", None) or "")
    if py is None or mod is None or getattr(mod, py.__name__, None) is not f or py.__qualname__ != py.__name__:
        return None
    try:
        src = inspect.getsourcefile(py)
    except TypeError:
        return None
    return (py.__module__, py.__name__, src) if src and os.path.isfile(src) else None


def _generated_runners(model):
    """The runners of a module written for ``model`` into numba's cache folder: the source of
    :func:`run_tiles` and :func:`run_batch` with the model's kernels (``sim.userplant``) as
    real functions of a file, which numba caches on disk like the built-in models' runners, so
    a process after the first loads them instead of compiling the loop again. The file's name
    is a digest of its text and of the model's source files: an edit of the model's file gives
    another module (as numba's own cache, it does not see an edit of another file whose
    functions the model calls). None where the model's functions are not importable by name."""
    import hashlib
    import importlib.util
    import inspect
    import sys

    from sim.plugins import exec_spec
    from sim.userplant import kernel_source

    if numba.config.DISABLE_JIT or not getattr(numba.config, "CACHE_DIR", None):
        return None
    where = [_importable(model.derivatives), _importable(model.outputs)]
    if None in where:
        return None
    (dm, dn, dsrc), (om, on, osrc) = where
    text = (_GENERATED_HEADER.format(name=model.name, deriv_module=dm, deriv_name=dn, outs_module=om, outs_name=on)
            + kernel_source(model) + _GENERATED_KERNELS + inspect.getsource(run_tiles.py_func) + "\n\n"
            + inspect.getsource(run_batch.py_func))  # fmt: skip
    h = hashlib.sha256(text.encode())
    for src in sorted({dsrc, osrc}):
        h.update(Path(src).read_bytes())
    name = f"ocm_user_plant_{h.hexdigest()[:20]}"
    if name in sys.modules:
        mod = sys.modules[name]
        return mod.run_tiles, mod.run_batch
    folder = Path(numba.config.CACHE_DIR) / "user_plants"
    path = folder / f"{name}.py"
    if not path.is_file():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{name}.{os.getpid()}.tmp"
            tmp.write_text(text)
            os.replace(tmp, path)  # whole or not at all: another process may write the same file
        except OSError:  # a cache folder we cannot write: compiled in this process, as numba would
            return None
    mod = exec_spec(importlib.util.spec_from_file_location(name, path), name)
    return mod.run_tiles, mod.run_batch
