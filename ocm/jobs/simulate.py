"""Open-loop simulation of a config's scenarios, and the demo run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cognitive import design as ds
from cognitive import linear as lin
from controller.params import DampingController, Envelope, ObserverParams, ParameterSet
from ocm import loop as lp
from ocm.config import ExperimentConfig, OCMConfig
from ocm.evaluate.kpi import damping_kpis
from ocm.evaluate.paper import paper_runs, paper_setup
from ocm.evaluate.tune import TARGETS
from ocm.jobs.bench import spec_setup
from ocm.layers.methods import design_method
from ocm.report.figures import plot_root_locus, plot_spectrum, plot_time_series
from ocm.store.columns import DRIVE_RECORD
from sim.analysis import oscillation_rms
from sim.plant import first_mode_hz

__all__ = ["run_open_loop", "run_paper_design", "run_spec_demo", "write_csv"]


def write_csv(path: Path, t_s: np.ndarray, signals: dict[str, np.ndarray], lane: int = 0) -> None:
    """Write one vehicle's recorded signals with a header line of column names."""
    names = ["t_s", *signals]
    data = np.column_stack([t_s, *(signals[n][:, lane] for n in signals)])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.10g")


def _summary(res: lp.SimResult, ts: float, f0: float, t0_s: float) -> dict:
    tg = res.signals["T_gear_Nm"][:, 0]
    dur = tg.size * ts
    return {
        "max_abs_T_gear_Nm": float(res.stats["max_abs_T_gear_Nm"][0]),
        "oscillation_rms_T_gear_Nm": oscillation_rms(tg, ts, f0, min(t0_s, 0.5 * dur)),
        "max_abs_T_ctrl_Nm": float(res.stats["max_abs_T_ctrl_Nm"][0]),
    }


def run_open_loop(cfg: ExperimentConfig, out: Path | None = None, decimation: int = 1) -> dict:
    """Simulate each scenario without damping control; per scenario a summary (and a CSV)."""
    f0 = first_mode_hz(cfg.plant)
    result: dict = {"first_mode_hz": f0, "scenarios": {}}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    for sc in cfg.scenario:
        loop = lp.make_closed_loop(cfg.plant, cfg.sensors, cfg.timing, sc, None, seed=cfg.seed)
        res = lp.simulate(loop, record=DRIVE_RECORD)
        result["scenarios"][sc.name] = _summary(res, cfg.timing.sample_time_s, f0, 0.0)
        if out is not None and decimation >= 1:
            sig = {k: v[::decimation] for k, v in res.signals.items()}
            write_csv(out / f"{sc.name}.csv", res.t_s[::decimation], sig)
    return result


def run_paper_design(out: Path, method: str = OCMConfig.model_fields["design"].default) -> dict:
    """The paper scenario: the design of ``method`` (default: the OCM's default, ``[ocm]
    design``, see :mod:`ocm.layers.methods`, with the w2 deadband on the wheel speed's quantum
    as the OCM's sets get it by default, ``[ocm] w2_deadband``) for the paper plant with its 100 Nm envelope, then
    the seed's drive without and with it on the nonlinear loop. Writes summary.json (the
    method, KPIs against the targets, the design report), paramsets/<id>.json, CSV time series
    and figures (time series like the seed's Fig. 6/7, spectrum like Fig. 8, root locus like
    Fig. 5)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    (out / "paramsets").mkdir(exist_ok=True)
    plant, sensors, timing = paper_setup()
    ts, N = timing.sample_time_s, sensors.w2_delay_samples
    nominal = ds.NominalPlant.from_plant(plant)
    design = design_method(method, w2_quantum_rad_s=sensors.w2_quantisation_rad_s)(nominal, ts, N, Envelope(T_ctrl_max_Nm=100.0))
    ps, rep = design.parameter_set, design.report
    (out / "paramsets" / f"{ps.id}.json").write_text(ps.model_dump_json(indent=2))
    off, on, k = paper_runs(plant, sensors, timing, ps)
    for name, sig in (("without_control", off), ("with_control", on)):
        write_csv(out / f"{name}.csv", sig["t_s"], {a: b[:, None] for a, b in sig.items() if a != "t_s"})
    summary = {
        "scenario": "paper: 7 Hz first mode, 40 Hz torque loop, 10-tick CAN delay, w2 quantised to 0.5 rad/s",
        "method": design.method,
        "parameter_set": ps.id,
        "kpis": k,
        "targets": TARGETS,
        "design_report": rep.as_dict(),
    }
    fig = out / "figures"
    plot_time_series(off, on, fig / "time_series.png", "paper scenario: uneven tip-ins, zero crossings, braking")
    plot_spectrum(off, on, ts, k["f0_hz"], fig / "spectrum.png")
    pl = lin.plant_linear(nominal.J1_kgm2, nominal.J2_kgm2, nominal.stiffness_Nm_per_rad, nominal.damping_Nms_per_rad,
                          nominal.motor_bandwidth_hz, nominal.motor_damping_ratio, 0.0, ts)  # fmt: skip
    plot_root_locus(pl, ps, fig / "root_locus.png")
    # the seed's literal structure (real zeros near the origin, three fast real poles) with the
    # same observer: its best gain at a modulus margin of 0.5, and its root locus
    L = np.vstack([np.asarray(ps.observer.L), [ps.observer.L_load]])
    c_lit, scan = ds.design_root_locus(nominal, ts, L, N)
    lit = ps.model_copy(update={"id": ps.id + "-seed-literal", "controller": c_lit})
    rep_lit = ds.design_report(lit, {"nominal": nominal})
    summary["seed_literal_structure"] = {"drive_train_damping": rep_lit.drive_train_damping[0],
                                         "modulus_margin": rep_lit.modulus_margin[0],
                                         "controller": c_lit.model_dump()}  # fmt: skip
    plot_root_locus(pl, lit, fig / "root_locus_seed_literal.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def run_spec_demo(out: Path) -> dict:
    """The SPEC drive train, 24 s, without and with the SPEC's observer and controller: CSV time
    series, KPIs in summary.json, and figures (time series, spectrum, root locus)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    plant, sensors, timing, drive, ctrl = spec_setup(duration_s=24.0)
    f0 = first_mode_hz(plant)
    ts = timing.sample_time_s
    summary: dict = {"first_mode_hz": f0}
    runs = {}
    for name, c in (("without_control", None), ("with_control", ctrl)):
        loop = lp.make_closed_loop(plant, sensors, timing, drive, c)
        res = lp.simulate(loop, record=DRIVE_RECORD)
        summary[name] = _summary(res, ts, f0, 4.0)
        write_csv(out / f"{name}.csv", res.t_s, res.signals)
        runs[name] = {k: v[:, 0] for k, v in res.signals.items()} | {"t_s": res.t_s}
    a, b = summary["without_control"], summary["with_control"]
    summary["oscillation_reduction_db"] = float(
        20.0 * np.log10(a["oscillation_rms_T_gear_Nm"] / b["oscillation_rms_T_gear_Nm"])
    )
    summary["kpis"] = damping_kpis(runs["without_control"], runs["with_control"], ts, f0)
    # the SPEC's G_c in the structural form, for the linear analysis
    ps = ParameterSet(
        id="spec", sample_time_s=ts, provenance="shared/bench/SPEC.md (a speed workload, not a design)",
        observer=ObserverParams(J1_kgm2=plant.J1_kgm2, J2_kgm2=plant.J2_kgm2,
                                stiffness_Nm_per_rad=plant.stiffness_Nm_per_rad,
                                backlash_half_width_rad=plant.backlash_half_width_rad, delay_samples=10,
                                L=((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))),
        controller=DampingController(num=(-8.0, 11.2, -3.6), den=(1.0, -2.3000000000000003, 1.7400000000000002,
                                                                     -0.43200000000000005)),
    )  # fmt: skip
    pl = lin.plant_linear(plant.J1_kgm2, plant.J2_kgm2, plant.stiffness_Nm_per_rad, plant.damping_Nms_per_rad,
                          plant.motor.bandwidth_hz, plant.motor.damping_ratio, 0.5, ts)  # fmt: skip
    model = lin.loop_model(pl, ps)
    zd = lin.drive_train_mode(pl, ps)
    summary["linear"] = {
        "drive_train_damping": float(lin.damping_ratio(zd, ts)),
        "drive_train_frequency_hz": float(lin.mode_frequency_hz(zd, ts)),
        "modulus_margin": lin.modulus_margin(model),
        "observer_spectral_radius": lin.observer_spectral_radius(ps),
    }
    fig = out / "figures"
    plot_time_series(runs["without_control"], runs["with_control"], fig / "time_series.png",
                     "SPEC drive train, 7 Hz, backlash, 10-tick CAN delay")  # fmt: skip
    plot_spectrum(runs["without_control"], runs["with_control"], ts, f0, fig / "spectrum.png")
    plot_root_locus(pl, ps, fig / "root_locus.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
