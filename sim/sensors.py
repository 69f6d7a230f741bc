"""Sensors a series vehicle has, as a compiled lane kernel.

- ``w1``: motor encoder speed, optional noise and speed quantum ``2 pi / (counts * ts)``.
- ``w2``: wheel speed over CAN. Sampled every tick, noise added, quantised
  (``Q*floor(w2/Q + 0.5)``), marked invalid below a minimum speed, sent every
  ``frame_period`` ticks and received ``delay_samples`` (+ random jitter) ticks later; frames can
  be lost. The receiver holds the newest frame; w2 is *valid* when a frame has been received,
  its sample was above the minimum speed, and it is not older than the timeout. An invalid w2
  reads 0.
- ``T_mot`` estimate: ``gain * lag(T_mot)`` with a first-order lag.
- ``T_load`` measurement (the seed's measuring wheels), optional noise.

Timing (the order the runners follow at tick k): the plant state x_k is sampled, the frame
carrying w2(k) is written into the CAN ring, then the receiver looks at the frame sent at
``k - delay - jitter(k)`` (rounded down to a frame tick). With no jitter and a frame every tick,
the value read at tick k is exactly the one sampled at tick k - delay (and invalid for k < delay).
Random values are counter-based (see :mod:`sim.rng`): pure functions of the vehicle's key and
the tick.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.config import SensorConfig, TimingConfig
from sim.layout import at
from sim.rng import float_to_key, key_to_float, normal_approx, stream_keys, uniform

__all__ = [
    "SENSOR_FIELDS",
    "SENSOR_STATE_FIELDS",
    "SENSOR_OUTPUTS",
    "sensor_record",
    "sensor_timing",
    "initial_sensor_state",
    "sense",
    "can_transfer",
    "FAULT_CODES",
]

SENSOR_FIELDS = (
    "sd_w1",
    "q_w1",  # speed quantum of w1, 0: none
    "iq_w1",
    "sd_w2",
    "q_w2",
    "iq_w2",
    "w2_min",
    "p_loss",
    "tm_gain",
    "tm_alpha",  # lag: y = alpha*y + (1 - alpha)*T_mot
    "sd_tl",
    "key_w1",
    "key_w2",
    "key_can",
    "key_tl",
    # injected faults (studies of the supervisor; 0: none): w1 1 stuck at flt_w1_v, 2 NaN,
    # 3 offset by flt_w1_v; w2 1 stuck at flt_w2_v, 2 lost (invalid), 3 NaN; T_mot estimate
    # 1 stuck at flt_tm_v, 2 NaN
    "flt_w1",
    "flt_w1_v",
    "flt_w2",
    "flt_w2_v",
    "flt_tm",
    "flt_tm_v",
)
SENSOR_STATE_FIELDS = ("tm_lag", "last_frame", "accept_tick", "held", "cand_frame", "cand_value")
#: what `sense` returns, in order
SENSOR_OUTPUTS = ("w1_meas", "w2_meas", "w2_valid", "T_mot_est", "T_load_meas", "w2_age", "w2_new")
#: w2_new: 1 at the tick a frame is received (its value is news), 0 while the last one is held

(SD_W1, Q_W1, IQ_W1, SD_W2, Q_W2, IQ_W2, W2_MIN, P_LOSS, TM_GAIN, TM_ALPHA, SD_TL,
 KEY_W1, KEY_W2, KEY_CAN, KEY_TL, FLT_W1, FLT_W1_V, FLT_W2, FLT_W2_V, FLT_TM, FLT_TM_V) = range(len(SENSOR_FIELDS))  # fmt: skip
#: codes of the injected faults, by sensor
FAULT_CODES = {"w1": {"stuck": 1, "nan": 2, "offset": 3}, "w2": {"stuck": 1, "lost": 2, "nan": 3},
               "T_mot": {"stuck": 1, "nan": 2}}  # fmt: skip
TM_LAG, LAST_FRAME, ACCEPT_TICK, HELD, CAND_FRAME, CAND_VALUE = range(len(SENSOR_STATE_FIELDS))

#: random streams per vehicle: w1 noise, w2 noise, CAN (jitter and loss), T_load noise
N_STREAMS = 4
_LOSS_SALT = np.uint64(0xD1B54A32D192ED03)


def sensor_record(cfg: SensorConfig, timing: TimingConfig, keys: np.ndarray) -> np.ndarray:
    """Float64 record of one vehicle's sensors; ``keys`` are its N_STREAMS uint64 stream keys."""
    ts = timing.sample_time_s
    keys = np.asarray(keys, dtype=np.uint64)
    if keys.shape != (N_STREAMS,):
        raise ValueError(f"keys must have shape ({N_STREAMS},), got {keys.shape}")
    q1 = 2.0 * math.pi / (cfg.w1_encoder_counts_per_rev * ts) if cfg.w1_encoder_counts_per_rev else 0.0
    q2 = cfg.w2_quantisation_rad_s
    kf = key_to_float(keys)
    rec = dict(
        sd_w1=cfg.w1_noise_rad_s,
        q_w1=q1,
        iq_w1=1.0 / q1 if q1 else 0.0,
        sd_w2=cfg.w2_noise_rad_s,
        q_w2=q2,
        iq_w2=1.0 / q2 if q2 else 0.0,
        w2_min=cfg.w2_min_speed_rad_s,
        p_loss=cfg.w2_frame_loss_probability,
        tm_gain=cfg.T_mot_gain,
        tm_alpha=math.exp(-ts / cfg.T_mot_lag_s) if cfg.T_mot_lag_s > 0.0 else 0.0,
        sd_tl=cfg.T_load_noise_Nm,
        key_w1=kf[0],
        key_w2=kf[1],
        key_can=kf[2],
        key_tl=kf[3],
    )
    rec.update(dict.fromkeys(("flt_w1", "flt_w1_v", "flt_w2", "flt_w2_v", "flt_tm", "flt_tm_v"), 0.0))
    out = np.array([rec[n] for n in SENSOR_FIELDS], dtype=np.float64)
    out.flags.writeable = False
    return out


def sensor_keys(seed: int, vehicle_ids) -> np.ndarray:
    """Stream keys of shape (n_vehicles, N_STREAMS) for the sensors of the given vehicles."""
    return stream_keys(seed, vehicle_ids, N_STREAMS)


def sensor_timing(cfg: SensorConfig) -> tuple[int, int, int, int, int]:
    """Structural integers shared by all lanes: (delay, jitter, frame period, ring length, timeout)."""
    N, J, Pf = cfg.w2_delay_samples, cfg.w2_jitter_samples, cfg.w2_frame_period_samples
    return N, J, Pf, N + J + Pf, cfg.w2_timeout_samples


def initial_sensor_state() -> np.ndarray:
    """No frame received yet; the T_mot lag starts at 0."""
    s = np.zeros(len(SENSOR_STATE_FIELDS))
    s[LAST_FRAME] = -1.0
    s[ACCEPT_TICK] = -1.0e18
    return s


@njit(no_cpython_wrapper=True)
def _noise(sd, keyf, kk):
    """sd * noise, skipped (exactly 0) when sd == 0."""
    return sd * normal_approx(float_to_key(keyf), kk) if sd != 0.0 else 0.0


@njit(no_cpython_wrapper=True)
def _quantise(x, q, iq):
    return q * np.floor(x * iq + 0.5) if q != 0.0 else x


@njit(forceinline=True)
def can_transfer(P, pb, S, sb, R, rb, W, i, k, w2, wslot, s_nj, rslot_nj, N, J, Pf, L, jitter, noise):
    """CAN at tick k for lane i: send the frame of w2(k), fetch the candidate frame to receive.

    Writes the quantised (noisy) w2(k) into ring slot ``wslot`` (NaN below the minimum speed)
    and stores the newest frame sent at or before ``k - N - d`` (d: random latency 0..J when
    ``jitter``) as the candidate (its tick and value) in the sensor state; :func:`sense` decides
    whether it is received. The caller keeps the tick counters, so that no integer division
    runs per lane: ``wslot = k mod L``, ``s_nj`` the newest frame tick at or before ``k - N``,
    ``rslot_nj = s_nj mod L``. This is the only kernel that touches the ring, which keeps the
    lane loops simple enough to vectorise. ``jitter`` and ``noise`` are compile-time flags
    (False: no lane has latency jitter, resp. any noise or frame loss).
    """
    kk = np.uint64(k)
    w2n = w2
    if noise:
        w2n += _noise(P[at(pb, SD_W2, W, i)], P[at(pb, KEY_W2, W, i)], kk)
    q = _quantise(w2n, P[at(pb, Q_W2, W, i)], P[at(pb, IQ_W2, W, i)])
    R[at(rb, wslot, W, i)] = q if abs(w2) >= P[at(pb, W2_MIN, W, i)] else np.nan
    s = s_nj
    rslot = rslot_nj
    if jitter:
        s = k - N - np.int64(uniform(float_to_key(P[at(pb, KEY_CAN, W, i)]), kk) * (J + 1))
        s = s - s % Pf
        rslot = s % L
    S[at(sb, CAND_FRAME, W, i)] = s
    S[at(sb, CAND_VALUE, W, i)] = R[at(rb, rslot, W, i)]


@njit(forceinline=True)
def sense(P, pb, S, sb, W, i, k, w1, Tm, TL, timeout, noise, faults=True):
    """Sample lane i's sensors at tick k (after :func:`can_transfer`) from x_k's values.

    Receives the candidate CAN frame unless it is lost, older than the last one, or from
    before tick 0; updates the sensor state; returns SENSOR_OUTPUTS. ``faults`` (a
    compile-time flag; False: no lane has an injected fault) applies the injected faults.
    """
    kk = np.uint64(k)
    s = S[at(sb, CAND_FRAME, W, i)]
    last = S[at(sb, LAST_FRAME, W, i)]
    lost = False
    w1n = w1
    tlm = TL
    if noise:
        w1n += _noise(P[at(pb, SD_W1, W, i)], P[at(pb, KEY_W1, W, i)], kk)
        tlm += _noise(P[at(pb, SD_TL, W, i)], P[at(pb, KEY_TL, W, i)], kk)
        p_loss = P[at(pb, P_LOSS, W, i)]
        key_can = float_to_key(P[at(pb, KEY_CAN, W, i)])
        lost = p_loss > 0.0 and uniform(key_can ^ _LOSS_SALT, np.uint64(max(s, 0.0))) < p_loss
    w1m = _quantise(w1n, P[at(pb, Q_W1, W, i)], P[at(pb, IQ_W1, W, i)])
    accept = s >= 0.0 and s > last and not lost
    # loads first, then selects: no load under a condition (which would stop vectorisation)
    cand = S[at(sb, CAND_VALUE, W, i)]
    held = S[at(sb, HELD, W, i)]
    acc_tick = S[at(sb, ACCEPT_TICK, W, i)]
    last = s if accept else last
    held = cand if accept else held
    acc_tick = np.float64(k) if accept else acc_tick
    S[at(sb, LAST_FRAME, W, i)] = last
    S[at(sb, HELD, W, i)] = held
    S[at(sb, ACCEPT_TICK, W, i)] = acc_tick
    valid = last >= 0.0 and (k - acc_tick) <= timeout and held == held
    w2m = held if valid else 0.0
    # --- T_mot estimate
    a = P[at(pb, TM_ALPHA, W, i)]
    lag = a * S[at(sb, TM_LAG, W, i)] + (1.0 - a) * Tm
    S[at(sb, TM_LAG, W, i)] = lag
    tme = P[at(pb, TM_GAIN, W, i)] * lag
    # --- injected faults (selects on read-only fields: the lane loop stays branch free)
    if faults:
        f1 = P[at(pb, FLT_W1, W, i)]
        v1 = P[at(pb, FLT_W1_V, W, i)]
        w1m = v1 if f1 == 1.0 else (np.nan if f1 == 2.0 else (w1m + v1 if f1 == 3.0 else w1m))
        f2 = P[at(pb, FLT_W2, W, i)]
        v2 = P[at(pb, FLT_W2_V, W, i)]
        valid = valid and f2 != 2.0
        w2m = v2 if f2 == 1.0 else (0.0 if f2 == 2.0 else (np.nan if f2 == 3.0 else w2m))
        ft = P[at(pb, FLT_TM, W, i)]
        vt = P[at(pb, FLT_TM_V, W, i)]
        tme = vt if ft == 1.0 else (np.nan if ft == 2.0 else tme)
    return w1m, w2m, 1.0 if valid else 0.0, tme, tlm, k - last, 1.0 if accept else 0.0


@njit
def tick_counters(k, N, Pf, L):
    """(wslot, s_nj, rslot_nj) of tick k for :func:`sense`, with divisions (once per chunk)."""
    s = k - N
    s = s - s % Pf
    return k % L, s, s % L


@njit
def next_counters(wslot, s_nj, rslot_nj, fph, k, N, Pf, L):
    """Counters of tick k+1 from those of tick k, without division; ``fph = (k - N) mod Pf``."""
    wslot += 1
    if wslot == L:
        wslot = 0
    fph += 1
    if fph == Pf:
        fph = 0
        s_nj = k + 1 - N
        rslot_nj = wslot - N
        if rslot_nj < 0:
            rslot_nj += L
    return wslot, s_nj, rslot_nj, fph
