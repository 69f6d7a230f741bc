"""``ocm run``: an experiment config in, results out (the Python API is :func:`run`).

Per experiment: the optional identification test drive ([identification], seed Fig. 3); the
first design (``[ocm] mode``: none for ``off``; on [nominal] for ``fixed``; on the identified
model, else [nominal], for ``adaptive``); then per scenario the drive without control (the
reference of the KPIs), and with the OCM: the real-time layer every tick, the supervisor every
``supervisor_period_samples``, in ``adaptive`` mode the cognitive layer's re-identification
and re-design; in ``adaptive`` mode the fixed first design on the same drive beside it.
Faults, candidates and drifts of the drive train come from the scenario.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cognitive import design as ds
from cognitive.blas import single_threaded
from controller.params import Envelope, ParameterSet
from ocm.config import BUILTIN_DESIGNS, ExperimentConfig, load_config
from ocm.core import OCM, RECORD, Reidentify, design_method, identified_plant
from ocm.kpi import damping_kpis
from ocm.supervised import Injection, ModelAnalysis
from reflective.gate import Candidate, GateLimits
from reflective.monitor import MonitorConfig
from reflective.supervisor import Supervisor, SupervisorConfig
from sim.config import PlantConfig
from sim.plant import effective_J2

__all__ = ["run", "setup", "Setup", "Results", "ScenarioResult", "TIMESERIES_COLUMNS", "ResultsFolderError"]

#: columns of timeseries/<scenario>.parquet: the time and what the OCM's loop records
TIMESERIES_COLUMNS = ("t_s", *RECORD)


class ResultsFolderError(ValueError):
    """The results folder cannot be used (it exists and is not empty, and no --overwrite)."""


@dataclass(frozen=True)
class ScenarioResult:
    name: str
    kpis: dict
    signals: dict[str, np.ndarray]  # with the OCM (the mode's run), TIMESERIES_COLUMNS
    uncontrolled: dict[str, np.ndarray]
    fixed: dict[str, np.ndarray] | None = None  # adaptive mode: the first design kept fixed
    run: object = None  # ocm.supervised.SupervisedRun of the mode's run


@dataclass(frozen=True)
class Results:
    """What :func:`run` returns and ``ocm run`` writes."""

    config: ExperimentConfig
    summary: dict
    scenarios: dict[str, ScenarioResult]
    events: list[dict]
    parameter_sets: dict[str, ParameterSet]
    identification: object = None  # cognitive.identify.IdentificationResult of the test drive
    design_report: object = None
    out: Path | None = None
    pareto: object = None  # cognitive.pareto.ParetoSet of the initial design (design = "pareto" or pareto_report)
    pareto_used: list | None = None  # with pareto_report: the objectives of the design used


def _candidate(kind: str, base: ParameterSet, nominal: ds.NominalPlant, ts: float, N: int, env: Envelope,
               design) -> tuple[Candidate, ParameterSet | None]:  # fmt: skip
    """An injected candidate (see :class:`ocm.config.CandidateInjection`)."""
    good = Candidate.from_parameter_set(base)
    if kind == "redesign":
        ps, _ = design(nominal, ts, N, env)
        return Candidate.from_parameter_set(ps), ps
    if kind == "gc1_nonzero":
        return dataclasses.replace(good, id=f"{base.id}-gc1", b=good.b[:3] + (good.b[3] + 0.1 * (abs(good.b[0]) + 1e-3),)), None
    if kind == "aggressive":
        return dataclasses.replace(good, id=f"{base.id}-x10", b=tuple(10.0 * x for x in good.b)), None
    if kind == "unstable":  # a controller pole at z = 1.2
        a = np.convolve([1.0, -1.2], [1.0, 0.0, 0.0])
        return dataclasses.replace(good, id=f"{base.id}-unstable", a=tuple(float(x) for x in a)), None
    raise ValueError(kind)


def _resolve(p: Path, source: Path | None) -> Path:
    """A path of the config, relative to the config file's folder."""
    return p if p.is_absolute() or source is None else Path(source).parent / p


def _file_candidate(path: Path) -> tuple[Candidate, ParameterSet]:
    from pydantic import ValidationError

    from ocm.config import ConfigError

    try:
        ps = ParameterSet.model_validate_json(path.read_text())
    except OSError as e:
        raise ConfigError(f"candidate file {path}: cannot read it ({e.strerror})") from None
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors()[:5])
        raise ConfigError(f"candidate file {path} is not a valid parameter set: {errs}") from None
    return Candidate.from_parameter_set(ps), ps


def _drifted(plant: PlantConfig, d) -> PlantConfig:
    """The plant after a :class:`ocm.config.PlantDrift` (J2 with the vehicle's inertia)."""
    from ocm.paper import corner_plant

    p = corner_plant(plant, d.J2_factor, d.stiffness_factor, d.backlash_factor)
    return p.model_copy(update={"damping_Nms_per_rad": plant.damping_Nms_per_rad * d.damping_factor})


def uncontrolled(cfg: ExperimentConfig, sc, ps: ParameterSet, changes=(), progress=None,
                 period_ticks: int | None = None) -> dict[str, np.ndarray]:
    """The scenario without damping (the KPIs' reference): the compiled loop with the off set
    of ``ps`` (its observer runs, G_c = 0), the drifts applied, no supervisor (nothing it could
    do: the same as :func:`ocm.core.run_layers` with ``enabled=False``, in a few calls)."""
    from ocm import loop as lp
    from reflective.supervisor import off_set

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
    parts: dict[str, list] = {k: [] for k in RECORD}
    for m in marks:
        for k in sorted(plants):
            if k <= state.k:
                loop = lp.set_plant(loop, plants.pop(k), cfg.timing)
        if m > state.k:
            res = lp.simulate(loop, state, m - state.k, record=RECORD)
            state = res.state
            for k in RECORD:
                parts[k].append(res.signals[k][:, 0])
            if progress is not None:
                progress(res.t_s.size)
    sig = {k: np.concatenate(v) for k, v in parts.items()}
    return {"t_s": np.arange(sig["T_ref_Nm"].size) * ts} | {c: sig[c] for c in TIMESERIES_COLUMNS[1:]}


def _columns(run_, ts: float) -> dict[str, np.ndarray]:
    s = run_.signals
    return {"t_s": run_.t_s} | {c: s[c] for c in TIMESERIES_COLUMNS[1:]}


def _supervision(run_, ts: float) -> dict:
    tr = run_.transitions
    return {
        "final_mode": run_.final_mode.value,
        "final_set": run_.active_ids[-1] if run_.active_ids else "",
        "transitions": len(tr),
        "fallbacks": sum(t.dst == "FALLBACK" for t in tr),
        "switches": sum(t.reason.startswith("switched to") for t in tr),
        "rollbacks": sum(t.reason.startswith("rollback") for t in tr),
        "rejected": sorted(run_.rejected),
        "reidentification_requests_s": [k * ts for k in run_.reidentification_requests],
        "jobs": [{"requested_s": j.requested * ts, "window_done_s": j.done * ts if j.done >= 0 else None,
                  "proposed_s": j.proposed * ts if j.proposed >= 0 else None, "candidate": j.candidate_id}
                 | {k: v for k, v in j.info.items() if k in ("outcome", "identified", "relative_change", "confidence",
                                                             "chosen", "options")}
                 for j in run_.jobs],  # fmt: skip
        "envelope_counters": run_.counters,
    }


def _fault_rows(r, ts: float, T_max: float) -> list[dict]:
    """Per injected fault: the latency from its onset to FALLBACK (None: not detected while it
    lasted; 0 with ``in_fallback_at_onset`` when an earlier fault's FALLBACK still held), whether the supervisor recovered after it cleared, and T_ctrl from the onset to
    one second after the end: finite, and inside the envelope's saturation."""
    T = r.signals["T_ctrl_Nm"]
    rows = []
    for name, a, b in r.faults:
        fb = [t.tick for t in r.transitions if t.dst == "FALLBACK" and a <= t.tick <= b + r.period_ticks]
        before = [t.dst for t in r.transitions if t.tick < a]
        if before and before[-1] == "FALLBACK":  # still falling back from an earlier fault: it holds
            fb = [a]
        rec = any(t.src == "FALLBACK" and t.dst == "NOMINAL" and t.tick >= b for t in r.transitions)
        seg = T[a : min(T.size, b + round(1.0 / ts))]
        fin = bool(np.all(np.isfinite(seg)))
        rows.append({"fault": name, "time_s": a * ts, "duration_s": (b - a) * ts,
                     "in_fallback_at_onset": bool(before and before[-1] == "FALLBACK"),
                     "fallback_latency_ms": (fb[0] - a) * ts * 1e3 if fb else None, "recovered": bool(rec),
                     "T_ctrl_finite": fin, "T_ctrl_in_envelope": bool(fin and np.max(np.abs(seg), initial=0.0) <= T_max * (1 + 1e-12)),
                     "max_abs_T_ctrl_Nm": float(np.max(np.abs(seg), initial=0.0)) if fin else math.inf})  # fmt: skip
    return rows


def _kpis(off: dict, on: dict, ts: float, f0: float, inertias) -> dict:
    try:
        return damping_kpis(off, on, ts, f0, inertias_kgm2=inertias)
    except ValueError as e:  # too short for the spectrum
        return {"error": str(e), "max_abs_T_ctrl_Nm": float(np.max(np.abs(on["T_ctrl_Nm"])))}


def _after(sig: dict, k0: int) -> dict:
    return {k: v[k0:] for k, v in sig.items()}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


@single_threaded
def run(config: ExperimentConfig | str | Path, out: str | Path | None = None, *, overwrite: bool = False,
        progress: bool = False, figures: bool = True, source: Path | None = None) -> Results:  # fmt: skip
    """Run an experiment; with ``out``, write the results folder (see the module docstring and
    DESIGN.md): ``config.json``, ``summary.json``, ``timeseries/<scenario>.parquet``,
    ``timeseries/uncontrolled/<scenario>.parquet``, ``events.parquet``, ``paramsets/<id>.json``,
    ``identification.json``, ``figures/*.png`` and ``report.html``."""
    if not isinstance(config, ExperimentConfig):
        source = Path(config)
        config = load_config(config)
    cfg = config
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ResultsFolderError(f"{out} exists and is not a folder")
        if out.exists() and any(out.iterdir()) and not overwrite:
            raise ResultsFolderError(f"{out} exists and is not empty; pass --overwrite to write into it")
    ts, N = cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples
    oc = cfg.ocm
    # candidate files are read before anything is computed: a bad one fails at once
    files = {(i, j): _file_candidate(_resolve(Path(c.path), source)) for i, sc in enumerate(cfg.scenario)
             for j, c in enumerate(sc.candidates) if c.kind == "file"}  # fmt: skip
    su = setup(cfg)
    timings = dict(su.timings)
    ps0, rep, nominal, env, design = su.ps0, su.report, su.nominal, su.envelope, su.design
    ident, ident_doc, pareto, used = su.identification, su.identification_doc, su.pareto, su.pareto_used
    psets: dict[str, ParameterSet] = {ps0.id: ps0}
    f0 = nominal.f0_hz
    from ocm.paper import mode_hz

    results: dict[str, ScenarioResult] = {}
    events: list[dict] = []
    summary: dict = {"mode": oc.mode, "design": oc.design, "first_mode_hz": f0, "initial_set": ps0.id,
                     "design_model": dataclasses.asdict(nominal),
                     "scenarios": {}}  # fmt: skip
    if rep is not None:
        summary["design_report"] = rep.as_dict()
    if pareto is not None:
        _pareto_summary(summary, pareto, ps0, used)
    if ident_doc is not None:
        summary["identification"] = {k: ident_doc[k] for k in ("params", "std_errors", "fit_percent", "identifiable", "elapsed_s")}
    total = sum(round(s.duration_s / ts) for s in cfg.scenario) * (3 if oc.mode == "adaptive" else 2)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="tick", unit_scale=True, desc="ocm run")
    upd = bar.update if bar is not None else None
    for i_sc, sc in enumerate(cfg.scenario):
        t0 = time.perf_counter()
        injections = [Injection(f.time_s, fault=f.kind, duration_s=f.duration_s, value=f.value) for f in sc.faults]
        for j, c in enumerate(sc.candidates):
            if c.kind == "file":
                cand, ps = files[(i_sc, j)]
            else:
                cand, ps = _candidate(c.kind, ps0, nominal, ts, N, env, design)
            if ps is not None:
                psets[ps.id] = ps
            injections.append(Injection(c.time_s, candidate=cand))
        changes = tuple((d.time_s, _drifted(cfg.plant, d)) for d in sc.drift)
        common = dict(seed=cfg.seed, plant_changes=changes, progress=upd)
        fixed_ocm = su.fixed_ocm()
        off = uncontrolled(cfg, sc, ps0, changes, upd)
        fixed_run = cog = None
        if oc.mode == "off":  # the supervisor runs, OFF throughout (faults and candidates are logged)
            main = fixed_ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, enabled=False, injections=tuple(injections),
                                 **common)  # fmt: skip
        else:
            if oc.mode == "adaptive":
                cog = su.cognitive()
            main = dataclasses.replace(fixed_ocm, cognitive=cog).run(cfg.plant, cfg.sensors, cfg.timing, sc,
                                                                     injections=tuple(injections), **common)  # fmt: skip
            if cog is not None:
                fixed_run = fixed_ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, injections=tuple(injections), **common)
                for ps_, _, _ in cog.designs.values():
                    psets[ps_.id] = ps_
        on = _columns(main, ts)
        start = changes[0][1] if changes and sc.drift[0].time_s == 0.0 else cfg.plant  # a variant from the start
        f0_sc = mode_hz(start, off["T_gear_Nm"], ts)
        inertias = (start.J1_kgm2, effective_J2(start))
        k = {"f0_hz": f0_sc}
        if oc.mode != "off":
            k = _kpis(off, on, ts, f0_sc, inertias)
        else:
            k["max_abs_T_gear_Nm"] = float(np.max(np.abs(off["T_gear_Nm"])))
        entry = {"duration_s": sc.duration_s, "kpis": k, "supervision": _supervision(main, ts)}
        fixed = None
        if fixed_run is not None:
            fixed = _columns(fixed_run, ts)
            entry["kpis_fixed"] = _kpis(off, fixed, ts, f0_sc, inertias)
            sw = [t.tick for t in main.transitions if t.reason.startswith("switched to")]
            if sw and (off["t_s"].size - sw[-1]) * ts >= 4.0:
                k0 = sw[-1]
                # the drive train as it is after the last drift before the switch: its mode
                now = [p for t, p in changes if t <= k0 * ts]
                truth = now[-1] if now else cfg.plant
                f0_now = mode_hz(truth, off["T_gear_Nm"][k0:], ts)
                inr = (truth.J1_kgm2, effective_J2(truth))
                entry["after_last_switch"] = {"from_s": k0 * ts, "f0_hz": f0_now,
                                              "adaptive": _kpis(_after(off, k0), _after(on, k0), ts, f0_now, inr),
                                              "fixed": _kpis(_after(off, k0), _after(fixed, k0), ts, f0_now, inr)}  # fmt: skip
        if oc.mode != "off":
            truth = changes[-1][1] if changes else cfg.plant
            final = psets.get(main.active_ids[-1]) if main.active_ids else None
            f0_end = mode_hz(truth, off["T_gear_Nm"][-round(min(10.0, sc.duration_s / 2) / ts):], ts)
            entry["final_truth"] = _probe(truth, final or ps0, cfg, f0_end)
            if fixed_run is not None:
                entry["final_truth_fixed"] = _probe(truth, ps0, cfg, f0_end)
        if main.faults:
            entry["faults"] = _fault_rows(main, ts, oc.T_ctrl_max_Nm)
        summary["scenarios"][sc.name] = entry
        results[sc.name] = ScenarioResult(sc.name, k, on, off, fixed, main)
        timings[f"scenario {sc.name}"] = time.perf_counter() - t0
        events += _events(sc.name, main, ts)
    if bar is not None:
        bar.close()
    rows = [r | {"scenario": n} for n, e in summary["scenarios"].items() for r in e.get("faults", ())]
    if rows:
        lat = [r["fallback_latency_ms"] for r in rows if r["fallback_latency_ms"] is not None]
        summary["fault_report"] = {
            "n_faults": len(rows),
            "kinds": sorted({r["fault"] for r in rows}),
            "T_ctrl_always_finite": all(r["T_ctrl_finite"] for r in rows),
            "T_ctrl_always_in_envelope": all(r["T_ctrl_in_envelope"] for r in rows),
            "detected": sum(r["fallback_latency_ms"] is not None for r in rows),
            "max_fallback_latency_ms": max(lat) if lat else None,
            "within_20_ms": sum(x <= 20.0 for x in lat),
            "not_detected": [f"{r['scenario']}:{r['fault']}@{r['time_s']:g}s" for r in rows if r["fallback_latency_ms"] is None],
            "recovered": sum(r["recovered"] for r in rows),
        }  # fmt: skip
    summary["timings_s"] = timings  # wall clock of the steps (figures and report: written after)
    summary = _jsonable(summary)
    res = Results(cfg, summary, results, events, psets, ident, rep, out, pareto, used)
    if out is not None:
        from ocm.store import write_results

        write_results(res, out, ident_doc, figures=figures)
    return res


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
    design: object  # the design method (ocm.core.DesignMethod)
    supervisor_config: SupervisorConfig
    analysis: ModelAnalysis
    monitor: MonitorConfig
    identification: object = None
    identification_doc: dict | None = None
    pareto: object = None
    pareto_used: list | None = None
    timings: dict = dataclasses.field(default_factory=dict)

    def fixed_ocm(self) -> OCM:
        """The OCM with the first design and no cognitive layer (mode ``fixed``)."""
        return OCM(self.ps0, Supervisor(self.supervisor_config, self.analysis), self.monitor, None,
                   self.config.ocm.supervisor_period_samples)  # fmt: skip

    def cognitive(self) -> Reidentify:
        """A fresh cognitive layer (mode ``adaptive``) that knows the first design's model."""
        oc = self.config.ocm
        cog = Reidentify(self.model, self.config.sensors, self.config.timing, self.design, self.envelope,
                         window_s=oc.identification_window_s, latency_s=oc.decision_latency_s,
                         spread=oc.uncertainty_spread)  # fmt: skip
        cog.designs[self.ps0.id] = (self.ps0, self.report, self.model)
        return cog


def setup(cfg: ExperimentConfig, truth: PlantConfig | None = None) -> Setup:
    """The identification test drive on ``truth`` (default [plant]), the first design (mode
    ``off``: none, unless a scenario injects candidates; ``fixed``: on [nominal]; ``adaptive``:
    on the identified model, else [nominal]), the supervisor's and the monitor's configuration."""
    ts, N = cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples
    oc = cfg.ocm
    timings: dict[str, float] = {}
    env = Envelope(T_ctrl_max_Nm=oc.T_ctrl_max_Nm, rate_limit_Nm_per_s=oc.rate_limit_Nm_per_s)
    from cognitive.pareto import TargetVector

    target = TargetVector(**oc.target.model_dump())
    objectives = user_objectives(cfg)
    design = design_method(oc.design, target, objectives)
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
    if oc.mode != "off" or any(s.candidates for s in cfg.scenario):
        ps0, rep = _first_design(oc.design, design, nominal, ts, N, env)
    else:  # damping off throughout: the default observer and no controller
        ps0 = _template(nominal, ts, N, env)
    pareto = getattr(design, "last", None)  # the initial design's Pareto set (design = "pareto")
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
    return Setup(cfg, ps0, rep, model, nominal, env, design, scfg, analysis, mon, ident, ident_doc, pareto, used, timings)


def user_objectives(cfg: ExperimentConfig) -> dict:
    """The config's user objectives of the Pareto design, name -> (function, weight)."""
    from ocm.plugins import load_callable

    return {n: (load_callable(o.function, f"objective {n!r}"), o.weight) for n, o in cfg.ocm.objectives.items()}


_FIRST_DESIGNS: dict = {}


def _first_design(name: str, design, nominal: ds.NominalPlant, ts: float, N: int, env: Envelope):
    """A built-in method's first design, kept per process: the built-in designs are
    deterministic (the same inputs give the same set, tested), so the runs of a fleet on the
    same design model share it. User methods (``module:function``) are always called."""
    if name not in BUILTIN_DESIGNS or name == "pareto":  # pareto: its Pareto set is kept on the method
        return design(nominal, ts, N, env)
    key = (name, nominal, ts, N, env)
    if key not in _FIRST_DESIGNS:
        if len(_FIRST_DESIGNS) > 64:
            _FIRST_DESIGNS.clear()
        _FIRST_DESIGNS[key] = design(nominal, ts, N, env)
    return _FIRST_DESIGNS[key]


def _pareto_beside(nominal, ts, N, env, ps0, target, objectives=None):
    """The Pareto set of convex designs for the report, the objectives of ``ps0``, the time taken."""
    from cognitive.pareto import OBJECTIVES, design_pareto, evaluate

    t0 = time.perf_counter()
    plants = ds.with_corners(nominal)
    pareto = design_pareto(nominal, ts, N, target=target, margins=(0.45, 0.6), zeta_refs=(0.7, 1.4), envelope=env,
                           objectives=objectives)  # fmt: skip
    ev = evaluate(ps0, plants)
    used = [ev[k] for k in OBJECTIVES] + [float(fn(ps0, plants)) for fn, _ in (objectives or {}).values()]
    return pareto, used, time.perf_counter() - t0


def _pareto_summary(summary: dict, pareto, ps0: ParameterSet, used) -> None:
    from cognitive.pareto import OBJECTIVES

    summary["pareto"] = {"objectives": list(pareto.names), "settings": list(pareto.settings), "F": pareto.F.tolist(),
                         "front": pareto.front.tolist(), "chosen": int(pareto.chosen),
                         "target": dict(zip(OBJECTIVES, pareto.target.as_array().tolist())),
                         "sets": [p.id for p in pareto.sets], "design_used": ps0.id, "design_used_objectives": used}  # fmt: skip


def _probe(truth: PlantConfig, ps: ParameterSet, cfg: ExperimentConfig, f0: float) -> dict:
    """The active set at the end of a scenario on the drive train as it is then: the damping
    ratio of its mode in the linearised loop, the modulus margin and the settling time after a
    clean tip-in (the seed's measure, without the uneven pedal)."""
    from ocm.paper import tip_in_drive, with_and_without

    if ps.id == "off":
        return {"parameter_set": "off"}
    rep = ds.design_report(ps, {"truth": ds.NominalPlant.from_plant(truth)})
    _, _, k = with_and_without(truth, cfg.sensors, cfg.timing, tip_in_drive(), ps, seed=cfg.seed, f0_hz=f0)
    return {"parameter_set": ps.id, "f0_hz": f0, "closed_loop_damping_ratio": rep.drive_train_damping[0],
            "modulus_margin": rep.modulus_margin[0], "tip_in_settling_time_s": k["settling_time_s"],
            "tip_in_settling_time_uncontrolled_s": k["settling_time_uncontrolled_s"]}  # fmt: skip


def _template(nominal: ds.NominalPlant, ts: float, N: int, env: Envelope) -> ParameterSet:
    """The set of mode ``off``: the default observer (it only estimates), G_c = 0."""
    from reflective.supervisor import off_set

    ps = ds._dummy_set(nominal, ts, N, L=ds.default_kalman_gains(nominal, ts, N)).model_copy(update={"envelope": env})
    return off_set(ps)


def _max_twist(cfg: ExperimentConfig, nominal: ds.NominalPlant) -> float:
    """1.5 times the twist range of the design model's shaft between the largest positive and
    negative torques (driver demand of any scenario plus the damping's saturation), gap
    included: the bound of the monitor's stuck-w2 check."""
    from sim.profiles import make_drive

    peak = 0.0
    for sc in cfg.scenario:
        d = make_drive(sc, cfg.timing.sample_time_s)
        peak = max(peak, float(np.max(np.abs(_driver_samples(d)))))
    T = peak + cfg.ocm.T_ctrl_max_Nm
    return 1.5 * (2.0 * T / nominal.stiffness_Nm_per_rad + 4.0 * nominal.backlash_half_width_rad)


def _driver_samples(drive) -> np.ndarray:
    from sim.profiles import drive_block

    return drive_block(drive, 0, drive.n_ticks)[0]  # the driver row of DRIVE_ROWS


def _w1_quantum(cfg: ExperimentConfig) -> float:
    n = cfg.sensors.w1_encoder_counts_per_rev
    return 2.0 * math.pi / (n * cfg.timing.sample_time_s) if n else 0.0


def _events(name: str, r, ts: float) -> list[dict]:
    ev = [{"scenario": name, "t_s": t.tick * ts, "tick": t.tick, "kind": "transition", "src": t.src, "dst": t.dst,
           "reason": t.reason, "active_id": t.active_id, "candidate_id": t.candidate_id} for t in r.transitions]  # fmt: skip
    for f, a, b in r.faults:
        ev.append({"scenario": name, "t_s": a * ts, "tick": a, "kind": "fault", "src": "", "dst": "",
                   "reason": f"{f} injected until {b * ts:.3f} s", "active_id": "", "candidate_id": ""})  # fmt: skip
    for k, cid, why in r.ignored:
        ev.append({"scenario": name, "t_s": k * ts, "tick": k, "kind": "proposal_ignored", "src": "", "dst": "",
                   "reason": why, "active_id": "", "candidate_id": cid})  # fmt: skip
    for j in r.jobs:
        ev.append({"scenario": name, "t_s": j.requested * ts, "tick": j.requested, "kind": "reidentification",
                   "src": "", "dst": "", "reason": f"{j.reason}: {j.info.get('outcome', 'window not complete')}",
                   "active_id": "", "candidate_id": j.candidate_id})  # fmt: skip
    return sorted(ev, key=lambda e: (e["tick"], e["kind"]))


def _identify(cfg: ExperimentConfig, believed: PlantConfig, truth: PlantConfig):
    """The test drive on ``truth`` and its identification; returns (result, JSON document, the
    model to believe)."""
    from cognitive.identify import Record, design_prbs, identify
    from ocm.identification import simulated_record
    from sim.config import DriveConfig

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
    return res, _jsonable(doc), model


def _num(d: dict | None, key: str, fmt: str = "{:.1f}") -> str:
    v = (d or {}).get(key)
    return fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def summary_table(summary: dict) -> str:
    """The KPIs per scenario as a plain-text table (printed at the end of ``ocm run``): the
    spectral peak reductions and the largest T_ctrl over the drive; the damping ratio and the
    settling after a clean tip-in of the set active at the end, on the drive train as it is then."""
    rows = [("scenario", "peak red. [dB]", "at f0 [dB]", "max|T_ctrl| [Nm]", "zeta (end)", "tip-in settling [s]",
             "switches", "fallbacks", "final set")]  # fmt: skip
    for name, e in summary["scenarios"].items():
        sv = e["supervision"]
        rows.append((name, _num(e["kpis"], "peak_reduction_db"), _num(e["kpis"], "peak_reduction_at_f0_db"),
                     _num(e["kpis"], "max_abs_T_ctrl_Nm"), _num(e.get("final_truth"), "closed_loop_damping_ratio", "{:.3f}"),
                     _num(e.get("final_truth"), "tip_in_settling_time_s", "{:.3f}"), str(sv["switches"]),
                     str(sv["fallbacks"]), sv["final_set"]))  # fmt: skip
        if "kpis_fixed" in e:
            k, t = e["kpis_fixed"], e.get("final_truth_fixed")
            rows.append((f"{name} (fixed)", _num(k, "peak_reduction_db"), _num(k, "peak_reduction_at_f0_db"),
                         _num(k, "max_abs_T_ctrl_Nm"), _num(t, "closed_loop_damping_ratio", "{:.3f}"),
                         _num(t, "tip_in_settling_time_s", "{:.3f}"), "", "", (t or {}).get("parameter_set", "")))  # fmt: skip
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    return "\n".join([lines[0], "-" * len(lines[0])] + lines[1:])
