"""The cognitive layer: what answers the supervisor's re-identification requests.

A job is a pure step, ``job(state, tick, window, active) -> (state, JobResult)``: the layer
itself is configuration, its state a value (held in :class:`ocm.layers.records.LayersState`
between drives, so a life checkpoints values). In simulation the job's compute time is not
charged to simulated time; its result is proposed to the supervisor ``latency_ticks`` after
the window is complete (the decision latency), with the identified model as the gate's
analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cognitive import design as ds
from cognitive.blas import single_threaded
from cognitive.identify import IdentificationError, Record, identify_window, open_loop_model
from controller.params import Envelope, ParameterSet
from ocm.evaluate.paper import crossing_growth, tip_in_drive, with_and_without
from ocm.layers.analysis import ModelAnalysis
from ocm.layers.methods import DesignMethod, finish_design
from ocm.layers.records import JobResult
from reflective.gate import Candidate
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig
from sim.plant import effective_J2

__all__ = ["CognitiveLayer", "ReidentifyState", "Reidentify", "identified_plant", "rise_time"]


class CognitiveLayer(Protocol):
    """Answers re-identification requests: records ``window_ticks`` of
    :data:`ocm.store.columns.WINDOW_SIGNALS` after a request, then :meth:`job` computes; the
    result is proposed ``latency_ticks`` later. The layer holds no state of its own: its state
    is the value :meth:`initial_state` makes and :meth:`job` returns."""

    window_ticks: int
    latency_ticks: int

    def initial_state(self) -> object: ...

    def job(self, state: object, tick: int, window: dict[str, np.ndarray],
            active: ParameterSet) -> tuple[object, JobResult]: ...  # fmt: skip


def identified_plant(base: PlantConfig, params: dict) -> PlantConfig:
    """``base`` (the model believed: its load, the vehicle data) with identified parameters.
    Identification estimates the effective wheel-side inertia (the vehicle included); with a
    road load lumped into J2 the wheel-side part is that less the vehicle's inertia. When the
    estimate is below the vehicle's inertia (it contradicts the vehicle data), the load-free
    open-loop model of the identification is returned, J2 as estimated."""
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


def rise_time(T_gear: np.ndarray, t_step_s: float, ts: float, level: float = 0.9) -> float:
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


@dataclass(frozen=True)
class ReidentifyState:
    """What :class:`Reidentify` knows between jobs: the last identified model (first: the design
    model) and, per set it designed or was given, (the set, its design report, the model it is
    for). A value: a job returns a new one."""

    model: PlantConfig
    designs: dict = field(default_factory=dict)  # set id -> (ParameterSet, DesignReport, PlantConfig)

    def with_model(self, model: PlantConfig) -> "ReidentifyState":
        return ReidentifyState(model, self.designs)

    def with_design(self, ps: ParameterSet, rep, model: PlantConfig) -> "ReidentifyState":
        return ReidentifyState(model, {**self.designs, ps.id: (ps, rep, model)})


class Reidentify:
    """The default cognitive layer: on-board identification (:func:`cognitive.identify.identify_window`)
    of J2, the stiffness and the backlash from the window, started from the last identified
    model (first: ``nominal``); a re-design with ``design`` on the identified model; the gate's
    analysis (:class:`ocm.layers.analysis.ModelAnalysis`) on it. Nothing is proposed when the
    window does not identify the model (no zero crossing, too little excitation), when the
    identified model is within ``min_change`` (relative, per parameter) of the active set's
    design model (the drive train did not drift), or when no re-design beats the active set on
    the identified model (:meth:`score`, :meth:`choose`: the settling after a tip-in on the
    nonlinear model with backlash, at a modulus margin and no worse at zero crossings): then the
    model is accepted and the monitor learns its baselines again. The re-designs: the active
    controller improved by the convex iteration started from it (a local method keeps what it
    has), and, when the active set does not hold its modulus margin on the identified model or
    the choice would keep it on a moved model (:meth:`choose_or_design`), also ``design`` from scratch; the local re-design gets what ``design`` adds to its sets (a w2
    deadband, :func:`ocm.layers.methods.finish_design`). ``known``: sets designed before (set, report, model), e.g. the
    first design, so that a job compares with the model a set was designed for.

    Configuration only: the state is a :class:`ReidentifyState`."""

    def __init__(self, nominal: PlantConfig, sensors: SensorConfig, timing: TimingConfig, design: DesignMethod,
                 envelope: Envelope, *, window_s: float = 10.0, latency_s: float = 0.5, min_change: float = 0.05,
                 spread: float = 0.3, min_margin: float = 0.45, min_improvement: float = 0.1,
                 max_stationary: float = 1e-3, known: tuple = ()):  # fmt: skip
        self.nominal, self.sensors, self.timing = nominal, sensors, timing
        self.design, self.envelope, self.min_change, self.spread = design, envelope, min_change, spread
        self.min_margin, self.min_improvement, self.max_stationary = min_margin, min_improvement, max_stationary
        self.window_ticks = max(1, int(round(window_s / timing.sample_time_s)))
        self.latency_ticks = max(0, int(round(latency_s / timing.sample_time_s)))
        self.known = tuple(known)

    def initial_state(self) -> ReidentifyState:
        """The state before the first job: the nominal model, the ``known`` sets."""
        return ReidentifyState(self.nominal, {ps.id: (ps, rep, model) for ps, rep, model in self.known})

    def score(self, ps: ParameterSet, rep, model: PlantConfig, f0_hz: float) -> dict:
        """A set on the identified model: the linear loop's modulus margin and drive-train
        damping, and on the nonlinear model with backlash the settling time after a clean tip-in
        and the largest oscillation after a zero crossing of the torque, relative to no control."""
        drive = tip_in_drive()
        _, on_t, k = with_and_without(model, self.sensors, self.timing, drive, ps, f0_hz=f0_hz)
        rise = rise_time(on_t["T_gear_Nm"], drive.driver.points[1][0], self.timing.sample_time_s)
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

    def choose(self, scores: dict[str, dict], moved: bool = False) -> str | None:
        """The option with the shortest tip-in settling among those with the modulus margin
        ``min_margin`` and a stationary torque change (the mean T_ctrl over the steady drive
        after the tip-in, relative to the demand: a slow tail holds the driver back) within
        ``max_stationary`` or 1.5 times the active set's. While the active set holds the margin
        (it is healthy), also no more oscillation at zero crossings than it (10 % slack, times
        how many times faster the option settles) and a
        rise time of the shaft torque after the tip-in at most 1.25 times its own (damping must
        not cost the response to the driver), and it stays unless the best beats its settling
        by ``min_improvement`` (relative). ``moved``: the identified model is not the one the
        active set is for (a change of ``min_change`` or more); then the re-design from the
        active set (its controller improved, its observer on the identified model) replaces it
        where it qualifies and settles no slower, improvement or not: the set's model follows
        the drive train (an observer left on a model 30 % off makes the monitor learn that
        error as its baseline, and it would see the drift that follows only when the
        innovation doubles again). None: no option qualifies."""
        ok = self._complete
        act = scores.get("active")
        healthy = act is not None and self.healthy(act)
        # while the active set is healthy, an option must not be worse than it at zero crossings
        # (10 % slack) or in its response to the driver (the rise time of the shaft torque after
        # the tip-in, 25 %): damping must not cost drivability. An active set out of its margin
        # is replaced by the best option that holds the margin, slower or not.
        # (an option that settles k times faster may oscillate up to k times more at them: both
        # are the oscillation's size after an event, relative to no control)
        cross_cap = 1.1 * act["crossing_growth"] + 0.02 if healthy else math.inf
        rise_cap = 1.25 * act["rise_time_s"] + 0.02 if healthy else math.inf
        # a slow tail of G_c holds the driver's torque back for seconds
        stat_cap = max(self.max_stationary, 1.5 * abs(act["stationary_torque_change"])) if act is not None and ok(act) \
            else self.max_stationary  # fmt: skip
        feas = {n: v for n, v in scores.items() if ok(v) and v["modulus_margin"] >= self.min_margin
                and v["crossing_growth"] <= cross_cap * max(1.0, act["tip_in_settling_time_s"] / max(v["tip_in_settling_time_s"], 1e-9)
                                                             if healthy else 1.0)
                and abs(v["stationary_torque_change"]) <= stat_cap
                and v["rise_time_s"] <= rise_cap}  # fmt: skip
        if not feas:
            return None
        best = min(feas, key=lambda n: (feas[n]["tip_in_settling_time_s"], n != "active"))
        if "active" in feas and best != "active":
            t_act = feas["active"]["tip_in_settling_time_s"]
            if feas[best]["tip_in_settling_time_s"] > (1.0 - self.min_improvement) * t_act:
                rebased = feas.get("from_active")
                return "from_active" if moved and rebased is not None and rebased["tip_in_settling_time_s"] <= t_act else "active"
        return best


    def _identify(self, state: ReidentifyState, window: dict[str, np.ndarray]):
        """The identification of the window from the state's model (IdentificationError when
        the window cannot be used)."""
        ts = self.timing.sample_time_s
        cols = {"t_s": np.arange(window["w1_meas_rad_s"].size) * ts, "T_mot_Nm": window["T_mot_est_Nm"],
                "w1_rad_s": window["w1_meas_rad_s"], "w2_rad_s": window["w2_meas_rad_s"], "w2_valid": window["w2_valid"]}  # fmt: skip
        return identify_window(Record.from_columns(cols, ts, "T_mot"), state.model, self.sensors, self.timing)

    def _relative_change(self, state: ReidentifyState, active: ParameterSet, model: PlantConfig, params: dict) -> dict:
        """Per identified parameter: its relative change from the model the active set is for."""
        before = state.designs.get(active.id, (None, None, state.model))[2]
        was, now = ds.NominalPlant.from_plant(before), ds.NominalPlant.from_plant(model)
        pairs = {"J2_kgm2": (was.J2_kgm2, now.J2_kgm2), "stiffness_Nm_per_rad": (was.stiffness_Nm_per_rad, now.stiffness_Nm_per_rad),
                 "backlash_half_width_rad": (was.backlash_half_width_rad, now.backlash_half_width_rad)}  # fmt: skip
        return {k: abs(b / a - 1.0) for k, (a, b) in pairs.items() if k in params and a > 0}

    def _options(self, nominal: ds.NominalPlant, model: PlantConfig, active: ParameterSet) -> tuple[dict, dict]:
        """The re-designs and the active set on the identified model, each (set, report), and
        their :meth:`score`."""
        ts, N = self.timing.sample_time_s, self.sensors.w2_delay_samples
        options = {}
        if active.id != "off":
            # the active set's observer gains on the new model, from its controller: a local re-design
            r = ds.design_convex(nominal, ts, N, L=ds.observer_gains(active), start=active.controller, zeta_ref=1.0,
                                 envelope=self.envelope, frame_period_samples=active.observer.w2_frame_period_samples)  # fmt: skip
            r = finish_design(self.design, r, nominal)  # as the design method gives its sets (a w2 deadband)
            options["from_active"] = (r.parameter_set, r.report)
            # the active set is scored on the identified model alone (score reads the nominal
            # plant's margin and damping; its corners and dead zone would cost a report of five)
            options["active"] = (active, ds.design_report(active, {"identified": nominal}))
        scores = {name: self.score(ps_, rep_, model, nominal.f0_hz) for name, (ps_, rep_) in options.items()}
        if "active" not in scores or not self.healthy(scores["active"]):
            # a design from scratch when the active set is out of its margin on the identified
            # model; while it holds it, improving it locally comes first (a fresh design costs
            # seconds), and the job asks for one only when that does not do (choose_or_design)
            self._add_design(options, scores, nominal, model)
        return options, self._ordered(scores)

    def choose_or_design(self, options: dict, scores: dict, nominal: ds.NominalPlant, model: PlantConfig,
                         moved: bool) -> tuple[str | None, dict]:  # fmt: skip
        """:meth:`choose` among the options; where it keeps the active set (or finds none) on a
        moved model without a fresh design among them, the design method's set for the
        identified model is added (``options`` and ``scores`` in place) and the choice made
        again: the active set's observer gains, chosen for the old model, may be what holds
        its local re-design back (a damper that tore halves the stiffness), and a fresh design
        is what the oracle has (it must still settle 10 % faster than the active set).
        Returns the choice and the scores."""
        name = self.choose(scores, moved=moved)
        if moved and name in ("active", None) and "design" not in options:
            self._add_design(options, scores, nominal, model)
            scores = self._ordered(scores)
            name = self.choose(scores, moved=moved)
        return name, scores

    @staticmethod
    def _ordered(scores: dict) -> dict:
        return {n: scores[n] for n in ("design", "from_active", "active") if n in scores}

    def _add_design(self, options: dict, scores: dict, nominal: ds.NominalPlant, model: PlantConfig) -> None:
        """The design method's set for the identified model from scratch, and its score."""
        r = self.design(nominal, self.timing.sample_time_s, self.sensors.w2_delay_samples, self.envelope)
        options["design"] = (r.parameter_set, r.report)
        scores["design"] = self.score(*options["design"], model, nominal.f0_hz)

    @single_threaded
    def job(self, state: ReidentifyState, tick: int, window: dict[str, np.ndarray],
            active: ParameterSet) -> tuple[ReidentifyState, JobResult]:  # fmt: skip
        """Identify from ``window``, re-design if the drive train moved, propose the best option.

        Parameters
        ----------
        state
            What the layer knows (:meth:`initial_state` or the previous job's).
        tick
            The supervisor's tick at which the window is complete.
        window
            The :data:`ocm.store.columns.WINDOW_SIGNALS` of the window.
        active
            The set active now.

        Returns
        -------
        (ReidentifyState, JobResult)
            The new state (the identified model, the set proposed) and what to propose.
        """
        try:
            res = self._identify(state, window)
        except IdentificationError as e:
            return state, JobResult(None, info={"outcome": "no identification", "reason": str(e)})
        info = {"identified": res.params, "std_errors": res.std_errors, "confidence": res.confidence,
                "identifiable": res.identifiable, "reason": res.reason, "elapsed_s": res.elapsed_s}  # fmt: skip
        if not res.identifiable:
            return state, JobResult(None, info=info | {"outcome": "not identifiable"})
        model = identified_plant(state.model, res.params)
        change = self._relative_change(state, active, model, res.params)
        info["relative_change"] = change
        state = state.with_model(model)
        if change and max(change.values()) < self.min_change:
            return state, JobResult(None, info=info | {"outcome": f"no drift (all changes < {self.min_change:.0%})"},
                                    accept_model=True)  # fmt: skip
        nominal = ds.NominalPlant.from_plant(model)
        options, scores = self._options(nominal, model, active)
        name, scores = self.choose_or_design(options, scores, nominal, model, moved=bool(change))
        info["options"] = scores
        if name == "active" or name is None:
            why = ("damping stays off: no design for the identified model qualifies (modulus margin, stationary torque "
                   "change, settling)" if active.id == "off" else
                   "the active set stays: no re-design does better on the identified model")  # fmt: skip
            return state, JobResult(None, info=info | {"outcome": why}, accept_model=True)
        ps, rep = options[name]
        info |= {"chosen": name, "design_damping_ratio": rep.drive_train_damping[0],
                 "design_modulus_margin": rep.modulus_margin[0]}  # fmt: skip
        analysis = ModelAnalysis(nominal, model, self.sensors, self.timing, spread=self.spread)
        result = JobResult(Candidate.from_parameter_set(ps), analysis, nominal.f0_hz, info | {"outcome": "proposed"}, ps, rep)
        return state.with_design(ps, rep, model), result
