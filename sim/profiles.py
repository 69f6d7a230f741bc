"""Driver and excitation profiles as pure functions of the tick index, compiled.

:func:`make_drive` turns a :class:`sim.config.DriveConfig` into a :class:`Drive`: a flat
float64 *drive record* (all random numbers drawn once, from the config's seed) that the
compiled :func:`drive_at` evaluates at any tick. The runners call it once per tick for all
vehicles; :func:`drive_block` evaluates a range of ticks for plots and tests. Because every
value is a function of the absolute tick, a run gives the same inputs in chunks of any size.

The uneven pedal (a multisine of 24 components by default: 24 sines a tick, three quarters of a
single vehicle's tick) is tabulated over the drive once, in the record, with the sine of
:mod:`sim.sine` that the compiler vectorises (1.9 ms for a minute at 1 kHz against 15 ms with
the C library's; a life builds one table per epoch), giving the values the per-tick
evaluation gives (the same sums of the same sines, bit for bit; tested), and a drive record
is kept per process for its config (:func:`make_drive`): the loops of one drive (a life's
reference and its modes) share it. Beyond :data:`UNEVEN_TABLE_MAX_TICKS` the multisine is
evaluated per tick.

Times given in seconds are rounded to the nearest tick (one clock, DESIGN.md).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.signal import max_len_seq

from sim.config import (
    BumpsDisturbance,
    ConstantProfile,
    DriveConfig,
    RoughnessDisturbance,
    SinusoidDisturbance,
    StepsProfile,
    TipInProfile,
)
from sim.sine import KERNEL_LIMIT, sin_fast, sin_kernel

__all__ = ["DRIVE_ROWS", "Drive", "make_drive", "drive_at", "drive_block", "prbs_sequence", "n_ticks"]

#: rows of a drive block, the values :func:`drive_at` returns
DRIVE_ROWS = ("T_driver_Nm", "T_brake_Nm", "T_dist_Nm")

# driver kinds
K_CONST, K_TIP, K_STEPS, K_PRBS = range(4)
# header of the drive record
(H_KIND, H_A, H_B, H_PERIOD, H_ON, H_RAMP, H_START, H_CLOCK, H_DRV_OFF, H_DRV_N, H_DRV_STEP,
 H_UNEVEN_OFF, H_UNEVEN_N, H_BRAKE_OFF, H_BRAKE_N, H_BRAKE_STEP, H_SIN_OFF, H_SIN_N,
 H_BUMP_OFF, H_BUMP_N, H_ROUGH_OFF, H_ROUGH_N, H_TS, H_BRAKE_ON, H_UNEVEN_TAB_OFF, H_UNEVEN_TAB_N) = range(26)  # fmt: skip
N_HEADER = 26
#: the longest drive whose uneven pedal is tabulated (16 MiB of float64)
UNEVEN_TABLE_MAX_TICKS = 1 << 21


def n_ticks(duration_s: float, ts: float) -> int:
    """Number of ticks of a duration (nearest tick, at least one)."""
    return max(1, int(round(duration_s / ts)))


def _tick(t_s: float, ts: float) -> int:
    return int(round(t_s / ts))


def prbs_sequence(register_length: int) -> np.ndarray:
    """One period (2^n - 1 clocks) of the maximum-length sequence, as +1/-1."""
    seq, _ = max_len_seq(register_length)
    return np.where(seq.astype(bool), 1.0, -1.0)


def _multisine(std: float, band: tuple[float, float], m: int, rng: np.random.Generator) -> np.ndarray:
    """m components (amplitude, omega, phase) with random frequencies in the band; total std."""
    lo, hi = band
    f = np.sort(rng.uniform(lo, hi, m))
    return np.column_stack([np.full(m, std * math.sqrt(2.0 / m)), 2.0 * math.pi * f, rng.uniform(0, 2 * math.pi, m)])


def _steps_breakpoints(p: StepsProfile) -> np.ndarray:
    """Breakpoints (t, v) of held levels reached by ramps (a ramp is cut by the next point).

    With ``ramp_s = 0`` each point contributes (t, previous level) and (t, new level): the
    evaluator then takes the last breakpoint at or before t.
    """
    ts_, vs = [p.points[0][0]], [p.points[0][1]]
    for j in range(1, len(p.points)):
        t0, v = p.points[j]
        start = float(np.interp(t0, ts_, vs))
        ts_.append(t0)
        vs.append(start)
        t_next = p.points[j + 1][0] if j + 1 < len(p.points) else math.inf
        if p.ramp_s == 0.0:
            ts_.append(t0)
            vs.append(v)
        elif t0 + p.ramp_s <= t_next:
            ts_.append(t0 + p.ramp_s)
            vs.append(v)
        else:
            ts_.append(t_next)
            vs.append(start + (v - start) * (t_next - t0) / p.ramp_s)
    return np.column_stack([ts_, vs])


@dataclass(frozen=True)
class Drive:
    """A drive converted for evaluation: the config, the tick length and the drive record."""

    cfg: DriveConfig
    ts: float
    record: np.ndarray

    @property
    def n_ticks(self) -> int:
        return n_ticks(self.cfg.duration_s, self.ts)


_DRIVES: "OrderedDict[tuple[str, float], Drive]" = OrderedDict()


def make_drive(cfg: DriveConfig, ts: float) -> Drive:
    """The drive record of ``cfg`` at tick length ``ts`` (random components drawn from
    SeedSequence(cfg.seed) streams), kept per process for the last few configs (a record is
    read-only)."""
    key = (cfg.model_dump_json(), float(ts))
    d = _DRIVES.get(key)
    if d is None:
        d = _make_drive(cfg, ts)
        _DRIVES[key] = d
        if len(_DRIVES) > 8:  # (at most 8 x 16 MiB of tables)
            _DRIVES.popitem(last=False)
    else:
        _DRIVES.move_to_end(key)
    return d


def _make_drive(cfg: DriveConfig, ts: float) -> Drive:
    uneven_ss, *dist_ss = np.random.SeedSequence(cfg.seed).spawn(1 + len(cfg.disturbances))
    hdr = np.zeros(N_HEADER)
    hdr[H_TS] = ts
    parts: list[np.ndarray] = [hdr]
    off = N_HEADER

    def append(arr: np.ndarray) -> tuple[int, int]:
        nonlocal off
        flat = np.ascontiguousarray(arr, dtype=np.float64).ravel()
        parts.append(flat)
        start = off
        off += flat.size
        return start, arr.shape[0] if arr.ndim else 0

    drv = cfg.driver
    if isinstance(drv, ConstantProfile):
        hdr[[H_KIND, H_A]] = K_CONST, drv.torque_Nm
    elif isinstance(drv, TipInProfile):
        period = max(2, _tick(drv.period_s, ts))
        on = min(max(1, _tick(drv.duty * drv.period_s, ts)), period - 1)
        hdr[[H_KIND, H_A, H_B, H_PERIOD, H_ON, H_RAMP, H_START]] = (
            K_TIP, drv.high_Nm, drv.low_Nm, period, on, _tick(drv.ramp_s, ts), _tick(drv.start_s, ts)
        )  # fmt: skip
    elif isinstance(drv, StepsProfile):
        hdr[H_KIND] = K_STEPS
        hdr[H_DRV_OFF], hdr[H_DRV_N] = append(_steps_breakpoints(drv))
        hdr[H_DRV_STEP] = drv.ramp_s == 0.0
    else:
        hdr[[H_KIND, H_A, H_B, H_CLOCK, H_START]] = (
            K_PRBS, drv.offset_Nm, drv.level_Nm, drv.clock_period_samples, _tick(drv.start_s, ts)
        )  # fmt: skip
        hdr[H_DRV_OFF], hdr[H_DRV_N] = append(prbs_sequence(drv.register_length))
    if cfg.uneven.std_Nm > 0.0:
        u = cfg.uneven
        hdr[H_UNEVEN_OFF], hdr[H_UNEVEN_N] = append(
            _multisine(u.std_Nm, u.band_hz, u.components, np.random.default_rng(uneven_ss))
        )
    hdr[H_BRAKE_OFF], hdr[H_BRAKE_N] = append(_steps_breakpoints(cfg.brake))
    hdr[H_BRAKE_STEP] = cfg.brake.ramp_s == 0.0
    hdr[H_BRAKE_ON] = any(v != 0.0 for _, v in cfg.brake.points)
    sines = [
        (d.amplitude_Nm, 2.0 * math.pi * d.frequency_hz, d.phase_rad)
        for d in cfg.disturbances
        if isinstance(d, SinusoidDisturbance) and d.amplitude_Nm != 0.0
    ]
    bumps = [
        (_tick(tb, ts) * ts, d.amplitude_Nm, d.duration_s)
        for d in cfg.disturbances
        if isinstance(d, BumpsDisturbance)
        for tb in d.times_s
    ]
    rough = [
        _multisine(d.std_Nm, d.band_hz, d.components, np.random.default_rng(ss))
        for d, ss in zip(cfg.disturbances, dist_ss)
        if isinstance(d, RoughnessDisturbance) and d.std_Nm > 0.0
    ]
    for arr, ho, hn in (
        (np.array(sines).reshape(-1, 3), H_SIN_OFF, H_SIN_N),
        (np.array(sorted(bumps)).reshape(-1, 3), H_BUMP_OFF, H_BUMP_N),
        (np.concatenate(rough) if rough else np.zeros((0, 3)), H_ROUGH_OFF, H_ROUGH_N),
    ):
        hdr[ho], hdr[hn] = append(arr)
    if hdr[H_UNEVEN_N] > 0:  # the uneven pedal over the drive, evaluated as the runner would
        n = min(n_ticks(cfg.duration_s, ts), UNEVEN_TABLE_MAX_TICKS)
        table = np.empty(n)
        _uneven_table(np.concatenate(parts), table)
        hdr[H_UNEVEN_TAB_OFF], hdr[H_UNEVEN_TAB_N] = append(table)
    record = np.concatenate(parts)
    record.flags.writeable = False
    return Drive(cfg, ts, record)


# the drive's helpers and the RK4 derivative are inlined into their callers: a call between
# compiled functions passes each array as its seven fields and spills the caller's registers,
# which cost the loop's tick more than a sine (SPEC workload 97 -> 83 ns a tick; the same bits:
# no floating-point operation changes). Inlined by LLVM (``forceinline``: the function is
# compiled once and marked alwaysinline), not in numba's IR (``inline="always"``), which types
# the callee's body again at each call site of each loop variant: a loop's first compile
# 24.5 -> 14.2 s (tests/ocm/determinism_probe.py's loop), the same bits and speed
@njit(cache=True, error_model="numpy", no_cpython_wrapper=True, forceinline=True)
def _steps_eval(D, off, n, stepwise, t):
    """Piecewise-linear (or, stepwise, last-at-or-before) value of breakpoints (t_i, v_i) at t."""
    if t <= D[off]:
        return D[off + 1]
    if t >= D[off + 2 * (n - 1)]:
        return D[off + 2 * (n - 1) + 1]
    lo = 0
    hi = n - 1  # invariant: t_lo <= t < t_hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if D[off + 2 * mid] <= t:
            lo = mid
        else:
            hi = mid
    t0 = D[off + 2 * lo]
    v0 = D[off + 2 * lo + 1]
    if stepwise:
        return v0
    t1 = D[off + 2 * hi]
    v1 = D[off + 2 * hi + 1]
    return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True, forceinline=True)
def _multisine_eval(D, off, n, t):
    s = 0.0
    for j in range(n):
        s += D[off + 3 * j] * math.sin(D[off + 3 * j + 1] * t + D[off + 3 * j + 2])
    return s


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _uneven_at(D, t):
    """The uneven pedal at time t: its multisine with :func:`sim.sine.sin_fast` (the sine the
    table is made with), the components summed in their order from 0.0."""
    off, n = np.int64(D[H_UNEVEN_OFF]), np.int64(D[H_UNEVEN_N])
    s = 0.0
    for j in range(n):
        s += D[off + 3 * j] * sin_fast(D[off + 3 * j + 1] * t + D[off + 3 * j + 2])
    return s


@njit(cache=True, error_model="numpy", _nrt=False)
def _uneven_table(D, out):
    """The uneven pedal at ticks 0 .. out.size-1 of the record D (its table not yet in it):
    the values :func:`_uneven_at` gives, bit for bit (the same sums in the same order), a
    component at a time over the ticks, which LLVM vectorises while every argument is within
    the sine kernel's range (8x faster than a call of the C library's sine per value)."""
    ts = D[H_TS]
    off, n = np.int64(D[H_UNEVEN_OFF]), np.int64(D[H_UNEVEN_N])
    m = out.size
    # the ticks below k_fast have every component's argument |omega t + phase| < KERNEL_LIMIT
    # (half the limit: a wide margin for the argument's rounding)
    k_fast = m
    for j in range(n):
        w, room = abs(D[off + 3 * j + 1]) * ts, 0.5 * KERNEL_LIMIT - abs(D[off + 3 * j + 2])
        if room <= 0.0:
            k_fast = 0
        elif w > 0.0:
            k_fast = min(k_fast, np.int64(min(room / w, float(m))))
    for k in range(m):
        out[k] = 0.0
    for j in range(n):
        a, w, p = D[off + 3 * j], D[off + 3 * j + 1], D[off + 3 * j + 2]
        for k in range(k_fast):
            out[k] += a * sin_kernel(w * (k * ts) + p)
        for k in range(k_fast, m):
            out[k] += a * sin_fast(w * (k * ts) + p)


def _drive_at_py(D, k):
    """(T_driver, T_brake, T_dist) at tick k of the drive record D."""
    ts = D[H_TS]
    t = k * ts
    kind = D[H_KIND]
    if kind == K_TIP:
        start = np.int64(D[H_START])
        if k < start:
            Td = D[H_B]
        else:
            # phase in the period with a float division (exact for k < 2**52; no integer idiv)
            period = D[H_PERIOD]
            x = np.float64(k - start)
            phase = x - period * math.floor(x / period)
            if phase >= period:
                phase -= period
            on = D[H_ON]
            ramp = D[H_RAMP]
            if ramp == 0.0:
                Td = D[H_A] if phase < on else D[H_B]
            else:
                lvl = min(phase / ramp, 1.0) if phase < on else 1.0 - min((phase - on) / ramp, 1.0)
                Td = D[H_B] + (D[H_A] - D[H_B]) * lvl
    elif kind == K_STEPS:
        Td = _steps_eval(D, np.int64(D[H_DRV_OFF]), np.int64(D[H_DRV_N]), D[H_DRV_STEP] != 0.0, t)
    elif kind == K_PRBS:
        start = np.int64(D[H_START])
        if k < start:
            Td = D[H_A]
        else:
            b = ((k - start) // np.int64(D[H_CLOCK])) % np.int64(D[H_DRV_N])
            Td = D[H_A] + D[H_B] * D[np.int64(D[H_DRV_OFF]) + b]
    else:
        Td = D[H_A]
    nu = np.int64(D[H_UNEVEN_N])
    if nu > 0:
        if 0 <= k < np.int64(D[H_UNEVEN_TAB_N]):
            Td += D[np.int64(D[H_UNEVEN_TAB_OFF]) + k]
        else:
            Td += _uneven_at(D, t)
    Tb = 0.0
    if D[H_BRAKE_ON] != 0.0:
        Tb = _steps_eval(D, np.int64(D[H_BRAKE_OFF]), np.int64(D[H_BRAKE_N]), D[H_BRAKE_STEP] != 0.0, t)
    Tdist = 0.0
    ns = np.int64(D[H_SIN_N])
    if ns > 0:
        Tdist += _multisine_eval(D, np.int64(D[H_SIN_OFF]), ns, t)
    nb = np.int64(D[H_BUMP_N])
    ob = np.int64(D[H_BUMP_OFF])
    for j in range(nb):
        tau = t - D[ob + 3 * j]
        dur = D[ob + 3 * j + 2]
        if 0.0 <= tau < dur:
            Tdist += D[ob + 3 * j + 1] * math.sin(math.pi * tau / dur)
    nr = np.int64(D[H_ROUGH_N])
    if nr > 0:
        Tdist += _multisine_eval(D, np.int64(D[H_ROUGH_OFF]), nr, t)
    return Td, Tb, Tdist


#: for Python callers (tests, debugging; not cached, so it never shares a cache entry with the
#: variant below); compiled code calls the variant below
drive_at = njit(error_model="numpy")(_drive_at_py)
#: compiled-only variant (no CPython wrapper: cheaper to compile; never call it from Python),
#: inlined by LLVM into the loop (ocm.loop.kernel.run_tiles)
drive_at_kernel = njit(cache=True, error_model="numpy", no_cpython_wrapper=True, forceinline=True)(_drive_at_py)


@njit(cache=True, error_model="numpy", _nrt=False)
def _drive_block(D, k0, out):
    for j in range(out.shape[1]):
        Td, Tb, Tdist = drive_at_kernel(D, k0 + j)
        out[0, j] = Td
        out[1, j] = Tb
        out[2, j] = Tdist


def drive_block(drive: Drive, k0: int, n: int) -> np.ndarray:
    """Inputs for ticks k0 .. k0+n-1: array of shape (3, n), rows DRIVE_ROWS."""
    out = np.empty((3, n))
    _drive_block(drive.record, np.int64(k0), out)
    return out


def drive_has_brake(drive: Drive) -> bool:
    """True if the brake torque is anywhere non-zero."""
    return bool(drive.record[H_BRAKE_ON])
