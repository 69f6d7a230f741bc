"""Grey-box identification of the drive train from recorded signals (the seed's PRBS test drives,
and windows of normal driving on board).

The model is the two-mass plant of :mod:`sim.plant`, run by the compiled :func:`sim.openloop.run_segments`
on the recorded input (T_ref through the motor loop, or the T_mot estimate). The fit is a
*short-horizon prediction error* (multiple shooting without continuity constraints): the record
is cut into segments of one prediction horizon, each segment starts from its own state (w1, w2
and the twist, and on board its own load torque), and those states are estimated together with
the physical parameters. A free run over the whole record would not do: with backlash the free
response is chaotic, and single shooting from guesses a factor 2 off diverges on some plants.

- Parameters are estimated as logarithms of their ratio to the guess, inside bounds (a factor 20
  either way): the backlash cannot collapse to zero, where its gradient vanishes. A parameter
  that ends on a bound makes the result not identifiable.
- w2 arrives ``delay_samples`` late over CAN, held between frames, and quantised: the residual
  compares the CAN value at tick k with the model's w2 at the tick the frame was sampled, and
  the quantisation is treated as measurement noise (it is not differentiable).
- Residuals are weighted by each output's residual RMS (two passes); the first pass uses segments
  of half the guessed mode's period (a continuation: from a factor 2 off, the phase of a whole
  horizon can wrap into a wrong minimum), the second the prediction horizon.
- Standard errors are cluster-robust (sandwich) with the segments as clusters: the residuals of a
  segment are strongly correlated (quantisation, model error), which errors from the Jacobian
  alone ignore (they were found 10-30 x too small); a test compares these errors with the spread
  of the estimates over noise realisations.
- The least-squares problem (a few parameters, hundreds of independent segments) is solved by a
  block Levenberg-Marquardt: the damped normal equations through the Schur complement on the
  parameters, the segments as small blocks (scipy's sparse trf, the test oracle, is several
  times slower on a window of a minute; benchmarks/cognitive.py).
- The fit is in percent per output (NRMSE, as MATLAB's ``compare``) over the prediction horizon;
  the free-run fit over the whole record is reported beside it.

With ``load = "unknown"`` (on board: no measuring wheels), T_load is a constant per segment,
estimated with the segment's states.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.signal import savgol_filter
from scipy.sparse import csr_matrix, lil_matrix

from cognitive.blas import single_threaded
from sim.config import (
    CoefficientLoadConfig, DriveConfig, MotorConfig, PlantConfig, PRBSProfile, SensorConfig, TimingConfig,
)  # fmt: skip
from sim.openloop import INPUT_KINDS, LANES, N_STATE, identification_record, run_free, run_segments, run_segments_lanes
from sim.plant import DPHI, W1, W2, first_mode_hz

__all__ = [
    "ESTIMABLE",
    "open_loop_model",
    "record_mode_hz",
    "IdentificationError",
    "Record",
    "IdentificationResult",
    "identify",
    "identify_window",
    "design_prbs",
    "nrmse_fit_percent",
]

#: parameters that can be estimated, with the PlantConfig field each one sets
ESTIMABLE = {
    "J2_kgm2": "J2_kgm2",
    "stiffness_Nm_per_rad": "stiffness_Nm_per_rad",
    "backlash_half_width_rad": "backlash_half_width_rad",
    "damping_Nms_per_rad": "damping_Nms_per_rad",
    "motor_bandwidth_hz": "motor.bandwidth_hz",
}
DEFAULT_ESTIMATE = ("J2_kgm2", "stiffness_Nm_per_rad", "backlash_half_width_rad")
_BOUND_FACTOR = 20.0
_STATES = (W1, W2, DPHI)  # estimated per segment


class IdentificationError(ValueError):
    """A record that cannot be identified from; the message names what is wrong."""


@dataclass(frozen=True)
class Record:
    """Recorded signals, one value per tick.

    ``u`` is T_ref or the T_mot estimate (``input_kind``); ``w2_meas`` the CAN value as received
    (delayed, held, quantised) and ``w2_valid`` whether it is valid; ``T_load`` the measured
    resisting torque or None (on board). NaN marks a missing value: segments that touch one are
    left out of the fit.

    ``w2_frame`` and ``w1_frame`` (an imported vehicle log, :mod:`ocm.jobs.canlog`): 1 at the
    ticks where a new frame of the signal arrived (None: w1 is measured every tick, and the
    w2 frames are those of the sensor config's frame period). A held value then counts once,
    at its arrival, as the sample of the tick its transport delay before. An input with frames
    (``T_mot_frame``, ``T_ref_frame``) is interpolated linearly between its arrivals.
    ``w2_late`` (an imported log's ``w2_late_samples``, :func:`ocm.jobs.canlog.frame_lateness`):
    at a w2 frame's arrival, the ticks it was taken later than a frame on time would have been;
    its value is then the sample of the tick its delay and its lateness before (NaN or None: the
    delay alone)."""

    ts: float
    u: np.ndarray
    input_kind: Literal["T_ref", "T_mot"]
    w1: np.ndarray
    w2_meas: np.ndarray
    w2_valid: np.ndarray
    T_load: np.ndarray | None = None
    w2_frame: np.ndarray | None = None
    w1_frame: np.ndarray | None = None
    w2_late: np.ndarray | None = None

    @classmethod
    def from_columns(cls, cols: dict[str, np.ndarray], ts: float | None = None,
                     input_kind: Literal["auto", "T_ref", "T_mot"] = "auto") -> "Record":
        """A record from named columns: ``t_s``, ``T_ref_Nm`` or ``T_mot_Nm`` (``auto``: T_ref
        when there is one), ``w1_rad_s``, ``w2_rad_s`` as received over CAN, optional
        ``T_load_Nm``, ``w2_valid``, ``w2_frame``, ``w1_frame`` and ``w2_late_samples``. A simulator's time series, which has the true speeds
        beside the measured ones, is read through ``w2_meas_rad_s`` (and ``w1_meas_rad_s``)
        when present. Checks the time axis (against ``ts``, if given)."""
        w1c = "w1_meas_rad_s" if "w1_meas_rad_s" in cols else "w1_rad_s"
        w2c = "w2_meas_rad_s" if "w2_meas_rad_s" in cols else "w2_rad_s"
        if input_kind == "auto":
            input_kind = "T_ref" if "T_ref_Nm" in cols else "T_mot"
        missing = [c for c in ("t_s", w1c, w2c, f"{input_kind}_Nm") if c not in cols]
        if missing:
            raise IdentificationError(f"the record lacks the column(s) {missing}; it has {sorted(cols)}")
        arr = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in cols.items()}
        t = arr["t_s"]
        n = t.size
        if n < 3:
            raise IdentificationError(f"the record has {n} rows; identification needs seconds of data")
        bad_len = {k: v.size for k, v in arr.items() if v.size != n}
        if bad_len:
            raise IdentificationError(f"columns of unequal length: t_s has {n} rows, {bad_len}")
        if not np.all(np.isfinite(t)):
            raise IdentificationError(f"t_s is not finite at rows {np.flatnonzero(~np.isfinite(t))[:10].tolist()}")
        dt = np.diff(t)
        if np.any(dt <= 0):
            rows = np.flatnonzero(dt <= 0)[:10] + 1
            raise IdentificationError(f"t_s must increase strictly; it does not at rows {rows.tolist()}")
        step = float(np.median(dt))
        if ts is not None and abs(step - ts) > 1e-6 * ts:
            raise IdentificationError(f"the record is sampled every {step:g} s, the config's sample_time_s is {ts:g} s")
        ts = ts or step
        off = np.flatnonzero(np.abs(dt - ts) > 0.01 * ts)
        if off.size:
            raise IdentificationError(
                f"t_s is not uniformly sampled at {ts:g} s: steps of {dt[off[:5]].tolist()} s at rows "
                f"{(off[:5] + 1).tolist()}; resample the record or split it"
            )
        valid = arr["w2_valid"] > 0.5 if "w2_valid" in arr else np.ones(n, dtype=bool)
        frame = {c: arr[c] > 0.5 if c in arr else None for c in ("w2_frame", "w1_frame")}
        u = arr[f"{input_kind}_Nm"]
        if f"{input_kind}_frame" in arr:  # from frames: linear between them (a torque is smooth)
            k = np.flatnonzero((arr[f"{input_kind}_frame"] > 0.5) & np.isfinite(u))
            if k.size >= 2:
                u = np.where(np.isfinite(u), np.interp(np.arange(n), k, u[k]), np.nan)
        return cls(ts, u, input_kind, arr[w1c], arr[w2c], valid, arr.get("T_load_Nm"), frame["w2_frame"],
                   frame["w1_frame"], arr.get("w2_late_samples") if frame["w2_frame"] is not None else None)

    @property
    def n(self) -> int:
        return self.u.size


@dataclass(frozen=True)
class IdentificationResult:
    """Estimates with cluster-robust standard errors, fits and a verdict."""

    params: dict[str, float]
    std_errors: dict[str, float]
    fit_percent: dict[str, float]
    free_run_fit_percent: dict[str, float]
    identifiable: bool
    reason: str
    confidence: float
    elapsed_s: float
    horizon_s: float
    n_segments: int
    excluded_segments: int
    nfev: int
    at_bound: tuple[str, ...] = ()
    #: the prediction over the horizon and the measured outputs, for figures: ticks, w1, w2
    prediction: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def as_dict(self) -> dict:
        return {
            "params": self.params,
            "std_errors": self.std_errors,
            "fit_percent": self.fit_percent,
            "free_run_fit_percent": self.free_run_fit_percent,
            "identifiable": {"value": self.identifiable, "reason": self.reason},
            "confidence": self.confidence,
            "elapsed_s": self.elapsed_s,
            "horizon_s": self.horizon_s,
            "n_segments": self.n_segments,
            "excluded_segments": self.excluded_segments,
            "nfev": self.nfev,
            "at_bound": list(self.at_bound),
        }


def nrmse_fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """``100 (1 - ||y - y_hat|| / ||y - mean(y)||)``, MATLAB's ``compare`` fit."""
    y = np.asarray(y, float)
    den = np.linalg.norm(y - y.mean())
    if den == 0.0:
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y - np.asarray(y_hat, float)) / den))


def _set(cfg: PlantConfig, name: str, value: float) -> PlantConfig:
    if name == "motor_bandwidth_hz":
        return cfg.model_copy(update={"motor": MotorConfig(bandwidth_hz=value, damping_ratio=cfg.motor.damping_ratio)})
    return cfg.model_copy(update={ESTIMABLE[name]: value})


def _get(cfg: PlantConfig, name: str) -> float:
    return cfg.motor.bandwidth_hz if name == "motor_bandwidth_hz" else float(getattr(cfg, ESTIMABLE[name]))


def open_loop_model(nominal: PlantConfig) -> PlantConfig:
    """The guess as the open-loop model: two masses, J2 the effective wheel-side inertia, no
    load coefficients (the record's T_load is the whole resisting torque)."""
    from sim.plant import effective_J2

    return PlantConfig(
        J1_kgm2=nominal.J1_kgm2, J2_kgm2=effective_J2(nominal), stiffness_Nm_per_rad=nominal.stiffness_Nm_per_rad,
        damping_Nms_per_rad=nominal.damping_Nms_per_rad, backlash_half_width_rad=nominal.backlash_half_width_rad,
        motor=nominal.motor, load=CoefficientLoadConfig(),
    )  # fmt: skip


class _Problem:
    """One least-squares problem: a segmentation, the residual function and its sparsity."""

    def __init__(self, rec: Record, guess: PlantConfig, timing: TimingConfig, estimate: tuple[str, ...],
                 delay: int, frame_period: int, length: int, load_known: bool, sigma: tuple[float, float]):
        self.rec, self.guess, self.timing, self.estimate = rec, guess, timing, estimate
        self.N, self.Pf, self.L, self.load_known = delay, frame_period, length, load_known
        n = rec.n
        # the CAN value read at tick k was sampled at src(k): frames every Pf ticks, or those
        # of the record's arrival flags, each sampled ``delay`` ticks before it arrived
        k = np.arange(n)
        arrival = ((k - delay) % frame_period == 0) if rec.w2_frame is None else rec.w2_frame
        last = np.maximum.accumulate(np.where(arrival, k, -1))
        # a frame that came late (a log's w2_late) was sampled its lateness earlier still
        late = None
        if rec.w2_late is not None:
            late = np.where(arrival & np.isfinite(rec.w2_late), np.round(np.nan_to_num(rec.w2_late)), 0.0).astype(np.int64)
        self.src = np.where(last >= 0, last - delay - (late[np.maximum(last, 0)] if late is not None else 0), -1)
        usable = rec.w2_valid & (self.src >= 0) & np.isfinite(rec.w2_meas)
        bad = ~np.isfinite(rec.u) | ~np.isfinite(rec.w1)  # (an imported log's gaps are NaN)
        if load_known:
            bad |= ~np.isfinite(rec.T_load)
        # T_ref through the motor loop: its state at the record's start is unknown (taken as
        # T_mot = T_ref); segments begin once that error has decayed to e^-8
        first = 0
        if rec.input_kind == "T_ref":
            sigma_m = guess.motor.damping_ratio * 2.0 * math.pi * guess.motor.bandwidth_hz
            first = int(math.ceil(8.0 / (min(sigma_m, 2.0 * math.pi * guess.motor.bandwidth_hz) * rec.ts)))
        starts = np.arange(first, n - length - delay - frame_period, length)
        keep = np.array([not bad[s : s + length + 1].any() for s in starts], dtype=bool)
        self.n_candidates = starts.size
        self.starts = starts[keep].astype(np.int64)
        self.S = self.starts.size
        # measured w2 for each model tick j = start + i: the CAN value read at j + N (+ the hold)
        # whose source is j; with frames every Pf ticks only the frame ticks have one
        j = self.starts[:, None] + np.arange(length)[None, :]
        if late is None:
            kk = j + delay
            inside = kk < n
            kk = np.minimum(kk, n - 1)
            self.w2_mask = inside & usable[kk] & arrival[kk]
        else:  # each arrival at the model tick its value was sampled at (the same as above where none is late)
            arr = np.flatnonzero(arrival & usable)
            s_arr = arr - delay - late[arr]
            at = np.full(n, -1, dtype=np.int64)
            at[s_arr[s_arr >= 0]] = arr[s_arr >= 0]
            kk = at[j]
            self.w2_mask = kk >= 0
            kk = np.maximum(kk, 0)
        self.w2_y = np.where(self.w2_mask, np.nan_to_num(rec.w2_meas[kk]), 0.0)
        self.w1_y = np.nan_to_num(rec.w1[j])
        # w1 from frames: compared at the ticks a frame arrived (else at every tick)
        self.w1_mask = np.ones(j.shape, dtype=bool) if rec.w1_frame is None else rec.w1_frame[j]
        self.u = np.nan_to_num(rec.u)
        self.Tl_rec = np.nan_to_num(rec.T_load) if load_known else np.zeros(n)
        self.sigma = sigma
        self.n_theta = len(estimate)
        self.n_seg_par = len(_STATES) + (0 if load_known else 1)
        self.kind = INPUT_KINDS[rec.input_kind]
        self._out = tuple(np.empty((self.S, length)) for _ in range(3))
        #: the segments' ticks in order (the segments do not overlap)
        self.seg_ticks = j.ravel()

    # --- parameter vector: [log ratios of theta | per segment: w1, w2, dphi (, T_load)] ---
    def plant(self, x: np.ndarray) -> PlantConfig:
        cfg = self.guess
        for i, name in enumerate(self.estimate):
            cfg = _set(cfg, name, _get(self.guess, name) * math.exp(x[i]))
        return cfg

    def seg(self, x: np.ndarray) -> np.ndarray:
        return x[self.n_theta :].reshape(self.S, self.n_seg_par)

    def motor_states(self, cfg: PlantConfig) -> np.ndarray:
        """Segment start states with the torque-loop states filled in: the motor loop does not
        depend on the mechanics, so one free run of the same model gives them exactly (from
        T_mot = T_ref at the record's first tick: a record may start in the middle of a drive)."""
        X0 = np.zeros((self.S, N_STATE))
        if self.kind == 0:
            x0 = np.zeros(N_STATE)
            x0[3] = self.u[0]
            tr = free_run(self.rec, cfg, self.timing, x0, self.Tl_rec)
            X0[:, 3:] = tr[self.starts, 3:]
        return X0

    def fill_inputs(self, x: np.ndarray, X0: np.ndarray, Tl: np.ndarray | None) -> np.ndarray:
        """The model run of ``x``: its plant record, returned; the segments' start states
        written into ``X0`` (S, N_STATE); for an unknown load each segment's constant written
        over its ticks into ``Tl`` (n, zeros elsewhere; None where the record's load is used)."""
        cfg = self.plant(x)
        sp = self.seg(x)
        X0[:] = self._motor_cache(cfg)
        X0[:, W1] = sp[:, 0]
        X0[:, W2] = sp[:, 1]
        X0[:, DPHI] = sp[:, 2]
        if Tl is not None:
            Tl[self.seg_ticks] = np.repeat(sp[:, 3], self.L)
        return identification_record(cfg, self.timing, self.rec.input_kind)

    def simulate(self, x: np.ndarray):
        X0 = np.empty((self.S, N_STATE))
        Tl = self.Tl_rec if self.load_known else np.zeros(self.rec.n)
        P = self.fill_inputs(x, X0, None if self.load_known else Tl)
        w1, w2, dphi = self._out
        run_segments(P, X0, self.u, Tl, self.starts, self.L, self.kind, self.timing.sample_time_s,
                     self.timing.rk4_substeps, w1, w2, dphi)
        return w1, w2

    def weighted_errors(self, w1: np.ndarray, w2: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The model's w1 and w2 (..., S, L) less the measured, over their weights, 0 where
        nothing was measured: (..., S, 2L), a segment's w1 errors and then its w2 errors (into
        ``out`` if given)."""
        L = w1.shape[-1]
        if out is None:
            out = np.empty(w1.shape[:-1] + (2 * L,))
        out[..., :L] = np.where(self.w1_mask, (w1 - self.w1_y) / self.sigma[0], 0.0)
        out[..., L:] = np.where(self.w2_mask, (w2 - self.w2_y) / self.sigma[1], 0.0)
        return out

    def residuals_lanes(self, xs: list[np.ndarray]) -> np.ndarray:
        """:meth:`residuals` of each of ``xs``, (len(xs), S * 2L), bit for bit, from runs
        :data:`sim.openloop.LANES` at a time (:func:`sim.openloop.run_segments_lanes`): the
        forward-difference Jacobian's runs, one compiled call for up to eight columns where
        :meth:`residuals` would make eight."""
        W, S, L, n = LANES, self.S, self.L, self.rec.n
        out = np.empty((len(xs), S, 2 * L))
        w1 = np.empty((W, S, L))
        w2 = np.empty((W, S, L))
        X0 = np.empty((W, S, N_STATE))
        # the loads: the record's, or each segment's constant over its ticks (fill_inputs writes
        # the same ticks every tile, the others stay 0)
        Tl = np.repeat(self.Tl_rec[None, :], W, axis=0) if self.load_known else np.zeros((W, n))
        for t0 in range(0, len(xs), W):
            tile = xs[t0 : t0 + W]
            m = len(tile)
            rec = [self.fill_inputs(tile[min(i, m - 1)], X0[i], None if self.load_known else Tl[i])
                   for i in range(W)]  # (a short tile's free lanes repeat its last run)
            run_segments_lanes(np.column_stack(rec), X0, self.u, Tl, self.starts, L, self.kind,
                               self.timing.sample_time_s, self.timing.rk4_substeps, w1, w2)  # fmt: skip
            self.weighted_errors(w1[:m], w2[:m], out[t0 : t0 + m])
        return out.reshape(len(xs), -1)

    def _motor_cache(self, cfg: PlantConfig) -> np.ndarray:
        key = (cfg.motor.bandwidth_hz, cfg.motor.damping_ratio)
        if getattr(self, "_mkey", None) != key:
            self._mkey, self._mval = key, self.motor_states(cfg)
        return self._mval

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self.weighted_errors(*self.simulate(x)).ravel()  # segment-major: a segment's rows together

    def sparsity(self) -> csr_matrix:
        """Pattern of the Jacobian (for checking the block solver against scipy's least_squares)."""
        m = self.S * 2 * self.L
        p = self.n_theta + self.S * self.n_seg_par
        A = lil_matrix((m, p), dtype=np.int8)
        A[:, : self.n_theta] = 1
        for s in range(self.S):
            c = self.n_theta + s * self.n_seg_par
            A[s * 2 * self.L : (s + 1) * 2 * self.L, c : c + self.n_seg_par] = 1
        return A.tocsr()

    def initial_segments(self, cfg: PlantConfig) -> np.ndarray:
        """Segment states from the data: w1 measured, w2 from the CAN value sampled then (or
        w1), the twist from the quasi-static shaft torque u - J1 dw1/dt, the load from the
        mean acceleration."""
        rec, ts = self.rec, self.rec.ts
        f0 = first_mode_hz(cfg)
        win = max(5, int(0.25 / (f0 * ts)) | 1)
        w1 = np.nan_to_num(rec.w1)
        dw1 = savgol_filter(w1, win, 2, deriv=1, delta=ts)  # records are many windows long
        Tm = np.nan_to_num(rec.u)
        Tg = Tm - cfg.J1_kgm2 * dw1
        C, phiB = cfg.stiffness_Nm_per_rad, cfg.backlash_half_width_rad
        out = np.zeros((self.S, self.n_seg_par))
        for s, k0 in enumerate(self.starts):
            out[s, 0] = w1[k0]
            row = self.w2_mask[s]
            out[s, 1] = self.w2_y[s, np.argmax(row)] if row.any() else w1[k0]
            T = Tg[k0]
            out[s, 2] = T / C + math.copysign(phiB, T) if abs(T) > 1e-9 else 0.0
            if not self.load_known:
                k1 = k0 + self.L - 1
                acc = (w1[k1] - w1[k0]) / ((k1 - k0) * ts)
                out[s, 3] = float(np.mean(Tm[k0 : k1 + 1])) - (cfg.J1_kgm2 + cfg.J2_kgm2) * acc
        return out


def free_run(rec: Record, cfg: PlantConfig, timing: TimingConfig, x0: np.ndarray,
             T_load: np.ndarray | None = None) -> np.ndarray:
    """States (n x N_STATE) of one free run of the model ``cfg`` over the record's input."""
    out = np.empty((rec.n, N_STATE))
    Tl = np.zeros(rec.n) if T_load is None else np.nan_to_num(T_load)
    P = identification_record(cfg, timing, rec.input_kind)
    run_free(P, np.asarray(x0, float), np.nan_to_num(rec.u), Tl, INPUT_KINDS[rec.input_kind],
             timing.sample_time_s, timing.rk4_substeps, out)
    return out


@dataclass
class _Fit:
    x: np.ndarray
    cost: float
    nfev: int
    success: bool
    message: str
    se_log: np.ndarray | None = None


def _blocks(prob: _Problem, x: np.ndarray, r: np.ndarray):
    """Forward-difference Jacobian in blocks: ``Jt`` (S, m, p) for theta and ``Js`` (S, m, q) for
    each segment's own parameters (segments are independent, so perturbing parameter j of every
    segment at once gives all of their columns j in one run)."""
    S, q, p = prob.S, prob.n_seg_par, prob.n_theta
    R = r.reshape(S, -1)
    Jt = np.empty((S, R.shape[1], p))
    Js = np.empty((S, R.shape[1], q))
    eps = np.sqrt(np.finfo(float).eps)
    xs, hs = [], []
    for i in range(p):
        xp = x.copy()
        h = eps * max(1.0, abs(x[i]))
        xp[i] += h
        xs.append(xp)
        hs.append(h)
    seg = prob.seg(x)
    for j in range(q):
        xp = x.copy()
        h = eps * np.maximum(1.0, np.abs(seg[:, j]))
        prob.seg(xp)[:, j] += h
        xs.append(xp)
        hs.append(h)
    Rs = prob.residuals_lanes(xs)  # the columns' runs, eight at a time
    for i in range(p):
        Jt[:, :, i] = (Rs[i].reshape(S, -1) - R) / hs[i]
    for j in range(q):
        Js[:, :, j] = (Rs[p + j].reshape(S, -1) - R) / hs[p + j][:, None]
    return Jt, Js


def _normal(Jt, Js, R):
    Att = np.einsum("smi,smj->ij", Jt, Jt)
    Ats = np.einsum("smi,smj->sij", Jt, Js)
    Ass = np.einsum("smi,smj->sij", Js, Js)
    gt_s = np.einsum("smi,sm->si", Jt, R)
    gs = np.einsum("smi,sm->si", Js, R)
    return Att, Ats, Ass, gt_s, gs


def _lm(prob: _Problem, x0: np.ndarray, max_iter: int, ftol: float = 1e-9, xtol: float = 1e-7,
        fix_theta: bool = False) -> _Fit:
    """Levenberg-Marquardt on the block structure of the problem: a few global parameters theta
    and independent segments. The damped normal equations are solved through the Schur
    complement on theta (a p x p system; the segment blocks are q x q), so an iteration costs a
    few model runs and O(S) small solves, whatever the record length. theta is kept inside its
    bounds by projection; ``fix_theta`` moves the segment parameters only. Returns the solution
    with the cluster-robust standard errors of theta (see :func:`_cluster_se`)."""
    p, q, S = prob.n_theta, prob.n_seg_par, prob.S
    lim = math.log(_BOUND_FACTOR)
    x = x0.copy()
    x[:p] = np.clip(x[:p], -lim, lim)
    r = prob.residuals(x)
    cost = 0.5 * float(r @ r)
    nfev, lam, nu = 1, 1e-3, 2.0
    success, message = False, f"{max_iter} iterations without convergence"
    for _ in range(max_iter):
        Jt, Js = _blocks(prob, x, r)
        nfev += p + q
        R = r.reshape(S, -1)
        Att, Ats, Ass, gt_s, gs = _normal(Jt, Js, R)
        gt = gt_s.sum(0)
        dt_diag = np.maximum(np.diag(Att), 1e-300)
        ds_diag = np.maximum(np.einsum("sii->si", Ass), 1e-300)
        while True:
            B = np.linalg.inv(Ass + lam * ds_diag[:, :, None] * np.eye(q))
            AB = np.einsum("sij,sjk->sik", Ats, B)
            Sc = Att + lam * np.diag(dt_diag) - np.einsum("sik,sjk->ij", AB, Ats)
            rhs = -gt + np.einsum("sik,sk->i", AB, gs)
            try:
                dtheta = np.zeros(p) if fix_theta else np.linalg.solve(Sc, rhs)
            except np.linalg.LinAlgError:
                lam *= nu
                nu *= 2.0
                continue
            dseg = -np.einsum("sij,sj->si", B, gs + np.einsum("sji,j->si", Ats, dtheta))
            xn = x.copy()
            xn[:p] = np.clip(x[:p] + dtheta, -lim, lim)
            dtheta = xn[:p] - x[:p]
            prob.seg(xn)[:] += dseg
            rn = prob.residuals(xn)
            nfev += 1
            cn = 0.5 * float(rn @ rn)
            # predicted reduction of the linear model
            step = np.concatenate([dtheta, dseg.ravel()])
            grad = np.concatenate([gt, gs.ravel()])
            jstep = np.einsum("smi,i->sm", Jt, dtheta) + np.einsum("smj,sj->sm", Js, dseg)
            pred = -(grad @ step) - 0.5 * float(np.sum(jstep * jstep))
            rho = (cost - cn) / pred if pred > 0 else -1.0
            if np.isfinite(cn) and cn < cost:
                x, r, old, cost = xn, rn, cost, cn
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3) if rho > 0 else 1.0
                nu = 2.0
                break
            lam *= nu
            nu *= 2.0
            if lam > 1e16:
                old = cost
                break
        if lam > 1e16:
            success, message = True, "no further decrease of the cost"
            break
        small_step = float(np.max(np.abs(dtheta))) < xtol
        if old - cost <= ftol * old or (small_step and old - cost <= 1e3 * ftol * old):
            success, message = True, f"relative decrease of the cost below {ftol:g}"
            break
    Jt, Js = _blocks(prob, x, r)
    nfev += p + q
    return _Fit(x, cost, nfev, success, message, _cluster_se(*_normal(Jt, Js, r.reshape(S, -1)), S))


def _cluster_se(Att, Ats, Ass, gt_s, gs, S: int) -> np.ndarray:
    """Cluster-robust standard errors of theta with the segments as clusters: the theta block of
    ``A^-1 (sum_s g_s g_s') A^-1`` with ``A = J'J`` and ``g_s = J_s' r_s``. Through the Schur
    complement ``Sc`` on theta it is ``Sc^-1 (sum_s h_s h_s') Sc^-1`` with
    ``h_s = g_theta,s - A_theta,s A_ss^-1 g_s,s``. The residuals inside a segment are strongly
    correlated (quantisation, model error); errors that assume white residuals come out far
    too small."""
    try:
        B = np.linalg.pinv(Ass)  # a segment at standstill inside the gap does not see its twist
        AB = np.einsum("sij,sjk->sik", Ats, B)
        Sc = Att - np.einsum("sik,sjk->ij", AB, Ats)
        h = gt_s - np.einsum("sik,sk->si", AB, gs)
        Si = np.linalg.inv(Sc)
    except np.linalg.LinAlgError:
        return np.full(Att.shape[0], np.inf)
    cov = Si @ (h.T @ h) @ Si * (S / max(S - 1, 1))
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def record_mode_hz(rec: Record, f_lo: float = 1.0) -> float | None:
    """The record's own oscillation: the largest peak of the spectrum of w1's change per tick
    (the rigid body's motion left out) between ``f_lo`` and 0.4 / ts, with gaps bridged
    linearly; None for less than 2 s of w1."""
    k = np.flatnonzero(np.isfinite(rec.w1))
    if k.size * rec.ts < 2.0:
        return None
    w1 = np.interp(np.arange(k[0], k[-1] + 1), k, rec.w1[k])
    from sim.analysis import dominant_frequency_hz

    return dominant_frequency_hz(np.diff(w1), rec.ts, f_lo, 0.4 / rec.ts)


@single_threaded
def identify(
    rec: Record,
    nominal: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    *,
    estimate: tuple[str, ...] = DEFAULT_ESTIMATE,
    horizon_s: float = 0.2,
    load: Literal["measured", "unknown"] = "measured",
    max_rel_std_error: float = 0.05,
    min_fit_percent: float = 80.0,
    max_iter: int = 100,
) -> IdentificationResult:
    """Estimate ``estimate`` (names of :data:`ESTIMABLE`) from ``rec``, starting from
    ``nominal`` (which also gives J1 and whatever is not estimated); ``sensors`` gives the CAN
    delay, frame period and the w2 quantisation and noise. ``load = "unknown"``: the record's
    T_load is not used (on board), a constant per segment is estimated instead.

    The fit is local. Where the one from the guess is not identifiable and ended on the search
    bound with the stiffness estimated, it runs once more from the guess with the stiffness
    that puts its first mode at the record's own oscillation (:func:`record_mode_hz`), and that
    fit is kept where it is identifiable or fits better over the horizon (the reason says so).

    Raises :class:`IdentificationError` for a record that cannot be used (too short, no
    excitation, wrong sampling); a fit that does not pin the parameters down is returned with
    ``identifiable = False`` and the reason."""
    kw = dict(estimate=estimate, horizon_s=horizon_s, load=load, max_rel_std_error=max_rel_std_error,
              min_fit_percent=min_fit_percent, max_iter=max_iter)  # fmt: skip
    res = _identify(rec, nominal, sensors, timing, **kw)
    if res.identifiable or not res.at_bound or "stiffness_Nm_per_rad" not in estimate:
        return res
    f_rec, f_guess = record_mode_hz(rec), first_mode_hz(open_loop_model(nominal))
    if f_rec is None or not f_rec > 0.0:
        return res
    C = nominal.stiffness_Nm_per_rad * (f_rec / f_guess) ** 2
    again = _identify(rec, nominal.model_copy(update={"stiffness_Nm_per_rad": C}), sensors, timing, **kw)
    if not (again.identifiable or min(again.fit_percent.values()) > min(res.fit_percent.values())):
        return replace(res, nfev=res.nfev + again.nfev, elapsed_s=res.elapsed_s + again.elapsed_s)
    return replace(again, nfev=res.nfev + again.nfev, elapsed_s=res.elapsed_s + again.elapsed_s,
                   reason=f"{again.reason} (from the guess {res.reason}; restarted from the stiffness {C:.4g} "
                          f"Nm/rad of the record's {f_rec:.2f} Hz oscillation)")  # fmt: skip


def _identify(rec: Record, nominal: PlantConfig, sensors: SensorConfig, timing: TimingConfig, *,
              estimate: tuple[str, ...], horizon_s: float, load: str, max_rel_std_error: float,
              min_fit_percent: float, max_iter: int) -> IdentificationResult:  # fmt: skip
    """One local fit from ``nominal``'s guess (:func:`identify`)."""
    t0 = time.perf_counter()
    unknown = [e for e in estimate if e not in ESTIMABLE]
    if unknown or not estimate:
        raise ValueError(f"estimate must name some of {list(ESTIMABLE)}, got {list(estimate)}")
    if abs(rec.ts - timing.sample_time_s) > 1e-9 * timing.sample_time_s:
        raise IdentificationError(f"the record's tick is {rec.ts:g} s, the timing's {timing.sample_time_s:g} s")
    if load == "measured" and rec.T_load is None:
        raise IdentificationError('load = "measured" needs a T_load_Nm column; on board, use load = "unknown"')
    if rec.input_kind == "T_mot" and "motor_bandwidth_hz" in estimate:
        raise IdentificationError("the motor bandwidth is not identifiable from T_mot; record T_ref to estimate it")
    ts = rec.ts
    N, Pf = sensors.w2_delay_samples, sensors.w2_frame_period_samples
    n_h = max(2, int(round(horizon_s / ts)))
    need = 5 * n_h + N + Pf
    if rec.n < need:
        raise IdentificationError(
            f"the record has {rec.n} ticks ({rec.n * ts:g} s); with a horizon of {horizon_s:g} s and a CAN delay "
            f"of {N} ticks it needs at least {need} ({need * ts:g} s)"
        )
    guess = open_loop_model(nominal)
    u = rec.u[np.isfinite(rec.u)]
    w1 = rec.w1[np.isfinite(rec.w1)]
    if u.size < need or np.ptp(u) <= 1e-9 * max(1.0, np.abs(u).max()):
        raise IdentificationError(f"the input {rec.input_kind}_Nm is constant: the record has no excitation")
    if w1.size < need or np.ptp(w1) == 0.0:
        raise IdentificationError("w1_rad_s is constant: the drive train did not move")
    f0 = first_mode_hz(guess)
    q_sd = sensors.w2_quantisation_rad_s / math.sqrt(12.0)
    sig0 = max(math.hypot(q_sd, sensors.w2_noise_rad_s), 1e-3)
    load_known = load == "measured"
    x_theta = np.zeros(len(estimate))
    nfev = 0
    sigma = (sig0, sig0)
    prob = None
    # pass 1: segments of about half the guessed mode's period, weights from the sensor config;
    # pass 2: segments of the horizon, weights from the residuals of pass 1, the segment states
    # fitted first with the parameters of pass 1 held (from the data, the states can lead the
    # joint fit into a wrong minimum, with the unknown loads of the segments absorbing J2)
    m = max(1, int(round(n_h / max(10.0, 0.5 / (f0 * ts)))))
    res = None
    for L in (n_h // m, n_h):
        prob = _Problem(rec, guess, timing, tuple(estimate), N, Pf, L, load_known, sigma)
        if prob.S < 3:
            raise IdentificationError(
                f"only {prob.S} of {prob.n_candidates} segments of {L * ts:g} s are free of NaN; the record is too "
                "gappy to identify from"
            )
        cfg = prob.plant(np.concatenate([x_theta, np.zeros(prob.S * prob.n_seg_par)]))
        x0 = np.concatenate([x_theta, prob.initial_segments(cfg).ravel()])
        if res is not None:  # the segment states first, at the parameters of pass 1
            x0 = _lm(prob, x0, max_iter, fix_theta=True).x
        res = _lm(prob, x0, max_iter)
        nfev += res.nfev
        x_theta = res.x[: prob.n_theta]
        w1p, w2p = prob.simulate(res.x)
        rms1 = float(np.sqrt(np.sum(((w1p - prob.w1_y) * prob.w1_mask) ** 2) / max(prob.w1_mask.sum(), 1)))
        rms2 = float(np.sqrt(np.sum(((w2p - prob.w2_y) * prob.w2_mask) ** 2) / max(prob.w2_mask.sum(), 1)))
        top = max(rms1, rms2, 1e-12)
        sigma = (max(rms1, 1e-3 * top), max(rms2, 1e-3 * top))
    assert prob is not None and res is not None
    x = res.x
    cfg = prob.plant(x)
    se_log = res.se_log
    params = {name: _get(cfg, name) for name in estimate}
    std = {name: float(params[name] * se_log[i]) for i, name in enumerate(estimate)}
    # fits over the horizon, and of the free run
    w1p, w2p = prob.simulate(x)
    m = prob.w2_mask
    m1 = prob.w1_mask
    fit = {"w1_rad_s": nrmse_fit_percent(prob.w1_y[m1], w1p[m1]),
           "w2_rad_s": nrmse_fit_percent(prob.w2_y[m], w2p[m])}  # fmt: skip
    sp = prob.seg(x)
    x_first = prob.motor_states(cfg)[0].copy()
    x_first[[W1, W2, DPHI]] = sp[0, :3]
    Tl = prob.Tl_rec
    if not load_known:
        Tl = np.interp(np.arange(rec.n), prob.starts + 0.5 * prob.L, sp[:, 3])
    fr = free_run(rec, cfg, timing, x_first, Tl)
    k0 = int(prob.starts[0])
    k = np.arange(k0, rec.n)
    ok = rec.w2_valid[k] & np.isfinite(rec.w2_meas[k]) & (prob.src[k] >= k0)
    fin = np.isfinite(rec.w1[k]) & (True if rec.w1_frame is None else rec.w1_frame[k])
    free_fit = {"w1_rad_s": nrmse_fit_percent(rec.w1[k][fin], fr[k[fin], W1]),
                "w2_rad_s": nrmse_fit_percent(rec.w2_meas[k][ok], fr[prob.src[k][ok], W2])}  # fmt: skip
    at_bound = tuple(name for i, name in enumerate(estimate) if abs(x[i]) > math.log(_BOUND_FACTOR) - 1e-3)
    rel = {name: std[name] / abs(params[name]) if params[name] else math.inf for name in estimate}
    reasons = []
    if at_bound:
        reasons.append(f"{list(at_bound)} ended on the search bound (a factor {_BOUND_FACTOR:g} from the guess)")
    loose = {name: round(v, 4) for name, v in rel.items() if not v <= max_rel_std_error}
    if loose:
        reasons.append(f"relative standard errors above {max_rel_std_error:g}: {loose}")
    low = {name: round(v, 1) for name, v in fit.items() if not v >= min_fit_percent}
    if low:
        reasons.append(f"fit over the {horizon_s:g} s horizon below {min_fit_percent:g} %: {low}")
    if not res.success:
        reasons.append(f"the fit did not converge: {res.message}")
    worst = max(rel.values())
    confidence = float(math.exp(-worst / max_rel_std_error) * np.clip(min(fit.values()) / 100.0, 0.0, 1.0))
    if not np.isfinite(confidence) or at_bound:
        confidence = 0.0
    ident = not reasons
    reason = "; ".join(reasons) if reasons else (
        f"relative standard errors at most {worst:.2%}, fit over the horizon at least {min(fit.values()):.1f} %"
    )
    j = prob.starts[:, None] + np.arange(prob.L)[None, :]
    prediction = {"tick": j, "w1": w1p.copy(), "w2": w2p.copy(), "w1_meas": np.where(m1, prob.w1_y, np.nan),
                  "w2_meas": np.where(m, prob.w2_y, np.nan), "free_w1": fr[:, W1].copy(), "free_w2": fr[:, W2].copy(),
                  "free_first_tick": np.array([k0])}  # fmt: skip
    return IdentificationResult(
        params=params, std_errors=std, fit_percent=fit, free_run_fit_percent=free_fit, identifiable=ident,
        reason=reason, confidence=confidence, elapsed_s=time.perf_counter() - t0, horizon_s=n_h * ts,
        n_segments=prob.S, excluded_segments=prob.n_candidates - prob.S, nfev=int(nfev), at_bound=at_bound,
        prediction=prediction,
    )  # fmt: skip


@single_threaded
def identify_window(
    rec: Record,
    nominal: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    *,
    horizon_s: float = 0.2,
    max_rel_std_error: float = 0.05,
) -> IdentificationResult:
    """On-board re-identification on a recorded window of normal driving: what a series vehicle
    has (the T_mot estimate or T_ref, w1, the CAN w2), no T_load (a constant per segment is
    estimated). Estimates C and the backlash, and J2 where the window pins it down: when J2's
    relative standard error exceeds ``max_rel_std_error`` it is held at the nominal value and
    the fit is repeated without it (the reason says so)."""
    full = identify(rec, nominal, sensors, timing, estimate=DEFAULT_ESTIMATE, horizon_s=horizon_s,
                    load="unknown", max_rel_std_error=max_rel_std_error)
    j2_rel = full.std_errors["J2_kgm2"] / full.params["J2_kgm2"]
    if full.identifiable or j2_rel <= max_rel_std_error:
        return full
    part = identify(rec, nominal, sensors, timing, estimate=("stiffness_Nm_per_rad", "backlash_half_width_rad"),
                    horizon_s=horizon_s, load="unknown", max_rel_std_error=max_rel_std_error)
    note = f"J2 held at the nominal value (relative standard error {j2_rel:.1%} in this window)"
    return replace(part, reason=f"{part.reason}; {note}", elapsed_s=full.elapsed_s + part.elapsed_s)


def design_prbs(nominal: PlantConfig, ts: float, duration_s: float = 20.0, level_Nm: float | None = None,
                offset_Nm: float | None = None, frequency_margin: float = 2.0, seed: int = 0) -> DriveConfig:
    """A PRBS test drive for identification (the seed's experiment): the register clock is fast
    enough that the spectrum stays within 3 dB up to ``frequency_margin`` times the guessed first
    mode (a PRBS of clock f_c is flat to within 3 dB up to about 0.44 f_c), the register long enough
    that the sequence does not repeat within the drive, and the level crosses zero torque (the
    offset is a quarter of the level) so that the backlash is traversed in both directions.
    ``level_Nm`` defaults to the torque that twists the shaft by five backlash widths (near the
    lightly damped mode a PRBS is amplified many times: keep it small)."""
    f_max = frequency_margin * first_mode_hz(nominal)
    clock = max(1, int(0.44 / (f_max * ts)))
    n_clocks = duration_s / (clock * ts)
    reg = min(20, max(3, math.ceil(math.log2(n_clocks + 1))))
    if level_Nm is None:
        level_Nm = max(1.0, 5.0 * 2.0 * nominal.backlash_half_width_rad * nominal.stiffness_Nm_per_rad)
    if offset_Nm is None:
        offset_Nm = 0.25 * level_Nm
    return DriveConfig(
        duration_s=duration_s,
        driver=PRBSProfile(offset_Nm=offset_Nm, level_Nm=level_Nm, clock_period_samples=clock, register_length=reg),
        seed=seed,
    )
