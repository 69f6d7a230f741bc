"""The operator-controller module: the three layers on one clock.

- controller: the real-time layer in the compiled loop, every tick;
- reflective: the monitor and the supervisor every ``period_ticks``; their actions become
  parameter swaps at the tick boundary;
- cognitive: asynchronous jobs. When the supervisor asks for a re-identification, the
  cognitive layer records a window of the signals a vehicle has (from the request on), then
  identifies and re-designs on it. In simulation the job's compute time is not charged to
  simulated time; its result is proposed to the supervisor ``latency_ticks`` after the window
  is complete (the decision latency), with the identified model as the gate's analysis.

Extension points (protocols, nothing to edit in the package): a :class:`CognitiveLayer`
(what answers a re-identification request), a :data:`DesignMethod` (how a parameter set is
designed for a model; :func:`design_method` resolves built-in names and ``module:function``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
from scipy.signal import sosfilt, sosfilt_zi

from cognitive import design as ds
from cognitive.blas import single_threaded
from controller import rt
from controller.params import Envelope, ParameterSet
from ocm import loop as lp
from reflective.gate import Analysis, Candidate
from reflective.monitor import (MonitorConfig, innovations, monitor_init, monitor_restart, monitor_retune, monitor_step,
                                reset_baseline)
from reflective.supervisor import Observe, Propose, RequestReidentification, Supervisor, Swap, Mode
from sim.config import DriveConfig, PlantConfig, SensorConfig, TimingConfig
from sim.plant import effective_J2

__all__ = ["OCM", "ParetoDesign", "CognitiveLayer", "JobResult", "Job", "Reidentify", "DesignMethod", "design_method", "DESIGN_METHODS",
           "identified_plant", "run_layers", "WINDOW_SIGNALS", "LayersState"]  # fmt: skip

#: signals a cognitive job gets for its window (what the vehicle has, no true states)
WINDOW_SIGNALS = ("T_ref_Nm", "T_mot_est_Nm", "w1_meas_rad_s", "w2_meas_rad_s", "w2_valid")

#: (nominal model, sample time, CAN delay, envelope) -> (parameter set, design report)
DesignMethod = Callable[[ds.NominalPlant, float, int, Envelope], tuple[ParameterSet, ds.DesignReport]]


def _convex(nominal, ts, N, envelope):
    ps, rep, _ = ds.design_convex(nominal, ts, N, envelope=envelope)
    return ps, rep


def _evolution(nominal, ts, N, envelope):
    return ds.design_parameter_set(nominal, ts, N, envelope=envelope)


def _best(nominal, ts, N, envelope):
    ps, rep, _ = ds.design_best(nominal, ts, N, envelope=envelope)
    return ps, rep


class ParetoDesign:
    """The design method ``pareto``: convex designs over a grid of modulus margins and reference
    dampings (:func:`cognitive.pareto.design_pareto`), their objectives, the Pareto front and
    the design ``target`` picks. The last :class:`cognitive.pareto.ParetoSet` is kept for the
    report."""

    def __init__(self, target=None, margins=(0.45, 0.6), zeta_refs=(0.7, 1.4), objectives=None):
        from cognitive.pareto import TargetVector

        self.target = target or TargetVector()
        self.margins, self.zeta_refs = margins, zeta_refs
        self.objectives = dict(objectives or {})  # name -> (function, weight): user objectives
        self.last = None

    def __call__(self, nominal, ts, N, envelope):
        from cognitive.pareto import design_pareto

        self.last = design_pareto(nominal, ts, N, target=self.target, margins=self.margins, zeta_refs=self.zeta_refs,
                                  envelope=envelope, objectives=self.objectives)  # fmt: skip
        ps = self.last.best
        return ps, ds.design_report(ps, ds.with_corners(nominal))


#: built-in design methods by name ("pareto" with the default target vector)
DESIGN_METHODS: dict[str, DesignMethod] = {"convex": _convex, "evolution": _evolution, "best": _best,
                                           "pareto": ParetoDesign()}  # fmt: skip


def design_method(name: str, target=None, objectives=None) -> DesignMethod:
    """A built-in method (:data:`DESIGN_METHODS`; ``pareto`` picks with ``target``, a
    :class:`cognitive.pareto.TargetVector`, and the extra ``objectives``, name -> (function,
    weight), see :mod:`ocm.plugins`) or ``package.module:function`` with the signature of
    :data:`DesignMethod`."""
    from ocm.plugins import load_callable

    if name == "pareto":
        return ParetoDesign(target, objectives=objectives)
    if name in DESIGN_METHODS:
        return DESIGN_METHODS[name]
    if ":" not in name:
        raise ValueError(f"design method must be one of {sorted(DESIGN_METHODS)} or 'module:function', got {name!r}")
    return load_callable(name, "design method")


def identified_plant(base: PlantConfig, params: dict) -> PlantConfig:
    """``base`` (the model believed: its load, the vehicle data) with identified parameters.
    Identification estimates the effective wheel-side inertia (the vehicle included); with a
    road load lumped into J2 the wheel-side part is that less the vehicle's inertia. When the
    estimate is below the vehicle's inertia (it contradicts the vehicle data), the load-free
    open-loop model of the identification is returned, J2 as estimated."""
    from cognitive.identify import open_loop_model

    upd = {k: v for k, v in params.items() if k in PlantConfig.model_fields}
    if "motor_bandwidth_hz" in params:
        upd["motor"] = base.motor.model_copy(update={"bandwidth_hz": params["motor_bandwidth_hz"]})
    if "J2_kgm2" in upd:
        lumped = effective_J2(base) - base.J2_kgm2  # the vehicle's part
        wheel = upd["J2_kgm2"] - lumped
        if wheel <= 0.0:
            return open_loop_model(base).model_copy(update=upd)
        upd["J2_kgm2"] = wheel
    return base.model_copy(update=upd)


@dataclass(frozen=True)
class JobResult:
    """What a cognitive job returns: a candidate (None: nothing to propose, ``info`` says why),
    the analysis the gate should validate it with (the identified model), the first mode the
    monitor should watch with the candidate active, and the job's record for the report."""

    candidate: Candidate | None
    analysis: Analysis | None = None
    f0_hz: float = math.nan
    info: dict = field(default_factory=dict)
    parameter_set: ParameterSet | None = None
    report: object = None
    accept_model: bool = False  # nothing to propose, the model is known: the monitor learns its baselines again


class CognitiveLayer(Protocol):
    """Answers re-identification requests: records ``window_ticks`` of :data:`WINDOW_SIGNALS`
    after a request, then :meth:`job` computes; the result is proposed ``latency_ticks`` later."""

    window_ticks: int
    latency_ticks: int

    def job(self, tick: int, window: dict[str, np.ndarray], active: ParameterSet) -> JobResult: ...


@dataclass(frozen=True)
class Job:
    """One cognitive job as it went: requested, window recorded from ``start`` to ``done``,
    proposed at ``proposed`` (-1: nothing proposed)."""

    reason: str
    requested: int
    start: int
    done: int = -1
    proposed: int = -1
    candidate_id: str = ""
    info: dict = field(default_factory=dict)


class Reidentify:
    """The default cognitive layer: on-board identification (:func:`cognitive.identify.identify_window`)
    of J2, the stiffness and the backlash from the window, started from the last identified
    model (first: ``nominal``); a re-design with ``design`` on the identified model; the gate's
    analysis (:class:`ocm.supervised.ModelAnalysis`) on it. Nothing is proposed when the
    window does not identify the model (no zero crossing, too little excitation), when the
    identified model is within ``min_change`` (relative, per parameter) of the active set's
    design model (the drive train did not drift), or when no re-design beats the active set on
    the identified model (:meth:`score`, :meth:`choose`: the settling after a tip-in on the
    nonlinear model with backlash, at a modulus margin and no worse at zero crossings): then the
    model is accepted and the monitor learns its baselines again. The re-designs: the active
    controller improved by the convex iteration started from it (a local method keeps what it
    has), and, when the active set does not hold its modulus margin on the identified model,
    also ``design`` from scratch."""

    def __init__(self, nominal: PlantConfig, sensors: SensorConfig, timing: TimingConfig, design: DesignMethod,
                 envelope: Envelope, *, window_s: float = 10.0, latency_s: float = 0.5, min_change: float = 0.05,
                 spread: float = 0.3, min_margin: float = 0.45, min_improvement: float = 0.1,
                 max_stationary: float = 1e-3):  # fmt: skip
        self.model, self.sensors, self.timing = nominal, sensors, timing
        self.design, self.envelope, self.min_change, self.spread = design, envelope, min_change, spread
        self.min_margin, self.min_improvement, self.max_stationary = min_margin, min_improvement, max_stationary
        self.window_ticks = max(1, int(round(window_s / timing.sample_time_s)))
        self.latency_ticks = max(0, int(round(latency_s / timing.sample_time_s)))
        self.designs: dict[str, tuple[ParameterSet, object, PlantConfig]] = {}

    def score(self, ps: ParameterSet, rep, model: PlantConfig, f0_hz: float) -> dict:
        """A set on the identified model: the linear loop's modulus margin and drive-train
        damping, and on the nonlinear model with backlash the settling time after a clean tip-in
        and the largest oscillation after a zero crossing of the torque, relative to no control."""
        from ocm.paper import crossing_growth, tip_in_drive, with_and_without
        from sim.config import DriveConfig, StepsProfile

        drive = tip_in_drive()
        _, on_t, k = with_and_without(model, self.sensors, self.timing, drive, ps, f0_hz=f0_hz)
        rise = _rise_time(on_t["T_gear_Nm"], drive.driver.points[1][0], self.timing.sample_time_s)
        zc = DriveConfig(duration_s=3.0, driver=StepsProfile(points=[(0.0, 50.0), (1.0, -40.0), (2.0, 50.0)], ramp_s=0.04))
        off, on, _ = with_and_without(model, self.sensors, self.timing, zc, ps, f0_hz=f0_hz)
        g = crossing_growth(off, on, self.timing.sample_time_s, f0_hz, window_s=min(0.9, 3.0 / f0_hz))
        return {"modulus_margin": rep.modulus_margin[0], "damping_ratio": rep.drive_train_damping[0],
                "tip_in_settling_time_s": k["settling_time_s"], "crossing_growth": float(g.max()) if g.size else math.nan,
                "stationary_torque_change": k["stationary_torque_change"], "rise_time_s": rise}

    @staticmethod
    def _complete(v: dict) -> bool:
        return all(math.isfinite(v[k]) for k in ("modulus_margin", "tip_in_settling_time_s", "crossing_growth",
                                                 "stationary_torque_change", "rise_time_s"))

    def healthy(self, score: dict) -> bool:
        """A set's :meth:`score` on the identified model holds the modulus margin ``min_margin``."""
        return self._complete(score) and score["modulus_margin"] >= self.min_margin

    def choose(self, scores: dict[str, dict]) -> str | None:
        """The option with the shortest tip-in settling among those with the modulus margin
        ``min_margin`` and a stationary torque change (the mean T_ctrl over the steady drive
        after the tip-in, relative to the demand: a slow tail holds the driver back) within
        ``max_stationary`` or 1.5 times the active set's. While the active set holds the margin
        (it is healthy), also no more oscillation at zero crossings than it (10 % slack) and a
        rise time of the shaft torque after the tip-in at most 1.25 times its own (damping must
        not cost the response to the driver), and it stays unless the best beats its settling
        by ``min_improvement`` (relative). None: no option qualifies."""
        ok = self._complete
        act = scores.get("active")
        healthy = act is not None and self.healthy(act)
        # while the active set is healthy, an option must not be worse than it at zero crossings
        # (10 % slack) or in its response to the driver (the rise time of the shaft torque after
        # the tip-in, 25 %): damping must not cost drivability. An active set out of its margin
        # is replaced by the best option that holds the margin, slower or not.
        cross_cap = 1.1 * act["crossing_growth"] + 0.02 if healthy else math.inf
        rise_cap = 1.25 * act["rise_time_s"] + 0.02 if healthy else math.inf
        # a slow tail of G_c holds the driver's torque back for seconds
        stat_cap = max(self.max_stationary, 1.5 * abs(act["stationary_torque_change"])) if act is not None and ok(act) \
            else self.max_stationary  # fmt: skip
        feas = {n: v for n, v in scores.items() if ok(v) and v["modulus_margin"] >= self.min_margin
                and v["crossing_growth"] <= cross_cap and abs(v["stationary_torque_change"]) <= stat_cap
                and v["rise_time_s"] <= rise_cap}  # fmt: skip
        if not feas:
            return None
        best = min(feas, key=lambda n: (feas[n]["tip_in_settling_time_s"], n != "active"))
        if "active" in feas and best != "active":
            if feas[best]["tip_in_settling_time_s"] > (1.0 - self.min_improvement) * feas["active"]["tip_in_settling_time_s"]:
                return "active"
        return best

    @single_threaded
    def job(self, tick: int, window: dict[str, np.ndarray], active: ParameterSet) -> JobResult:
        from cognitive.identify import IdentificationError, Record, identify_window
        from ocm.supervised import ModelAnalysis

        ts = self.timing.sample_time_s
        cols = {"t_s": np.arange(window["w1_meas_rad_s"].size) * ts, "T_mot_Nm": window["T_mot_est_Nm"],
                "w1_rad_s": window["w1_meas_rad_s"], "w2_rad_s": window["w2_meas_rad_s"], "w2_valid": window["w2_valid"]}  # fmt: skip
        try:
            res = identify_window(Record.from_columns(cols, ts, "T_mot"), self.model, self.sensors, self.timing)
        except IdentificationError as e:
            return JobResult(None, info={"outcome": "no identification", "reason": str(e)})
        info = {"identified": res.params, "std_errors": res.std_errors, "confidence": res.confidence,
                "identifiable": res.identifiable, "reason": res.reason, "elapsed_s": res.elapsed_s}  # fmt: skip
        if not res.identifiable:
            return JobResult(None, info=info | {"outcome": "not identifiable"})
        model = identified_plant(self.model, res.params)
        before = self.designs.get(active.id, (None, None, self.model))[2]
        was, now = ds.NominalPlant.from_plant(before), ds.NominalPlant.from_plant(model)
        pairs = {"J2_kgm2": (was.J2_kgm2, now.J2_kgm2), "stiffness_Nm_per_rad": (was.stiffness_Nm_per_rad, now.stiffness_Nm_per_rad),
                 "backlash_half_width_rad": (was.backlash_half_width_rad, now.backlash_half_width_rad)}  # fmt: skip
        change = {k: abs(b / a - 1.0) for k, (a, b) in pairs.items() if k in res.params and a > 0}
        info["relative_change"] = change
        if change and max(change.values()) < self.min_change:
            self.model = model
            return JobResult(None, info=info | {"outcome": f"no drift (all changes < {self.min_change:.0%})"},
                             accept_model=True)
        nominal = ds.NominalPlant.from_plant(model)
        N = self.sensors.w2_delay_samples
        self.model = model
        plants = ds.with_corners(nominal, self.spread, "identified")
        options = {}
        if active.id != "off":
            ps_s, rep_s, _ = ds.design_convex(nominal, ts, N, start=active.controller, zeta_ref=1.0, envelope=self.envelope)
            options["from_active"] = (ps_s, rep_s)
            options["active"] = (active, ds.design_report(active, plants))
        scores = {name: self.score(ps_, rep_, model, nominal.f0_hz) for name, (ps_, rep_) in options.items()}
        if "active" not in scores or not self.healthy(scores["active"]):
            # a design from scratch only when the active set is out of its margin on the identified
            # model: while it holds it, improving it locally is enough (and a fresh design costs seconds)
            options["design"] = self.design(nominal, ts, N, self.envelope)
            scores["design"] = self.score(*options["design"], model, nominal.f0_hz)
        scores = {n: scores[n] for n in ("design", "from_active", "active") if n in scores}
        info["options"] = scores
        name = self.choose(scores)
        if name == "active" or name is None:
            return JobResult(None, info=info | {"outcome": "the active set stays: no re-design does better on the "
                                                "identified model"}, accept_model=True)  # fmt: skip
        ps, rep = options[name]
        info |= {"chosen": name, "design_damping_ratio": rep.drive_train_damping[0],
                 "design_modulus_margin": rep.modulus_margin[0]}  # fmt: skip
        self.designs[ps.id] = (ps, rep, model)
        analysis = ModelAnalysis(nominal, model, self.sensors, self.timing, spread=self.spread)
        return JobResult(Candidate.from_parameter_set(ps), analysis, nominal.f0_hz, info | {"outcome": "proposed"}, ps, rep)


RECORD = ("T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm", "w1_rad_s",
          "w2_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "w1_meas_rad_s", "w1_innovation_rad_s")  # fmt: skip
_RT_IN = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_driver_Nm")


@dataclass(frozen=True)
class OCM:
    """The operator-controller module of one vehicle: the ``initial`` set (designed and
    validated offline), the ``supervisor`` (its configuration and gate analysis), the
    ``monitor``'s configuration, the ``cognitive`` layer (None: no re-identification, the
    ``fixed`` mode), the supervisor's period in ticks. :meth:`run` drives it over a drive on the
    compiled loop (:func:`run_layers`); a fresh run starts from the same state every time."""

    initial: ParameterSet
    supervisor: Supervisor
    monitor: MonitorConfig
    cognitive: CognitiveLayer | None = None
    period_ticks: int = 10

    def run(self, plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, drive: DriveConfig, *,
            injections=(), plant_changes=(), seed: int = 0, enabled: bool = True, progress=None, start=None):  # fmt: skip
        """The drive with the OCM in the loop; returns :class:`ocm.supervised.SupervisedRun`.
        ``start``: the ``end`` of the vehicle's previous drive (:class:`LayersState`)."""
        return run_layers(plant, sensors, timing, drive, self.initial, self.supervisor, self.monitor,
                          injections=injections, period_ticks=self.period_ticks, seed=seed, enabled=enabled,
                          plant_changes=plant_changes, cognitive=self.cognitive, progress=progress, start=start)  # fmt: skip


def loop_params_observer(loop: lp.ClosedLoop, slot: int) -> tuple[float, float]:
    """(stiffness, backlash half width) of the observer model in a slot of vehicle 0."""
    from controller.rt import C_, PHIB

    rec = lp.lane_values_params(loop, "rt1" if slot else "rt0")[0]
    return float(rec[C_]), float(rec[PHIB])


def _equivalent_twist(dphi: float, C_a: float, phib_a: float, C_c: float, phib_c: float) -> float:
    """The twist at which a model (C_c, phib_c) has the gear torque that (C_a, phib_a) has at
    ``dphi``; in the gap, the same relative position in it."""
    T = C_a * (dphi - min(max(dphi, -phib_a), phib_a))
    if T > 0.0:
        return T / C_c + phib_c
    if T < 0.0:
        return T / C_c - phib_c
    return dphi / phib_a * phib_c if phib_a > 0.0 else 0.0


def _rise_time(T_gear: np.ndarray, t_step_s: float, ts: float, level: float = 0.9) -> float:
    """From the step at ``t_step_s`` until the shaft torque first reaches ``level`` of its final
    value (the mean over the last 0.5 s); NaN if it never does."""
    T = np.asarray(T_gear, dtype=float)
    k0 = int(round(t_step_s / ts))
    final = float(np.mean(T[-max(1, int(round(0.5 / ts))) :]))
    before = float(T[max(0, k0 - 1)])
    target = before + level * (final - before)
    seg = T[k0:]
    hit = np.flatnonzero(seg >= target) if final >= before else np.flatnonzero(seg <= target)
    return float(hit[0] * ts) if hit.size else math.nan


def _last_levels(sig: dict | None) -> tuple[float, float]:
    """(w1, T_driver) at the end of a period: the levels a retuned monitor's filters start at."""
    if sig is None:
        return 0.0, 0.0
    return float(np.nan_to_num(sig["w1_meas_rad_s"][-1])), float(np.nan_to_num(sig["T_driver_Nm"][-1]))


def _warm_replay(loop: lp.ClosedLoop, state: lp.LoopState, ps: ParameterSet):
    """A per-tick real-time layer with ``ps`` whose observer starts from the state (and the
    delay ring) of the loop's active observer at this tick boundary: the shadow run."""
    layer = rt.make_realtime(ps)
    st = rt.initial_rt_state(layer)
    x = lp.lane_values(loop, state, "rtx")[0]
    a = int(x[rt.RT_XFADE_STATE.index("active")])
    slot = lp.lane_values(loop, state, "rt1" if a else "rt0")[0]
    st.S[: rt.NRS] = slot
    # the shaft twist re-expressed so that the candidate's model gives the same gear torque
    # estimate (its stiffness and backlash may differ: a copied twist would start it off by
    # their ratio)
    a_obs = loop_params_observer(loop, a)
    j = rt.RT_SLOT_STATE.index("dphih")
    st.S[j] = _equivalent_twist(float(slot[j]), *a_obs, ps.observer.stiffness_Nm_per_rad, ps.observer.backlash_half_width_rad)
    n = max(int(loop.ints[lp.I_NOBS]), 1)
    st.R[:n] = state.CR.reshape(-1, 2, n, loop.W)[0, a, :, 0]
    st.k = state.k
    return layer, st


@dataclass(frozen=True)
class LayersState:
    """What carries over from one drive of a vehicle to its next (the epochs of a life): the
    supervisor (with the analysis of the last job) and its state, the monitor's configuration
    and state (baselines kept; its filters restart with the drive), the first modes of the
    sets, proposals scheduled, a cognitive job waiting for its window (it records again from
    the next drive's start), the monitor's band state, and the ticks driven so far (the
    supervisor's clock runs on over the life)."""

    supervisor: Supervisor
    sst: object
    monitor: MonitorConfig  # the base configuration (the active set's band)
    monitor_now: MonitorConfig  # as it is (a band widened for a candidate)
    mst: object
    f0_of: dict
    pending: tuple = ()
    job: Job | None = None
    widened: bool = False
    recentre: tuple | None = None
    tick: int = 0


def run_layers(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    initial: ParameterSet,
    supervisor: Supervisor,
    monitor: MonitorConfig,
    injections=(),
    *,
    period_ticks: int = 10,
    seed: int = 0,
    enabled: bool = True,
    plant_changes=(),
    cognitive: CognitiveLayer | None = None,
    progress=None,
    start: LayersState | None = None,
):
    """The three layers on one clock over ``drive``; returns :class:`ocm.supervised.SupervisedRun`.

    The compiled loop runs ``period_ticks`` at a time; then the monitor and the supervisor see
    the period, and the supervisor's actions become swaps at the tick boundary (a running
    cross-fade is stopped first for a fallback). In SHADOW the candidate's observer is replayed
    per tick on the period's live signals, from the live observer's state, and its innovation
    compared with the active one's. ``injections``: :class:`ocm.supervised.Injection` (faults
    and candidates at given times). ``plant_changes``: (time_s, PlantConfig) pairs, the
    simulated truth from the first period boundary at or after then (a drift; the controller
    is not told). ``cognitive``: a :class:`CognitiveLayer` that answers re-identification
    requests with candidates. ``enabled=False``: the supervisor starts OFF (damping off).
    ``progress``: a callable taking the number of ticks advanced (a tqdm bar's ``update``).
    ``start``: the layers as the vehicle's last drive left them (:class:`LayersState`, the
    run's ``end``); the drive starts at rest with the active set of then (``initial``,
    ``supervisor`` and ``monitor`` are not used), and the supervisor's ticks continue from
    ``start.tick`` (the run's transitions and jobs are on that clock)."""
    from ocm.supervised import FAULTS, SupervisedRun

    if period_ticks < 1:
        raise ValueError(f"period_ticks must be >= 1, got {period_ticks}")
    ts = timing.sample_time_s
    if start is None:
        sst = supervisor.initial(initial, enabled)
        tick0, mcfg, mst, f0_of = 0, monitor, monitor_init(monitor), {initial.id: monitor.f0_hz}
        job, widened, recentre, pending = None, False, None, []
    else:
        supervisor, sst, tick0, monitor, mcfg = start.supervisor, start.sst, start.tick, start.monitor, start.monitor_now
        mst = monitor_restart(start.mst, 0.0, 0.0)  # a drive starts at rest, like a fresh monitor
        f0_of, job, widened, recentre = dict(start.f0_of), start.job, start.widened, start.recentre
        pending = list(start.pending)
    n_log = len(sst.log)  # this drive's transitions are the log's from here
    first = initial
    if start is not None:  # the set in the loop: the active one, or the one a cross-fade was fading in
        fading = sst.mode == Mode.CROSSFADE and sst.candidate is not None  # (it is complete when the drive starts)
        first = sst.candidate if fading else sst.active
    loop = lp.make_closed_loop(plant, sensors, timing, drive, first, seed=seed,
                               observer_delay_samples=initial.observer.delay_samples)  # fmt: skip
    state = lp.initial_state(loop)
    if start is None and not enabled:
        loop, state = lp.swap_parameters(loop, state, sst.active)
    dynamic = supervisor.dynamic if supervisor.analysis is not None else True  # for the jobs' analyses
    # proposals on the supervisor's clock: injections at the drive's times, jobs' results
    props = sorted((tick0 + int(round(j.time_s / ts)), i, j.candidate) for i, j in enumerate(injections)
                   if j.candidate is not None)  # fmt: skip
    props = sorted([(k, i, c, None) for k, i, c in props] + pending, key=lambda x: x[:2])  # (tick, order, candidate, job result)
    faults = sorted((int(round(j.time_s / ts)), int(round((j.time_s + j.duration_s) / ts)), j.fault, j.value)
                    for j in injections if j.fault is not None)  # fmt: skip
    changes = sorted(((int(round(t / ts)), i, p) for i, (t, p) in enumerate(plant_changes)), key=lambda x: x[:2])
    parts: dict[str, list] = {k: [] for k in RECORD}
    active_ids, reid, jobs = [], [], []
    # job: the job recording its window or waiting for its latency
    window: dict[str, list] = {n: [] for n in WINDOW_SIGNALS} if job is not None else {}
    shadow = None  # the candidate's replayed real-time layer and its state
    # recentre: (set id, its first mode, tick): re-centre the monitor on the set's mode
    # widened: the monitor's band holds the active and the candidate's modes
    on: dict[str, tuple[int, int]] = {}
    last_sig = None
    n_total = loop.n_ticks
    while state.k < n_total:
        k = state.k
        while changes and changes[0][0] <= k:
            loop = lp.set_plant(loop, changes.pop(0)[2], timing)
        # faults start and end at the period boundary
        for a, b, name, value in faults:
            sensor, kind = FAULTS[name]
            if a <= k < b and name not in on:
                v = value
                if kind == "stuck" and last_sig is not None:
                    v = float({"w1": last_sig["w1_meas_rad_s"], "w2": last_sig["w2_meas_rad_s"],
                               "T_mot": last_sig["T_mot_est_Nm"]}[sensor][-1])  # fmt: skip
                    v = v if math.isfinite(v) else 0.0
                loop = lp.inject_sensor_fault(loop, sensor, kind, v)
                on[name] = (a, b)
            elif name in on and k >= b and on[name] == (a, b):
                loop = lp.inject_sensor_fault(loop, sensor, None)
                del on[name]
        while props and props[0][0] <= tick0 + k:
            _, _, cand, jr = props.pop(0)
            if jr is not None and jr.analysis is not None:  # validate with the model the job identified
                supervisor = Supervisor(supervisor.cfg, jr.analysis, dynamic)
                f0_of[cand.id] = jr.f0_hz
            sst, _ = supervisor.handle(sst, Propose(tick0 + k, cand))
            f_c = f0_of.get(cand.id, math.nan)
            if sst.mode == Mode.CANDIDATE_VALIDATION and sst.candidate_raw.id == cand.id and f_c == f_c and \
                    abs(f_c / mcfg.f0_hz - 1.0) > 0.05:  # fmt: skip
                # the candidate is for a moved mode: watch a band holding both, from now on, so
                # that the rollback compares the sets' oscillation in the same band
                lo, hi = min(f_c, mcfg.f0_hz), max(f_c, mcfg.f0_hz)
                mcfg = dataclasses.replace(mcfg, f0_hz=math.sqrt(lo * hi), band_ratio=monitor.band_ratio * math.sqrt(hi / lo))
                mst = monitor_retune(mcfg, mst, *_last_levels(last_sig))
                widened = True
        m = min(period_ticks, n_total - k)
        state, rec = lp.advance(loop, state, m, record=RECORD)
        g = tick0 + state.k  # the supervisor's clock
        sig = {name: rec[name][:, 0] for name in RECORD}  # fresh arrays of this call, one vehicle
        for name in RECORD:
            parts[name].append(sig[name])
        last_sig = sig
        if progress is not None:
            progress(m)
        # the cognitive job: record its window, compute, schedule the proposal
        if job is not None and job.done < 0:
            for name in WINDOW_SIGNALS:
                window[name].append(sig[name])
            if sum(a.size for a in window["w1_meas_rad_s"]) >= cognitive.window_ticks:
                jr = cognitive.job(g, {n: np.concatenate(v) for n, v in window.items()}, sst.active)
                job = dataclasses.replace(job, done=g, info=jr.info)
                if jr.candidate is not None:
                    at = g + cognitive.latency_ticks
                    props.append((at, len(injections) + len(jobs), jr.candidate, jr))
                    props.sort(key=lambda x: x[:2])
                    job = dataclasses.replace(job, proposed=at, candidate_id=jr.candidate.id)
                jobs.append(job)
                job = None
                if jr.accept_model:
                    mst = reset_baseline(mst)
        cnt = {name: float(v[0]) for name, v in lp.rt_counters(loop, state).items()}
        mst, obs = monitor_step(mcfg, mst, sig, cnt)
        if sst.mode == Mode.SHADOW and sst.candidate is not None:
            # both observers' w1 innovations over the band of the monitor's drift check
            # (f0/2 .. 2 f0: the load estimate's slow error and the encoder noise left out)
            U = np.column_stack([sig[c] for c in _RT_IN])
            if shadow is None:  # the candidate's observer, started from the live one's state
                zi = sosfilt_zi(mst.sos_wide) * 0.0
                shadow = (*_warm_replay(loop, state, sst.candidate), zi, zi.copy(), sst.candidate.id)
            layer, rst, zi_a, zi_c, sid = shadow
            e_c = innovations(layer, rst, U)
            e_a = sig["w1_innovation_rad_s"]
            ya, zi_a = sosfilt(mst.sos_wide, np.where(np.isfinite(e_a), e_a, 0.0), zi=zi_a)
            yc, zi_c = sosfilt(mst.sos_wide, np.where(np.isfinite(e_c), e_c, 0.0), zi=zi_c)
            shadow = (layer, rst, zi_a, zi_c, sid)
            rms_c = float(np.sqrt(np.mean(yc * yc))) if np.isfinite(e_c).all() else math.nan
            obs = dataclasses.replace(obs, innovation_active=float(np.sqrt(np.mean(ya * ya))),
                                      innovation_candidate=rms_c)  # fmt: skip
        else:
            shadow = None
        sst, actions = supervisor.handle(sst, Observe(g, obs))
        for act in actions:
            if isinstance(act, Swap):
                if lp.crossfade_running(loop, state)[0]:
                    state = lp.abort_crossfade(loop, state)
                loop, state = lp.swap_parameters(loop, state, act.ps, crossfade_s=act.crossfade_ticks * ts)
                if shadow is not None and act.crossfade_ticks > 0 and shadow[4] == act.ps.id:
                    # the incoming set starts where its shadow run is: its observer has followed the
                    # live signals with its own model (the outgoing set's state would start it off)
                    rst = shadow[1]
                    state = lp.start_fading_slot(loop, state, rst.S[: rt.NRS], rst.R[: max(int(loop.ints[lp.I_NOBS]), 1)])
                if act.reason.startswith(("switch", "rollback", "recovered")):
                    mst = reset_baseline(mst)
                    # the monitor moves to the new set's mode once the set has proved itself
                    # (the rollback check compares gains in the band the previous set was judged in)
                    f0 = f0_of.get(act.ps.id, mcfg.f0_hz)
                    c = supervisor.cfg
                    recentre = (act.ps.id, f0, g + c.crossfade_ticks + c.rollback_settle_ticks
                                + c.rollback_window_ticks) if act.reason.startswith("switch") and widened else None
            elif isinstance(act, RequestReidentification):
                reid.append(g)
                if cognitive is not None and job is None and not any(p[3] is not None for p in props):
                    job = Job(act.reason, g, g)
                    window = {n: [] for n in WINDOW_SIGNALS}
        if recentre is not None and g > recentre[2]:
            if sst.active.id == recentre[0] and sst.mode == Mode.NOMINAL:
                mcfg = dataclasses.replace(mcfg, f0_hz=recentre[1], band_ratio=monitor.band_ratio)
                mst = monitor_retune(mcfg, mst, *_last_levels(sig))
            recentre = None
            widened = False
        if widened and recentre is None and sst.mode in (Mode.NOMINAL, Mode.DEGRADED, Mode.FALLBACK):
            # the candidate is gone (rejected, rolled back, a fault): back to the active set's band
            mcfg = dataclasses.replace(mcfg, f0_hz=f0_of.get(sst.active.id, monitor.f0_hz), band_ratio=monitor.band_ratio)
            mst = monitor_retune(mcfg, mst, *_last_levels(sig))
            widened = False
        active_ids.append(sst.active.id)
    signals = {name: np.concatenate(v) for name, v in parts.items()}
    t = np.arange(signals["T_ref_Nm"].size) * ts
    cnt = {name: float(v[0]) for name, v in lp.rt_counters(loop, state).items()}
    end = LayersState(supervisor, sst, monitor, mcfg, mst, f0_of, tuple(props), job, widened, recentre, tick0 + state.k)
    return SupervisedRun(sst.log[n_log:], signals, t, sst.mode, tuple(active_ids), period_ticks, cnt, sst.rejected,
                         sst.validated, tuple(reid), tuple((f[2], f[0], f[1]) for f in faults), sst.ignored,
                         tuple(jobs) + ((job,) if job is not None else ()), end)  # fmt: skip
