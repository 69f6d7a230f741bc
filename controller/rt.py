"""The real-time layer: observer, damping controller, output envelope, two parameter slots with
a bumpless cross-fade. Compiled lane kernels (layout of :mod:`sim.layout`, without importing it)
and a per-tick Python API.

Order at tick k inside :func:`slot_step` (one parameter set):

1. Inputs: w1(k), the CAN value w2_meas(k) (= w2 sampled at k - N) with its validity and
   whether its frame arrived at this tick (``w2_new``), the T_mot estimate T_mot(k),
   T_driver(k), and the age of the wheel-speed frame in ticks (``w2_age``: k minus the tick
   it was sampled at, where the bus tells it; NaN: not known; an age at or below the set's
   delay N counts as N). A non-finite w1 or T_mot
   is a *bad input*: the observer is held, the damping fades out. A non-finite or invalid w2
   switches the w2 correction off.
2. ``e1 = w1 - w1_hat(k)``; the ring gives ``w2_hat(k-N)`` and stores ``w2_hat(k)``;
   ``e2 = w2_meas - w2_hat(k-N)``. At the tick a frame arrives late with a known age a (CAN
   latency jitter: a in N .. N + J), e2 compares it with the estimate of the tick it was
   sampled at, ``w2_hat(k-a)`` (the ring keeps N + J past estimates; an older frame is read at
   its end, a younger one as N old, the delay the set assumes): a late frame is not compared
   with an estimate of a later tick. Without jitter every frame arrives N ticks old and this
   is the same comparison. A set designed for frames (observer
   ``w2_frame_period_samples > 1``, record field ``w2_at_arrival``) takes e2 only at the
   ticks a frame arrives (``w2_new != 0``) and 0 in between: the value held between frames is
   not news, and correcting with it every tick would compare it with estimates of later
   ticks. A set for frames every tick corrects on every tick (the seed's observer). With a
   deadband b (observer ``w2_deadband_rad_s``, half the wheel speed's quantum) and a depth
   beta: ``e2 -= beta * clip(e2, -b, b)``: an error the quantisation can make is taken at
   (1 - beta) of its size (the sawtooth of a quantised speed ramp, which frames alias onto the
   mode, then barely reaches the shaft), a larger one in full beyond b.
3. ``T_gear_hat(k) = C*b(dphi_hat(k))``; ``d = T_gear_hat(k) - T_gear_hat(k-1)`` (the zero at
   z = 1); DF2T of ``num/den`` on d: ``y = n0*d + z1; z1 = n1*d - a1*y + z2;
   z2 = n2*d - a2*y + z3; z3 = -a3*y``.
4. Observer update to k+1 (seed eq. 2 with the errata of DESIGN.md), with an optional load
   estimate: ``w2_hat`` is driven by ``T_gear_hat - T_load_hat`` and ``T_load_hat`` integrates
   the errors with the gains ``L_load`` (zero gains: the seed's observer exactly, T_load_hat
   stays 0). If any internal value is then non-finite, observer and controller restart from
   the measurement (counted).
5. Envelope: fade gain g moves by ``fade_step`` towards 1 (enabled) or 0 (bad input, or w2
   invalid when required); speed gain from |w1|; ``T = g*s*y``, saturated to +-T_max, then
   rate limited to +-dT_max per tick from the last output. Every intervention is counted.

:func:`rt_step` runs the active slot and, during a cross-fade, the other slot too, and blends
``(1 - lam)*T_active + lam*T_other``; when lam reaches 1 the other slot becomes the active one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from controller.kernels import lane_at
from controller.params import RT_FIELDS, ParameterSet, rt_record

__all__ = [
    "RT_FIELDS",
    "RT_SLOT_STATE",
    "RT_XFADE_STATE",
    "RT_INPUTS",
    "RT_OUTPUTS",
    "COUNTERS",
    "RealTime",
    "RealTimeState",
    "make_realtime",
    "initial_rt_state",
    "step",
    "run",
    "swap",
    "place_set",
    "active_id",
    "counters",
    "slot_step",
    "rt_step",
    "gc_step",
    "ring_length",
]

RT_SLOT_STATE = (
    "w1h", "w2h", "dphih", "tlh", "u_prev", "z1", "z2", "z3", "T_out", "g",
    "n_saturated", "n_rate_limited", "n_faded", "n_bad_input", "n_bad_state",
)  # fmt: skip
RT_XFADE_STATE = ("active", "lam", "lam_step", "n_swaps", "T_last")
COUNTERS = ("n_saturated", "n_rate_limited", "n_faded", "n_bad_input", "n_bad_state")
RT_INPUTS = ("w1_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_Nm", "T_driver_Nm", "w2_age")
RT_OUTPUTS = ("T_ref_Nm", "T_ctrl_Nm", "T_gear_hat_Nm")

(TS_J1, TS_J2, HALF_TS, C_, PHIB, L11, L12, L21, L22, L31, L32, L41, L42, N0, N1, N2, A1, A2, A3,
 TMAX, DTMAX, FADE, WLO, WBAND, REQW2, W2ARR, W2DB, W2DBD) = range(len(RT_FIELDS))  # fmt: skip
(W1H, W2H, DPHIH, TLH, UPREV, Z1, Z2, Z3, TOUT, G, NSAT, NRATE, NFADE, NBADIN, NBADST) = range(len(RT_SLOT_STATE))
ACTIVE, LAM, LAM_STEP, NSWAPS, TLAST = range(len(RT_XFADE_STATE))
NRT = len(RT_FIELDS)
NRS = len(RT_SLOT_STATE)
NRX = len(RT_XFADE_STATE)


@njit(forceinline=True)
def _finite(x):
    return x - x == 0.0  # False for NaN and +-inf


@njit(cache=True)
def gc_step(n0, n1, n2, a1, a2, a3, u_prev, z1, z2, z3, u):
    """G_c(z) = (1 - z^-1) num/den on input u: difference first, then DF2T.

    Returns (y, z1, z2, z3). A constant input makes the difference exactly 0, so the output
    decays to exactly 0 whatever the coefficients: G_c(1) = 0 by structure.
    """
    d = u - u_prev
    y = n0 * d + z1
    return y, n1 * d - a1 * y + z2, n2 * d - a2 * y + z3, -a3 * y


def ring_length(n_delay: int, w2_jitter_samples: int = 0) -> int:
    """The length of an observer's delay ring: the CAN delay's past estimates and, for frames
    arriving up to ``w2_jitter_samples`` ticks late, that many more (1 without a delay)."""
    return n_delay + w2_jitter_samples if n_delay > 0 else 1


@njit(forceinline=True)
def ring_read_slot(oslot, n_delay, n_ring, w2new, w2age):
    """The ring slot of w2_hat at the age of this tick's comparison: ``n_delay`` ticks back, or,
    at the tick a frame arrives late (its age ``w2age`` above the delay, when known), the
    frame's age, at most ``n_ring``. A frame is never taken as younger than the delay the set
    assumes. ``oslot`` is this tick's slot (k mod n_ring), which holds w2_hat(k - n_ring)."""
    a = n_delay
    if w2new != 0.0 and w2age > n_delay:  # (False for NaN)
        a = n_ring if w2age >= n_ring else np.int64(w2age)
    j = oslot + n_ring - a
    return j - n_ring if j >= n_ring else j


@njit(forceinline=True)
def slot_step(P, pb, S, sb, R, rb, W, i, oslot, n_delay, n_ring, w1, w2m, w2v, w2new, w2age, Tmot):
    """One tick of one parameter slot for lane i: returns (T_ctrl of this slot, T_gear_hat)."""
    bad_in = not (_finite(w1) and _finite(Tmot))
    w2ok = w2v != 0.0 and _finite(w2m) and not bad_in
    w2fresh = w2ok and (w2new != 0.0 or P[lane_at(pb, W2ARR, W, i)] == 0.0)
    w1h = S[lane_at(sb, W1H, W, i)]
    w2h = S[lane_at(sb, W2H, W, i)]
    dph = S[lane_at(sb, DPHIH, W, i)]
    tlh = S[lane_at(sb, TLH, W, i)]
    if n_delay > 0:
        w2h_del = R[lane_at(rb, ring_read_slot(oslot, n_delay, n_ring, w2new, w2age), W, i)]
        R[lane_at(rb, oslot, W, i)] = w2h
    else:
        w2h_del = w2h
    e1 = 0.0 if bad_in else w1 - w1h
    e2 = w2m - w2h_del if w2fresh else 0.0
    # the deadband of the quantised wheel speed: of an error within it, (1 - depth) only (depth 0
    # or a deadband of 0: e2 less an exact 0, the same bits as without)
    db = P[lane_at(pb, W2DB, W, i)]
    e2 = e2 - P[lane_at(pb, W2DBD, W, i)] * min(max(e2, -db), db)
    phiB = P[lane_at(pb, PHIB, W, i)]
    u = P[lane_at(pb, C_, W, i)] * (dph - min(max(dph, -phiB), phiB))
    y, z1, z2, z3 = gc_step(
        P[lane_at(pb, N0, W, i)], P[lane_at(pb, N1, W, i)], P[lane_at(pb, N2, W, i)],
        P[lane_at(pb, A1, W, i)], P[lane_at(pb, A2, W, i)], P[lane_at(pb, A3, W, i)],
        S[lane_at(sb, UPREV, W, i)], S[lane_at(sb, Z1, W, i)], S[lane_at(sb, Z2, W, i)], S[lane_at(sb, Z3, W, i)], u,
    )  # fmt: skip
    if bad_in:
        w1n, w2n, dphn, tln = w1h, w2h, dph, tlh  # no prediction without T_mot: hold
    else:
        w1n = w1h + P[lane_at(pb, TS_J1, W, i)] * (Tmot - u) + P[lane_at(pb, L11, W, i)] * e1 + P[lane_at(pb, L12, W, i)] * e2
        w2n = w2h + P[lane_at(pb, TS_J2, W, i)] * (u - tlh) + P[lane_at(pb, L21, W, i)] * e1 + P[lane_at(pb, L22, W, i)] * e2
        dphn = (
            dph
            + P[lane_at(pb, HALF_TS, W, i)] * (w1n - w2n + w1h - w2h)
            + P[lane_at(pb, L31, W, i)] * e1
            + P[lane_at(pb, L32, W, i)] * e2
        )
        tln = tlh + P[lane_at(pb, L41, W, i)] * e1 + P[lane_at(pb, L42, W, i)] * e2
    if not (_finite(w1n) and _finite(w2n) and _finite(dphn) and _finite(tln) and _finite(y) and _finite(z1)
            and _finite(z2) and _finite(z3)):  # fmt: skip
        # restart from the measurement, never carry a non-finite value
        w1n = w1 if _finite(w1) else 0.0
        w2n = w2m if w2ok else w1n
        dphn = 0.0
        tln = 0.0
        u = 0.0
        y = z1 = z2 = z3 = 0.0
        S[lane_at(sb, NBADST, W, i)] += 1.0
    S[lane_at(sb, W1H, W, i)] = w1n
    S[lane_at(sb, W2H, W, i)] = w2n
    S[lane_at(sb, DPHIH, W, i)] = dphn
    S[lane_at(sb, TLH, W, i)] = tln
    S[lane_at(sb, UPREV, W, i)] = u
    S[lane_at(sb, Z1, W, i)] = z1
    S[lane_at(sb, Z2, W, i)] = z2
    S[lane_at(sb, Z3, W, i)] = z3
    # --- envelope
    enabled = not bad_in and (w2ok or P[lane_at(pb, REQW2, W, i)] == 0.0)
    fade = P[lane_at(pb, FADE, W, i)]
    g = S[lane_at(sb, G, W, i)]
    g = min(g + fade, 1.0) if enabled else max(g - fade, 0.0)
    S[lane_at(sb, G, W, i)] = g
    band = P[lane_at(pb, WBAND, W, i)]
    sp = 1.0
    if band != 0.0:
        sp = min(max((abs(w1) - P[lane_at(pb, WLO, W, i)]) * band, 0.0), 1.0) if _finite(w1) else 0.0
    T = g * sp * y
    if g * sp < 1.0:
        S[lane_at(sb, NFADE, W, i)] += 1.0
    if bad_in:
        S[lane_at(sb, NBADIN, W, i)] += 1.0
    tmax = P[lane_at(pb, TMAX, W, i)]
    if T > tmax or T < -tmax:
        T = tmax if T > 0.0 else -tmax
        S[lane_at(sb, NSAT, W, i)] += 1.0
    last = S[lane_at(sb, TOUT, W, i)]
    dmax = P[lane_at(pb, DTMAX, W, i)]
    if T - last > dmax:
        T = last + dmax
        S[lane_at(sb, NRATE, W, i)] += 1.0
    elif last - T > dmax:
        T = last - dmax
        S[lane_at(sb, NRATE, W, i)] += 1.0
    S[lane_at(sb, TOUT, W, i)] = T
    return T, u


def _rt_step_py(P, p0, p1, S, s0, s1, sx, R, r0, r1, W, i, oslot, n_delay, n_ring, w1, w2m, w2v, w2new, w2age, Tmot,
                Tdrv):  # fmt: skip
    """One tick of the real-time layer for lane i; returns (T_ref, T_ctrl, T_gear_hat).

    Slot bases: parameters p0/p1, states s0/s1, rings r0/r1; ``sx`` the cross-fade state.
    Typed and compiled once (``rt_step_kernel``) and inlined by LLVM into the loop's runners of
    this controller kind only (``forceinline``, set here and not left to what a caller passes
    down, so that whichever caller compiles it first, every runner gets the same code): the
    runners of the other kinds never compile it.
    """
    other_active = S[lane_at(sx, ACTIVE, W, i)] != 0.0
    pa, sa, ra = (p1, s1, r1) if other_active else (p0, s0, r0)
    po, so, ro = (p0, s0, r0) if other_active else (p1, s1, r1)
    Ta, u = slot_step(P, pa, S, sa, R, ra, W, i, oslot, n_delay, n_ring, w1, w2m, w2v, w2new, w2age, Tmot)
    T = Ta
    lam_step = S[lane_at(sx, LAM_STEP, W, i)]
    if lam_step > 0.0:
        To, uo = slot_step(P, po, S, so, R, ro, W, i, oslot, n_delay, n_ring, w1, w2m, w2v, w2new, w2age, Tmot)
        lam = min(S[lane_at(sx, LAM, W, i)] + lam_step, 1.0)
        T = (1.0 - lam) * Ta + lam * To
        u = (1.0 - lam) * u + lam * uo
        # the blend of two rate-limited outputs can still move faster (lam moves too): limit
        # it once more against the output actually given last tick, with the tighter limit
        last = S[lane_at(sx, TLAST, W, i)]
        dmax = min(P[lane_at(pa, DTMAX, W, i)], P[lane_at(po, DTMAX, W, i)])
        if T - last > dmax or last - T > dmax:
            T = last + dmax if T > last else last - dmax
            S[lane_at(sa, NRATE, W, i)] += 1.0
        if lam >= 1.0:
            S[lane_at(sx, ACTIVE, W, i)] = 0.0 if other_active else 1.0
            S[lane_at(sx, LAM, W, i)] = 0.0
            S[lane_at(sx, LAM_STEP, W, i)] = 0.0
            S[lane_at(sx, NSWAPS, W, i)] += 1.0
            S[lane_at(so, TOUT, W, i)] = T  # the new active set continues from what was given
        else:
            S[lane_at(sx, LAM, W, i)] = lam
    S[lane_at(sx, TLAST, W, i)] = T
    return Tdrv + T, T, u


#: for Python callers (tests, debugging; not cached, so it never shares a cache entry with the
#: variant below); compiled code calls the variant below
rt_step = njit(error_model="numpy")(_rt_step_py)
#: compiled-only variant (no CPython wrapper: cheaper to compile; never call it from Python)
rt_step_kernel = njit(cache=True, error_model="numpy", _nrt=False, no_cpython_wrapper=True, forceinline=True)(_rt_step_py)


# ---------------------------------------------------------------------------------------------
# per-tick API (one vehicle, W = 1)
# ---------------------------------------------------------------------------------------------

_U_SHAPE = (len(RT_INPUTS),)

# layouts of the per-tick records: params [slot 0 | slot 1], state [slot 0 | slot 1 | xfade]
_P1 = NRT
_S1 = NRS
_SX = 2 * NRS


@njit(cache=True, error_model="numpy")
def _tick(P, S, R, k, n_delay, n, u, y):
    a, b, c = rt_step_kernel(P, 0, _P1, S, 0, _S1, _SX, R, 0, n, 1, 0, k % n, n_delay, n, u[0], u[1], u[2], u[3], u[6],
                             u[4], u[5])  # fmt: skip
    y[0] = a
    y[1] = b
    y[2] = c


@dataclass(frozen=True)
class RealTime:
    """Parameters of the real-time layer for one vehicle: the records of two slots (read only),
    the CAN delay the observers assume, the ids of the sets in the slots, and the length of the
    observers' delay rings (``max(n_delay, 1)``; ``n_delay + J`` for frames arriving up to J
    ticks late, whose age the input ``w2_age`` gives)."""

    P: np.ndarray
    n_delay: int
    ids: tuple[str, str]
    n_ring: int = 0

    def __post_init__(self):
        self.P.flags.writeable = False
        if self.n_ring == 0:
            object.__setattr__(self, "n_ring", ring_length(self.n_delay))
        if self.n_ring < ring_length(self.n_delay):
            raise ValueError(f"the delay ring ({self.n_ring}) must hold at least the CAN delay ({self.n_delay} ticks)")


@dataclass
class RealTimeState:
    """State of the real-time layer: the tick, the slot and cross-fade states, the rings."""

    k: int
    S: np.ndarray
    R: np.ndarray

    def copy(self) -> "RealTimeState":
        return RealTimeState(self.k, self.S.copy(), self.R.copy())


def make_realtime(active: ParameterSet, other: ParameterSet | None = None, *, w2_jitter_samples: int = 0) -> RealTime:
    """Real-time parameters with ``active`` in slot 0 (and a second set in slot 1).
    ``w2_jitter_samples``: how many ticks later than the CAN delay a frame may arrive (the
    delay ring then keeps that many more past estimates, for the input ``w2_age``)."""
    if isinstance(w2_jitter_samples, bool) or not isinstance(w2_jitter_samples, (int, np.integer)) or w2_jitter_samples < 0:
        raise ValueError(f"w2_jitter_samples must be an integer >= 0, got {w2_jitter_samples!r}")
    other = other or active
    if other.observer.delay_samples != active.observer.delay_samples:
        raise ValueError(
            f"both slots must assume the same CAN delay, got {active.observer.delay_samples} and "
            f"{other.observer.delay_samples}"
        )
    if other.sample_time_s != active.sample_time_s:
        raise ValueError("both slots must have the same sample time")
    P = np.concatenate([rt_record(active), rt_record(other)])
    N = active.observer.delay_samples
    return RealTime(P, N, (active.id, other.id), ring_length(N, int(w2_jitter_samples)))


def initial_rt_state(rt: RealTime) -> RealTimeState:
    """Observer, controller and envelope at 0 (damping faded out), slot 0 active."""
    return RealTimeState(0, np.zeros(2 * NRS + NRX), np.zeros(2 * rt.n_ring))


def step(rt: RealTime, state: RealTimeState, u: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """One tick: ``u`` = RT_INPUTS (float64, 7), returns RT_OUTPUTS (float64, 3).

    The state is advanced in place (state in, state out); ``u`` is never modified; pass ``y``
    to reuse an output array. No allocation when ``y`` is given.
    """
    if u.shape != _U_SHAPE:
        raise ValueError(f"u must hold the {len(RT_INPUTS)} inputs {RT_INPUTS}, got shape {u.shape}")
    if y is None:
        y = np.empty(3)
    _tick(rt.P, state.S, state.R, state.k, rt.n_delay, rt.n_ring, u, y)
    state.k += 1
    return y


@njit(cache=True, error_model="numpy")
def _run_kernel(P, S, R, k0, n_delay, n, U, Y, E):
    for j in range(U.shape[0]):
        active = S[_SX + ACTIVE] != 0.0
        E[j] = U[j, 0] - S[(_S1 if active else 0) + W1H]
        a, b, c = rt_step_kernel(P, 0, _P1, S, 0, _S1, _SX, R, 0, n, 1, 0, (k0 + j) % n, n_delay, n, U[j, 0], U[j, 1],
                                 U[j, 2], U[j, 3], U[j, 6], U[j, 4], U[j, 5])  # fmt: skip
        Y[j, 0] = a
        Y[j, 1] = b
        Y[j, 2] = c


def run(rt: RealTime, state: RealTimeState, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`step` over the rows of ``U`` (RT_INPUTS per tick) in one compiled call:
    (RT_OUTPUTS per tick, the w1 innovation w1 - w1_hat before each update); the same bits as
    calling :func:`step` tick by tick. The state is advanced in place."""
    U = np.ascontiguousarray(U, dtype=np.float64)
    if U.ndim != 2 or U.shape[1] != len(RT_INPUTS):
        raise ValueError(f"U must have the {len(RT_INPUTS)} columns {RT_INPUTS}, got shape {U.shape}")
    Y = np.empty((U.shape[0], 3))
    E = np.empty(U.shape[0])
    _run_kernel(rt.P, state.S, state.R, state.k, rt.n_delay, rt.n_ring, U, Y, E)
    state.k += U.shape[0]
    return Y, E


def place_set(P_row, S_row, R_slots, p_off, s_off, x_off, new: ParameterSet, crossfade_s: float, n_delay: int) -> None:
    """Put ``new`` into one lane's copy of the slot records and state, in place.

    ``P_row``/``S_row`` are the lane's parameter and state fields, ``p_off``/``s_off`` the
    offsets of slots 0 and 1 in them, ``x_off`` the cross-fade state, ``R_slots`` the lane's two
    observer rings (shape (2, n)). With ``crossfade_s <= 0`` the active slot's record is
    replaced (an atomic swap; observer and controller carry on); else ``new`` goes into the
    inactive slot, starts from the active slot's state and fades in over ``crossfade_s``.
    """
    if new.observer.delay_samples != n_delay:
        raise ValueError(f"the new set {new.id!r} assumes a CAN delay of {new.observer.delay_samples}, the layer runs {n_delay}")
    a = int(S_row[x_off + ACTIVE])
    if crossfade_s <= 0.0:
        P_row[p_off[a] : p_off[a] + NRT] = rt_record(new)
        return
    if S_row[x_off + LAM_STEP] > 0.0:
        raise ValueError("a cross-fade is already running; wait until it has finished")
    o = 1 - a
    P_row[p_off[o] : p_off[o] + NRT] = rt_record(new)
    # the dynamic state only (observer, controller, output, fade); the slot keeps its own
    # counters, which counters() sums over both slots
    S_row[s_off[o] : s_off[o] + NSAT] = S_row[s_off[a] : s_off[a] + NSAT]
    R_slots[o] = R_slots[a]
    S_row[x_off + LAM] = 0.0
    S_row[x_off + LAM_STEP] = min(1.0, new.sample_time_s / crossfade_s)


def swap(
    rt: RealTime, state: RealTimeState, new: ParameterSet, crossfade_s: float = 0.0
) -> tuple[RealTime, RealTimeState]:
    """Switch to ``new`` at this tick boundary, atomically (``crossfade_s = 0``) or bumplessly
    (the new set runs beside the active one and its output fades in over ``crossfade_s``).
    Returns new parameters and state; the given ones are not modified."""
    if new.sample_time_s != rt.P[HALF_TS] * 2.0:
        raise ValueError(f"the new set is for a sample time of {new.sample_time_s} s")
    P = rt.P.copy()
    st = state.copy()
    place_set(P, st.S, st.R.reshape(2, rt.n_ring), (0, _P1), (0, _S1), _SX, new, crossfade_s, rt.n_delay)
    a = int(state.S[_SX + ACTIVE])
    slot = a if crossfade_s <= 0.0 else 1 - a
    ids = (new.id, rt.ids[1]) if slot == 0 else (rt.ids[0], new.id)
    return RealTime(P, rt.n_delay, ids, rt.n_ring), st


def counters(state: RealTimeState) -> dict[str, float]:
    """Intervention counts of the envelope, summed over both slots, and the number of swaps."""
    S = state.S
    out = {name: float(S[RT_SLOT_STATE.index(name)] + S[NRS + RT_SLOT_STATE.index(name)]) for name in COUNTERS}
    out["n_swaps"] = float(S[_SX + NSWAPS])
    return out


def active_id(rt: RealTime, state: RealTimeState) -> str:
    """Id of the parameter set that acts now."""
    return rt.ids[int(state.S[_SX + ACTIVE])]
