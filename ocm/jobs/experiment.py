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
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cognitive import design as ds
from cognitive.blas import single_threaded
from cognitive.pareto import OBJECTIVES
from controller.params import Envelope, ParameterSet
from ocm.config import ConfigError, ExperimentConfig, load_config
from ocm.evaluate.kpi import damping_kpis, settled_within
from ocm.evaluate.paper import mode_hz, tip_in_drive, tip_in_residual, with_and_without
from ocm.jobs.setup import Setup, drifted, jsonable, setup, uncontrolled
from ocm.layers.records import Injection, SupervisedRun
from ocm.plugins import import_plugins, search_path_of
from ocm.report import write_report
from ocm.report.results import results_figures
from ocm.store.events import write_events
from ocm.store.files import ParameterSetFileError, ResultsFolderError, check_results_folder, read_parameter_set, write_text
from ocm.store.tables import write_table
from reflective.gate import Candidate
from reflective.supervisor import off_set
from sim.plant import effective_J2

__all__ = ["run", "Results", "ScenarioResult", "write_results", "ResultsFolderError", "Setup"]


@dataclass(frozen=True)
class ScenarioResult:
    name: str
    kpis: dict
    signals: dict[str, np.ndarray]  # with the OCM (the mode's run), ocm.store.columns.TIMESERIES_COLUMNS
    uncontrolled: dict[str, np.ndarray]
    fixed: dict[str, np.ndarray] | None = None  # adaptive mode: the first design kept fixed
    run: SupervisedRun | None = None  # the mode's run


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
        ps = design(nominal, ts, N, env).parameter_set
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
    try:
        ps = read_parameter_set(path)
    except ParameterSetFileError as e:
        raise ConfigError(f"candidate file {e}") from None
    return Candidate.from_parameter_set(ps), ps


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


@single_threaded
def run(config: ExperimentConfig | str | Path, out: str | Path | None = None, *, overwrite: bool = False,
        progress: bool = False, figures: bool = True, source: Path | None = None,
        search_path=None) -> Results:  # fmt: skip
    """Run an experiment.

    Parameters
    ----------
    config
        The configuration, or the path of its TOML file.
    out
        The results folder to write (see the module docstring and DESIGN.md): ``config.json``,
        ``summary.json``, ``timeseries/<scenario>.parquet``,
        ``timeseries/uncontrolled/<scenario>.parquet``, ``events.parquet``,
        ``paramsets/<id>.json``, ``identification.json``, ``figures/*.png`` and ``report.html``;
        None: nothing is written.
    overwrite
        Write into a folder that is not empty.
    progress
        Show a progress bar.
    figures
        Draw the figures.
    source
        The config file (its folder resolves candidate files and plug-ins).
    search_path
        Where plug-ins are looked up (default: the config file's folder).

    Returns
    -------
    Results
    """
    if not isinstance(config, ExperimentConfig):
        source = Path(config)
        config = load_config(config)
    cfg = config
    if out is not None:
        out = Path(out)
        check_results_folder(out, overwrite)
    search_path = search_path_of(source) if search_path is None and source is not None else tuple(search_path or ())
    import_plugins(cfg, search_path)
    # candidate files are read before anything is computed: a bad one fails at once
    files = {(i, j): _file_candidate(_resolve(Path(c.path), source)) for i, sc in enumerate(cfg.scenario)
             for j, c in enumerate(sc.candidates) if c.kind == "file"}  # fmt: skip
    su = setup(cfg, search_path=search_path)
    timings = dict(su.timings)
    psets: dict[str, ParameterSet] = {su.ps0.id: su.ps0}
    summary: dict = {"mode": cfg.ocm.mode, "design": cfg.ocm.design, "first_mode_hz": su.nominal.f0_hz,
                     "initial_set": su.ps0.id, "design_model": dataclasses.asdict(su.nominal), "scenarios": {}}  # fmt: skip
    if su.report is not None:
        summary["design_report"] = su.report.as_dict()
    if su.damping_off is not None:
        summary["damping_off"] = su.damping_off
    if su.pareto is not None:
        _pareto_summary(summary, su.pareto, su.ps0, su.pareto_used)
    if su.identification_doc is not None:
        summary["identification"] = {k: su.identification_doc[k]
                                     for k in ("params", "std_errors", "fit_percent", "identifiable", "elapsed_s")}  # fmt: skip
    ts = cfg.timing.sample_time_s
    bar = None
    if progress:
        from tqdm import tqdm  # (imported when a bar is shown)

        total = sum(round(s.duration_s / ts) for s in cfg.scenario) * (3 if cfg.ocm.mode == "adaptive" else 2)
        bar = tqdm(total=total, unit="tick", unit_scale=True, desc="ocm run")
    results: dict[str, ScenarioResult] = {}
    events: list[dict] = []
    for i_sc, sc in enumerate(cfg.scenario):
        t0 = time.perf_counter()
        injections = _injections(cfg, su, i_sc, sc, files, psets)
        entry, results[sc.name] = _scenario(cfg, su, sc, injections, psets, bar.update if bar is not None else None)
        summary["scenarios"][sc.name] = entry
        timings[f"scenario {sc.name}"] = time.perf_counter() - t0
        events += _events(sc.name, results[sc.name].run, ts)
    if bar is not None:
        bar.close()
    fault_report = _fault_report(summary["scenarios"])
    if fault_report is not None:
        summary["fault_report"] = fault_report
    summary["timings_s"] = timings  # wall clock of the steps (figures and report: written after)
    summary = jsonable(summary)
    res = Results(cfg, summary, results, events, psets, su.identification, su.report, out, su.pareto, su.pareto_used)
    if out is not None:
        write_results(res, out, su.identification_doc, figures=figures)
    return res


def _injections(cfg: ExperimentConfig, su: Setup, i_sc: int, sc, files: dict, psets: dict) -> list[Injection]:
    """The scenario's faults and candidates (the candidates' sets are added to ``psets``)."""
    ts, N = cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples
    injections = [Injection(f.time_s, fault=f.kind, duration_s=f.duration_s, value=f.value) for f in sc.faults]
    for j, c in enumerate(sc.candidates):
        if c.kind == "file":
            cand, ps = files[(i_sc, j)]
        else:
            cand, ps = _candidate(c.kind, su.ps0, su.nominal, ts, N, su.envelope, su.design)
        if ps is not None:
            psets[ps.id] = ps
        injections.append(Injection(c.time_s, candidate=cand))
    return injections


def _scenario(cfg: ExperimentConfig, su: Setup, sc, injections: list, psets: dict, progress) -> tuple[dict, ScenarioResult]:
    """One scenario: the drive without control, with the OCM in the config's mode (in adaptive
    mode also the first design kept fixed), their KPIs and the summary's entry; the sets the
    cognitive layer designed are added to ``psets``."""
    oc, ts = cfg.ocm, cfg.timing.sample_time_s
    ps0 = su.ps0
    changes = tuple((d.time_s, drifted(cfg.plant, d)) for d in sc.drift)
    common = dict(seed=cfg.seed, plant_changes=changes, progress=progress, injections=tuple(injections))
    fixed_ocm = su.fixed_ocm()
    off = uncontrolled(cfg, sc, ps0, changes, progress)
    fixed_run = None
    if oc.mode == "off":  # the supervisor runs, OFF throughout (faults and candidates are logged)
        main = fixed_ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, enabled=False, **common)
    elif oc.mode == "fixed":
        main = fixed_ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, **common)
    else:
        main = dataclasses.replace(fixed_ocm, cognitive=su.cognitive()).run(cfg.plant, cfg.sensors, cfg.timing, sc, **common)
        fixed_run = fixed_ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, **common)
        for ps_, _, _ in main.end.cognitive.designs.values():
            psets[ps_.id] = ps_
    on = main.columns()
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
        fixed = fixed_run.columns()
        entry["kpis_fixed"] = _kpis(off, fixed, ts, f0_sc, inertias)
        after = _after_last_switch(cfg, main, changes, off, on, fixed)
        if after is not None:
            entry["after_last_switch"] = after
    if oc.mode != "off":
        truth = changes[-1][1] if changes else cfg.plant
        last = main.active_ids[-1] if main.active_ids else None
        # damping off at the end (a fallback, a set rejected): the probe is the drive train's own
        final = off_set(ps0) if last == "off" else psets.get(last)
        f0_end = mode_hz(truth, off["T_gear_Nm"][-round(min(10.0, sc.duration_s / 2) / ts):], ts)
        entry["final_truth"] = _probe(truth, final or ps0, cfg, f0_end)
        if fixed_run is not None:
            entry["final_truth_fixed"] = _probe(truth, ps0, cfg, f0_end)
    if main.faults:
        entry["faults"] = _fault_rows(main, ts, oc.T_ctrl_max_Nm)
    return entry, ScenarioResult(sc.name, k, on, off, fixed, main)


def _after_last_switch(cfg: ExperimentConfig, main: SupervisedRun, changes, off: dict, on: dict, fixed: dict) -> dict | None:
    """The KPIs of the OCM and of the fixed first design from the last switch to the end (at
    least 4 s of it), on the drive train as it is after the last drift before the switch."""
    ts = cfg.timing.sample_time_s
    sw = [t.tick for t in main.transitions if t.reason.startswith("switched to")]
    if not sw or (off["t_s"].size - sw[-1]) * ts < 4.0:
        return None
    k0 = sw[-1]
    now = [p for t, p in changes if t <= k0 * ts]
    truth = now[-1] if now else cfg.plant
    f0_now = mode_hz(truth, off["T_gear_Nm"][k0:], ts)
    inr = (truth.J1_kgm2, effective_J2(truth))
    return {"from_s": k0 * ts, "f0_hz": f0_now, "adaptive": _kpis(_after(off, k0), _after(on, k0), ts, f0_now, inr),
            "fixed": _kpis(_after(off, k0), _after(fixed, k0), ts, f0_now, inr)}  # fmt: skip


def _fault_report(scenarios: dict) -> dict | None:
    """Over the scenarios' injected faults: how many were detected (FALLBACK), how fast, whether
    T_ctrl stayed finite and inside the envelope, how many recovered; None without faults."""
    rows = [r | {"scenario": n} for n, e in scenarios.items() for r in e.get("faults", ())]
    if not rows:
        return None
    lat = [r["fallback_latency_ms"] for r in rows if r["fallback_latency_ms"] is not None]
    return {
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


def _pareto_summary(summary: dict, pareto, ps0: ParameterSet, used) -> None:
    summary["pareto"] = {"objectives": list(pareto.names), "settings": list(pareto.settings), "F": pareto.F.tolist(),
                         "front": pareto.front.tolist(), "chosen": int(pareto.chosen),
                         "target": dict(zip(OBJECTIVES, pareto.target.as_array().tolist())),
                         "sets": [p.id for p in pareto.sets], "design_used": ps0.id, "design_used_objectives": used}  # fmt: skip


def _probe(truth, ps: ParameterSet, cfg: ExperimentConfig, f0: float) -> dict:
    """The active set at the end of a scenario on the drive train as it is then: the damping
    ratio of its mode in the linearised loop, the modulus margin and the settling time after a
    clean tip-in (the seed's measure, without the uneven pedal), whether it settled within the
    probe, and the oscillation left at the probe's end (:func:`tip_in_residual`), with and
    without control."""
    rep = ds.design_report(ps, {"truth": ds.NominalPlant.from_plant(truth)})
    drive = tip_in_drive()
    off, on, k = with_and_without(truth, cfg.sensors, cfg.timing, drive, ps, seed=cfg.seed, f0_hz=f0)
    ts, inertias = cfg.timing.sample_time_s, (truth.J1_kgm2, effective_J2(truth))
    n, tip = on["T_gear_Nm"].size, int(round(drive.driver.points[-1][0] / ts))

    def settled(t: float) -> bool | None:
        return settled_within(t, n, tip, ts, f0)

    linear = ("the plant's own two-mass model" if truth.model == "two_mass" else
              f"the two-mass keys of [plant] (the design model; a {truth.model} plant has no linear model here)")  # fmt: skip
    return {"parameter_set": ps.id, "f0_hz": f0, "closed_loop_damping_ratio": rep.drive_train_damping[0],
            "modulus_margin": rep.modulus_margin[0], "tip_in_settling_time_s": k["settling_time_s"],
            "tip_in_settling_time_uncontrolled_s": k["settling_time_uncontrolled_s"],
            "tip_in_settled": settled(k["settling_time_s"]),
            "tip_in_settled_uncontrolled": settled(k["settling_time_uncontrolled_s"]),
            "tip_in_residual_Nm": tip_in_residual(on, ts, f0, inertias),
            "tip_in_residual_uncontrolled_Nm": tip_in_residual(off, ts, f0, inertias),
            "sources": {"closed_loop_damping_ratio": linear, "modulus_margin": linear,
                        "tip_in_settling_time_s": "measured on the plant: a clean tip-in simulated on it",
                        "kpis": "measured on the plant: the scenario's recorded shaft torque"}}  # fmt: skip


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


def write_results(res: Results, out: Path, ident_doc: dict | None, figures: bool = True) -> None:
    """Write :class:`Results` into ``out`` (created if needed): the config, the parameter sets,
    the identification, the time series, the events, the figures, the summary and the report."""
    out = Path(out)
    for sub in ("timeseries", "timeseries/uncontrolled", "paramsets", "figures"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    cfg = res.config
    write_text(out / "config.json", json.dumps(cfg.model_dump(mode="json"), indent=2))
    for ps in res.parameter_sets.values():
        write_text(out / "paramsets" / f"{ps.id}.json", ps.model_dump_json(indent=2))
    if ident_doc is not None:
        write_text(out / "identification.json", json.dumps(ident_doc, indent=2))
    for name, sr in res.scenarios.items():
        write_table(out / "timeseries" / f"{name}.parquet", sr.signals)
        write_table(out / "timeseries" / "uncontrolled" / f"{name}.parquet", sr.uncontrolled)
        if sr.fixed is not None:
            (out / "timeseries" / "fixed").mkdir(exist_ok=True)
            write_table(out / "timeseries" / "fixed" / f"{name}.parquet", sr.fixed)
    write_events(out / "events.parquet", res.events)
    if figures:
        results_figures(res, out / "figures")
    write_text(out / "summary.json", json.dumps(res.summary, indent=2))
    write_report(out)
