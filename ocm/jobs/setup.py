"""What an experiment builds before it drives (:func:`setup`): the identification test drive,
the first design, the supervisor's and the monitor's configuration; and the drive without
damping that every KPI is measured against (:func:`uncontrolled`)."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from cognitive import design as ds
from cognitive.identify import Record, design_prbs, identify
from cognitive.pareto import OBJECTIVES, TargetVector, design_pareto, evaluate
from controller.params import Envelope, ParameterSet
from ocm import loop as lp
from ocm.config import BUILTIN_DESIGNS, ExperimentConfig
from ocm.evaluate.paper import corner_plant
from ocm.jobs.identification import simulated_record
from ocm.layers.analysis import ModelAnalysis
from ocm.layers.cognitive import Reidentify, identified_plant
from ocm.layers.methods import design_method
from ocm.layers.module import OCM
from ocm.plugins import load_callable
from ocm.store.columns import OCM_RECORD, TIMESERIES_COLUMNS
from reflective.gate import GateLimits
from reflective.monitor import MonitorConfig
from reflective.supervisor import Supervisor, SupervisorConfig, off_set
from sim.config import DriveConfig, PlantConfig
from sim.profiles import drive_block, make_drive

__all__ = ["Setup", "setup", "user_objectives", "uncontrolled", "drifted", "jsonable"]


@dataclass(frozen=True)
class Setup:
    """What an experiment builds before it drives: the identification test drive, the first
    design, and the OCM's parts (:func:`setup`)."""

    config: ExperimentConfig
    ps0: ParameterSet
    report: object  # the design report (None in mode off)
    model: PlantConfig  # the plant the first design is for
    nominal: ds.NominalPlant
    envelope: Envelope
    design: object  # the design method (ocm.layers.methods.DesignMethod)
    supervisor_config: SupervisorConfig
    analysis: ModelAnalysis
    monitor: MonitorConfig
    identification: object = None
    identification_doc: dict | None = None
    pareto: object = None
    pareto_used: list | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    damping_off: str | None = None  # why the OCM starts with damping off although a design was asked for

    def fixed_ocm(self) -> OCM:
        """The OCM with the first design and no cognitive layer (mode ``fixed``)."""
        return OCM(self.ps0, Supervisor(self.supervisor_config, self.analysis), self.monitor, None,
                   self.config.ocm.supervisor_period_samples)  # fmt: skip

    def oracle_ocm(self, ps: ParameterSet, truth: PlantConfig) -> OCM:
        """The OCM of a life's mode ``oracle``: ``ps`` (designed on ``truth``) active from the
        start, the supervisor's analysis and the monitor on ``truth`` (what a perfect cognitive
        layer would have switched in, and would watch with); no cognitive layer."""
        cfg = self.config
        nominal = ds.NominalPlant.from_plant(truth)
        analysis = ModelAnalysis(nominal, truth, cfg.sensors, cfg.timing, spread=cfg.ocm.uncertainty_spread)
        mon = dataclasses.replace(self.monitor, f0_hz=nominal.f0_hz, max_twist_rad=_max_twist(cfg, nominal))
        return OCM(ps, Supervisor(self.supervisor_config, analysis), mon, None, cfg.ocm.supervisor_period_samples)

    def cognitive(self) -> Reidentify:
        """The cognitive layer (mode ``adaptive``); it knows the first design and its model."""
        oc = self.config.ocm
        return Reidentify(self.model, self.config.sensors, self.config.timing, self.design, self.envelope,
                          window_s=oc.identification_window_s, latency_s=oc.decision_latency_s,
                          spread=oc.uncertainty_spread, known=((self.ps0, self.report, self.model),))  # fmt: skip


def setup(cfg: ExperimentConfig, truth: PlantConfig | None = None, search_path=()) -> Setup:
    """The identification test drive on ``truth`` (default [plant]), the first design (mode
    ``off``: none, unless a scenario injects candidates; ``fixed``: on [nominal]; ``adaptive``:
    on the identified model, else [nominal]), the supervisor's and the monitor's configuration.
    ``search_path``: where the config's plug-ins are looked up (:mod:`ocm.plugins`)."""
    ts, N = cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples
    oc = cfg.ocm
    timings: dict[str, float] = {}
    env = Envelope(T_ctrl_max_Nm=oc.T_ctrl_max_Nm, rate_limit_Nm_per_s=oc.rate_limit_Nm_per_s)
    target = TargetVector(**oc.target.model_dump())
    objectives = user_objectives(cfg, search_path)
    frames = cfg.sensors.w2_frame_period_samples
    quantum = cfg.w2_deadband_quantum  # the w2 deadband's, or None
    design = design_method(oc.design, target, objectives, search_path, frames, quantum)
    believed = cfg.nominal_plant
    ident = ident_doc = None
    if cfg.identification is not None:
        t0 = time.perf_counter()
        ident, ident_doc, believed = _identify(cfg, believed, truth or cfg.plant)
        timings["identification"] = time.perf_counter() - t0
    model = believed if oc.mode == "adaptive" else cfg.nominal_plant
    nominal = ds.NominalPlant.from_plant(model)
    rep = None
    t0 = time.perf_counter()
    pareto = None
    damping_off = None
    if oc.mode != "off" or any(s.candidates for s in cfg.scenario):
        first = _first_design(oc.design, design, nominal, ts, N, env, frames, quantum)
        ps0, rep, pareto = first.parameter_set, first.report, first.pareto  # pareto: the front of design = "pareto"
        dz = getattr(rep, "dead_zone", None) or {}
        if oc.mode != "off" and dz and not dz.get("met", True):
            # damping that the backlash can turn into a limit cycle: the OCM keeps it off (the
            # gate would refuse the set as a candidate for the same reason)
            damping_off = (f"the first design {ps0.id} does not hold the dead-zone condition (band damping "
                           f"{min(dz['min_damping']):.3f}, radius {max(dz['radius']):.5f} for the stiffness scaled by "
                           f"0.02 .. 1): damping stays off")  # fmt: skip
            ps0 = off_set(ps0)
    else:  # damping off throughout: the default observer and no controller
        ps0 = _template(nominal, ts, N, env, frames)
    used = None  # the objectives of the design used, when it is not one of the Pareto set's
    if pareto is None and oc.pareto_report and oc.mode != "off":
        pareto, used, timings["pareto_report"] = _pareto_beside(nominal, ts, N, env, ps0, target, objectives)
    timings["design"] = time.perf_counter() - t0 - timings.get("pareto_report", 0.0)
    limits = GateLimits(sample_time_s=ts, delay_samples=N, max_T_ctrl_Nm=oc.T_ctrl_max_Nm,
                        max_rate_Nm_per_s=oc.rate_limit_Nm_per_s, shadow_ticks=max(1, round(oc.shadow_s / ts)),
                        max_innovation_ratio=oc.shadow_innovation_ratio)  # fmt: skip
    scfg = SupervisorConfig(limits=limits, crossfade_ticks=round(oc.crossfade_s / ts), min_dwell_ticks=round(oc.min_dwell_s / ts),
                            reidentify_interval_ticks=max(1, round(oc.reidentify_interval_s / ts)),
                            rollback_settle_ticks=round(2.0 * MonitorConfig.energy_tau_s / ts))  # fmt: skip
    analysis = ModelAnalysis(nominal, model, cfg.sensors, cfg.timing, spread=oc.uncertainty_spread)
    mon = MonitorConfig(ts=ts, f0_hz=nominal.f0_hz, J1_kgm2=nominal.J1_kgm2, w1_quantum_rad_s=_w1_quantum(cfg),
                        max_twist_rad=_max_twist(cfg, nominal))  # fmt: skip
    return Setup(cfg, ps0, rep, model, nominal, env, design, scfg, analysis, mon, ident, ident_doc, pareto, used, timings,
                 damping_off)  # fmt: skip


def user_objectives(cfg: ExperimentConfig, search_path=()) -> dict:
    """The config's user objectives of the Pareto design, name -> (function, weight)."""
    return {n: (load_callable(o.function, f"objective {n!r}", search_path), o.weight)
            for n, o in cfg.ocm.objectives.items()}  # fmt: skip

_FIRST_DESIGNS: dict = {}  # (name, nominal, ts, N, frames, envelope, w2 quantum) -> DesignResult


def _first_design(name: str, design, nominal: ds.NominalPlant, ts: float, N: int, env: Envelope,
                  frames: int = 1, w2_quantum: float | None = None) -> ds.DesignResult:  # fmt: skip
    """A built-in method's first design, kept per process and keyed by everything it depends
    on (the method's name, the model, the clock, the delay and frame period, the envelope, the w2
    deadband's quantum): the built-in designs
    are deterministic (the same inputs give the same set in a fresh process or after others,
    on one BLAS thread: tests/ocm/test_determinism.py), so the runs of a fleet on the same
    design model share it. User methods (``module:function``) and ``pareto`` (its target and
    objectives are the method's own) are always called."""
    if name not in BUILTIN_DESIGNS or name == "pareto":
        return design(nominal, ts, N, env)
    key = (name, nominal, ts, N, frames, env, w2_quantum)
    if key not in _FIRST_DESIGNS:
        if len(_FIRST_DESIGNS) > 64:
            _FIRST_DESIGNS.clear()
        _FIRST_DESIGNS[key] = design(nominal, ts, N, env)
    return _FIRST_DESIGNS[key]


def _pareto_beside(nominal, ts, N, env, ps0, target, objectives=None):
    """The Pareto set of convex designs for the report, the objectives of ``ps0``, the time taken."""
    t0 = time.perf_counter()
    plants = ds.with_corners(nominal)
    pareto = design_pareto(nominal, ts, N, target=target, margins=(0.45, 0.6), zeta_refs=(0.7, 1.4), envelope=env,
                           objectives=objectives)  # fmt: skip
    ev = evaluate(ps0, plants)
    used = [ev[k] for k in OBJECTIVES] + [float(fn(ps0, plants)) for fn, _ in (objectives or {}).values()]
    return pareto, used, time.perf_counter() - t0


def _template(nominal: ds.NominalPlant, ts: float, N: int, env: Envelope, frames: int = 1) -> ParameterSet:
    """The set of mode ``off``: the default observer (it only estimates), G_c = 0; for frames
    every ``frames`` > 1 ticks, the observer for them."""
    L = ds.default_kalman_gains(nominal, ts, N, frame_period_samples=frames)
    ps = ds.template_set(nominal, ts, N, L=L, frames=frames).model_copy(update={"envelope": env})
    return off_set(ps)


def _max_twist(cfg: ExperimentConfig, nominal: ds.NominalPlant) -> float:
    """1.5 times the twist range of the design model's shaft between the largest positive and
    negative torques (driver demand of any scenario plus the damping's saturation), gap
    included: the bound of the monitor's stuck-w2 check."""
    peak = 0.0
    for sc in cfg.scenario:
        d = make_drive(sc, cfg.timing.sample_time_s)
        peak = max(peak, float(np.max(np.abs(_driver_samples(d)))))
    T = peak + cfg.ocm.T_ctrl_max_Nm
    return 1.5 * (2.0 * T / nominal.stiffness_Nm_per_rad + 4.0 * nominal.backlash_half_width_rad)


def _driver_samples(drive) -> np.ndarray:
    return drive_block(drive, 0, drive.n_ticks)[0]  # the driver row of DRIVE_ROWS


def _w1_quantum(cfg: ExperimentConfig) -> float:
    n = cfg.sensors.w1_encoder_counts_per_rev
    return 2.0 * math.pi / (n * cfg.timing.sample_time_s) if n else 0.0


def _identify(cfg: ExperimentConfig, believed: PlantConfig, truth: PlantConfig):
    """The test drive on ``truth`` and its identification; returns (result, JSON document, the
    model to believe)."""
    ic = cfg.identification
    ts = cfg.timing.sample_time_s
    drive = DriveConfig(duration_s=ic.duration_s, driver=ic.driver, seed=cfg.seed) if ic.driver is not None else \
        design_prbs(believed, ts, ic.duration_s, seed=cfg.seed)  # fmt: skip
    cols = simulated_record(truth, cfg.sensors, cfg.timing, drive, seed=cfg.seed)
    rec = Record.from_columns(cols, ts)
    res = identify(rec, believed, cfg.sensors, cfg.timing, estimate=tuple(ic.estimate), horizon_s=ic.horizon_s,
                   load="measured")  # fmt: skip
    doc = {"input": rec.input_kind, "load": "measured", "n_ticks": rec.n, "drive": drive.model_dump(mode="json")} | res.as_dict()
    model = identified_plant(believed, res.params) if res.identifiable else believed
    return res, jsonable(doc), model


def jsonable(x):
    """``x`` with numpy numbers as Python's and non-finite floats as None (for JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    return x


def drifted(plant: PlantConfig, d) -> PlantConfig:
    """The plant after a :class:`ocm.config.PlantDrift` (J2 with the vehicle's inertia)."""
    p = corner_plant(plant, d.J2_factor, d.stiffness_factor, d.backlash_factor)
    return p.model_copy(update={"damping_Nms_per_rad": plant.damping_Nms_per_rad * d.damping_factor})


def uncontrolled(cfg: ExperimentConfig, sc, ps: ParameterSet, changes=(), progress=None,
                 period_ticks: int | None = None, record: tuple[str, ...] = OCM_RECORD) -> dict[str, np.ndarray]:
    """The scenario without damping (the KPIs' reference): the compiled loop with the off set
    of ``ps`` (its observer runs, G_c = 0), the drifts applied, no supervisor (nothing it could
    do: the same as :func:`ocm.layers.runner.run_layers` with ``enabled=False``, in a few calls).
    ``record``: the signals returned (beside ``t_s``; default the OCM's whole record); each
    recorded signal costs the loop a store a tick and its array (a life records what it reads)."""
    unknown = [k for k in record if k not in OCM_RECORD]
    if unknown:
        raise ValueError(f"uncontrolled: {unknown} are not signals of the OCM's record {OCM_RECORD}")
    ts = cfg.timing.sample_time_s
    off = off_set(ps)
    loop = lp.make_closed_loop(cfg.plant, cfg.sensors, cfg.timing, sc, off, seed=cfg.seed,
                               observer_delay_samples=off.observer.delay_samples)  # fmt: skip
    state = lp.initial_state(loop)
    M = period_ticks or cfg.ocm.supervisor_period_samples  # drifts act at the supervisor's period boundaries

    def at(t):
        return min(loop.n_ticks, -(-int(round(t / ts)) // M) * M)

    marks = sorted({at(t) for t, _ in changes} | {loop.n_ticks})
    plants = {}
    for t, p in changes:
        plants[at(t)] = p
    rec = tuple(k for k in TIMESERIES_COLUMNS[1:] if k in record)  # (in the record's order)
    parts: dict[str, list] = {k: [] for k in rec}
    n_run = 0
    for m in marks:
        for k in sorted(plants):
            if k <= state.k:
                loop = lp.set_plant(loop, plants.pop(k), cfg.timing)
        if m > state.k:
            res = lp.simulate(loop, state, m - state.k, record=rec)
            state = res.state
            n_run += res.t_s.size
            for k in rec:
                parts[k].append(res.signals[k][:, 0])
            if progress is not None:
                progress(res.t_s.size)
    return {"t_s": np.arange(n_run) * ts} | {k: np.concatenate(v) for k, v in parts.items()}
