"""A vehicle's life: epochs of aging with the OCM in the loop, stored so that a killed run resumes.

Per epoch (``[aging]``, :class:`ocm.config.LifeConfig`) the drive train is the aging laws'
(:func:`sim.aging.plant_at`: age, transmitted work, season, the vehicle's manufacturing
spread), and the experiment's one scenario is driven at the full rate (its seed changes per
epoch) without damping (the reference) and in each mode:

- ``fixed``: the start-of-life design, supervised (monitor and supervisor; no cognitive layer);
- ``adaptive``: the OCM, re-identifying and re-designing when its monitor asks;
- ``oracle``: what a perfect cognitive layer would propose: the ``[ocm] design`` method's set
  for the true aged drive train, re-designed (a convex design warm-started from the oracle's
  last controller) whenever the truth's J2, stiffness or backlash has moved by more than
  ``oracle_threshold`` since its last design, active from each epoch's start and supervised
  on the truth (:meth:`ocm.jobs.setup.Setup.oracle_ocm`).

After each epoch's drive, a clean tip-in probe on the epoch's drive train with the set each mode
has active at the end (:func:`ocm.evaluate.life.tip_in_probe`) gives the settling time the
driver feels and its equivalent damping ratio; with an oracle in the life, every mode's loss
against it (in dB of peak reduction, in seconds of probe settling, in damping ratio) is in the
epoch table, and the summary has each mode's regret at the end of life.

The modes drive the same drive train: the wear follows the transmitted work of the drive
without damping (the damping, with G_c(1) = 0, moves no mean torque), so the lives are
identical and only the damping differs. The OCM of each mode carries over from epoch to epoch
(:class:`ocm.layers.records.LayersState`: active set, monitor baselines, the cognitive layer's
state with its identification history).

The folder (``ocm run CONFIG --out DIR``):

- ``epochs/epoch_NNNNN.parquet``: one row per mode (:data:`ocm.store.columns.EPOCH_COLUMNS`);
- ``timeseries.zarr``: per mode an array (epoch x signal x sample), the drive decimated (the
  group's attributes name the signals and the sample time);
- ``state/``: the setup (first design, OCM parts) and the checkpoint of the last committed epoch;
- ``manifest.json``: committed last in each epoch (written to a temporary file, flushed and
  renamed): what is in it is complete. ``ocm run --resume DIR`` continues after its last epoch;
  a run killed at any point and resumed writes the same bytes as one straight through;
- at the end ``summary.json``, ``figures/`` and ``report.html``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pickle
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cognitive.blas import single_threaded
from ocm.config import BUILTIN_DESIGNS, ExperimentConfig, load_config
from ocm.evaluate.kpi import damping_kpis, run_settling_times
from ocm.evaluate.life import band_rms, equivalent_damping_ratio, fatigue_damage, life_summary, tip_in_probe
from ocm.evaluate.paper import mode_hz
from cognitive import design as ds
from controller.params import ParameterSet
from ocm.jobs.setup import setup, uncontrolled
from ocm.layers.methods import as_design_result, finish_design
from ocm.layers.records import LayersState
from ocm.plugins import PluginError, import_plugins, load_callable, search_path_of
from ocm.report.life import life_report
from ocm.store.files import ResultsFolderError, config_bytes, write_atomic
from ocm.store.life import FORMAT, MANIFEST, ResumeError, epoch_table_bytes, read_epochs, read_manifest
from reflective.supervisor import off_set
from sim.aging import ambient_temperature_C, plant_at, vehicle_spread
from sim.config import PlantConfig
from sim.plant import effective_J2

__all__ = ["run_life", "LifeResults", "ResumeError"]


@dataclass(frozen=True)
class LifeResults:
    config: ExperimentConfig
    summary: dict
    epochs: dict[str, np.ndarray]  # EPOCH_COLUMNS over all epochs and modes
    out: Path | None = None


@dataclass(frozen=True)
class OracleDesign:
    """The oracle's set and the true drive train it was designed for (the design model), and
    how many designs it has made over the life."""

    parameter_set: ParameterSet
    model: ds.NominalPlant
    designs: int = 1


@dataclass(frozen=True)
class ModeState:
    """What a mode carries from epoch to epoch (a value; the checkpoint holds it): where its OCM
    left off (the cognitive layer's state included), the shaft's accumulated damage, and for
    the oracle its design."""

    end: LayersState | None = None
    damage: float = 0.0
    oracle: OracleDesign | None = None


def moved(was: ds.NominalPlant, now: ds.NominalPlant) -> float:
    """The largest relative change of J2, stiffness and backlash from ``was`` to ``now`` (the
    parameters the cognitive layer identifies)."""
    pairs = ((was.J2_kgm2, now.J2_kgm2), (was.stiffness_Nm_per_rad, now.stiffness_Nm_per_rad),
             (was.backlash_half_width_rad, now.backlash_half_width_rad))  # fmt: skip
    return max(abs(b / a - 1.0) if a > 0 else (math.inf if b > 0 else 0.0) for a, b in pairs)


def oracle_design(su, truth: PlantConfig, prev: OracleDesign | None) -> OracleDesign:
    """The oracle's set for ``truth``: ``prev`` while the truth is within ``oracle_threshold``
    of the model it was designed for; else a new design by the setup's method on the truth (a
    convex design starts from ``prev``'s controller, as the cognitive layer's re-design from the
    active set does). A design that does not hold the dead-zone condition leaves damping off,
    as the OCM would."""
    cfg = su.config
    nominal = ds.NominalPlant.from_plant(truth)
    if prev is not None and moved(prev.model, nominal) <= cfg.aging.oracle_threshold:
        return prev
    ts, N = cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples
    frames = cfg.sensors.w2_frame_period_samples
    warm = cfg.ocm.design == "convex" and prev is not None and prev.parameter_set.id != "off"
    # the built-in designs are deterministic: kept per process (a resumed life, a fleet's vehicles
    # on the same drive train), keyed by all they depend on (not pareto: its target and
    # objectives are the method's own; not a plug-in)
    cacheable = cfg.ocm.design in BUILTIN_DESIGNS and cfg.ocm.design != "pareto"
    key = (cfg.ocm.design, nominal, ts, N, frames, su.envelope, prev.parameter_set.id if warm else None, cfg.w2_deadband_quantum)
    ps = _ORACLE_DESIGNS.get(key) if cacheable else None
    if ps is None:
        if warm:
            r = ds.design_convex(nominal, ts, N, start=prev.parameter_set.controller, envelope=su.envelope,
                                 frame_period_samples=frames)  # fmt: skip
            r = finish_design(su.design, r, nominal)  # as the setup's method gives its sets
        else:
            r = as_design_result(su.design(nominal, ts, N, su.envelope), cfg.ocm.design)
        ps = r.parameter_set
        dz = getattr(r.report, "dead_zone", None) or {}
        if dz and not dz.get("met", True):
            ps = off_set(ps)
        if cacheable:
            if len(_ORACLE_DESIGNS) > 256:
                _ORACLE_DESIGNS.clear()
            _ORACLE_DESIGNS[key] = ps
    return OracleDesign(ps, nominal, (prev.designs if prev is not None else 0) + 1)


_ORACLE_DESIGNS: dict = {}

#: what an epoch reads of its drive without damping (its KPIs' reference, the transmitted work,
#: the off mode's row), beside the signals it stores
_OFF_RECORD = ("T_driver_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_load_Nm", "w2_rad_s")


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([int(seed), 0xA9E, int(epoch)]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def _open_folder(config, out: Path, overwrite: bool, resume: bool) -> tuple[ExperimentConfig, dict | None]:
    """The life's config and the folder's manifest (None: a fresh start, the folder emptied of a
    previous life's files with ``overwrite``); :class:`ResumeError` or :class:`ResultsFolderError`
    when the folder cannot be used so."""
    if not resume:
        cfg = config if isinstance(config, ExperimentConfig) else load_config(config)
        if out.exists() and not out.is_dir():
            raise ResultsFolderError(f"{out} exists and is not a folder")
        if out.exists() and any(out.iterdir()):
            if not overwrite:
                raise ResultsFolderError(f"{out} exists and is not empty; pass --overwrite to write into it, "
                                         "or --resume to continue the life run in it")  # fmt: skip
            for name in ("epochs", "timeseries.zarr", "state", "figures", MANIFEST, "summary.json", "report.html"):
                p = out / name
                shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
        return cfg, None
    man = read_manifest(out)
    if man is None and not (out / "config.json").is_file():
        raise ResumeError(f"{out}: no {MANIFEST}; nothing to resume (start it with ocm run CONFIG --out {out})")
    # no manifest but the run's config: it was stopped before its first epoch was committed,
    # so it starts again from the beginning (nothing committed is lost)
    try:
        stored = ExperimentConfig.model_validate_json((out / "config.json").read_bytes())
    except ValueError as e:  # pydantic's ValidationError is one
        raise ResumeError(f"{out}/config.json is not a valid configuration of this version: {e}") from None
    if config is not None:
        cfg = config if isinstance(config, ExperimentConfig) else load_config(config)
        if config_bytes(cfg) != config_bytes(stored):
            raise ResumeError(f"{out} holds a run of another configuration; resume it without a config, "
                              "or start the new one in another folder")  # fmt: skip
    return stored, man


@single_threaded
def run_life(config: ExperimentConfig | str | Path | None, out: str | Path, *, overwrite: bool = False,
             resume: bool = False, progress: bool = False, figures: bool = True, search_path=None,
             on_commit=None) -> LifeResults:  # fmt: skip
    """Run (or with ``resume``, continue) the life of the experiment's vehicle into ``out``.

    Parameters
    ----------
    config
        The configuration or its TOML file; may be None with ``resume`` (the folder's
        ``config.json`` is used); given, it must be the folder's.
    out
        The life's folder (see the module docstring).
    overwrite, resume
        Write into a folder that is not empty; continue the life in it.
    progress, figures
        Show a progress bar; draw the figures and write the report at the end.
    search_path
        Where the config's plug-ins are looked up (default: the config file's folder).
    on_commit
        Called with (epoch, phase) at each step of an epoch's commit ("data", "timeseries",
        "checkpoint", "manifest"); it may raise to stop the run there, as a kill would (tests).

    Returns
    -------
    LifeResults
    """
    out = Path(out)
    cfg, man = _open_folder(config, out, overwrite, resume)
    if search_path is None:
        search_path = search_path_of(config) if isinstance(config, (str, Path)) else ()
    import_plugins(cfg, search_path)  # before the setup's checkpoint is read: it may name them
    if cfg.aging is None:
        raise ValueError("run_life needs an [aging] section")
    ag = cfg.aging
    law = _aging_law(ag, search_path)  # a plug-in law that cannot be loaded fails here, before anything runs
    for d in ("epochs", "state"):
        (out / d).mkdir(parents=True, exist_ok=True)
    cfg_bytes = config_bytes(cfg)
    if man is None:
        write_atomic(out / "config.json", cfg_bytes)
    vehicle = vehicle_spread(ag.spread, cfg.seed)
    base = cfg.plant
    t_wall = time.perf_counter()
    setup_path = out / "state" / "setup.pkl"
    if man is not None and setup_path.exists():
        su = _unpickle(setup_path)
    else:
        # a life of the mode off alone (a baseline) needs no first design
        cfg_su = cfg if any(m != "off" for m in ag.modes) else cfg.model_copy(update={"ocm": cfg.ocm.model_copy(update={"mode": "off"})})
        su = setup(cfg_su, truth=law(base, ag, vehicle, 0.0, 0.0), search_path=search_path)  # the end-of-line test drive
        write_atomic(setup_path, pickle.dumps(su, protocol=5))
    t_setup = time.perf_counter() - t_wall  # (the test drive and the first design; 0 when resumed)
    sc = cfg.scenario[0]
    ts = cfg.timing.sample_time_s
    n_ticks = int(round(sc.duration_s / ts))
    n_dec = -(-n_ticks // ag.timeseries_decimation)
    modes = list(ag.modes)
    if man is not None and man["committed_epochs"] > 0:
        ck = _unpickle(out / man["checkpoint"])
        first, transmitted, states = ck["next_epoch"], ck["transmitted_MJ"], ck["modes"]
    else:
        first, transmitted = 0, 0.0
        states = {m: ModeState() for m in modes}
    epoch_files = list(man["epoch_files"]) if man is not None else []
    import zarr  # (imported when a life runs)

    zg = zarr.open_group(str(out / "timeseries.zarr"), mode="a")
    n_sig = len(ag.timeseries_signals)
    arrays = {m: zg.require_array(m, shape=(ag.epochs, n_sig, n_dec), chunks=(1, n_sig, n_dec), dtype="float32",
                                  fill_value=np.nan) for m in modes}  # fmt: skip
    zg.attrs.update({"sample_time_s": ts * ag.timeseries_decimation, "decimation": ag.timeseries_decimation,
                     "signals": list(ag.timeseries_signals), "dims": ["epoch", "signal", "sample"]})  # fmt: skip
    bar = None
    if progress:
        from tqdm import tqdm  # (imported when a bar is shown)

        bar = tqdm(total=ag.epochs, initial=first, unit="epoch", desc="life")
    ages = (np.arange(ag.epochs) + 0.5) * ag.years_per_epoch
    reps = ag.repetitions(sc.duration_s)
    t_epochs = time.perf_counter()
    for e in range(first, ag.epochs):
        rows, transmitted = _epoch(cfg, su, law, e, float(ages[e]), transmitted, vehicle, states, reps, arrays, n_dec)
        name = f"epochs/epoch_{e:05d}.parquet"
        write_atomic(out / name, epoch_table_bytes(rows))
        if on_commit is not None:
            on_commit(e, "data")
        # the decimated drive of each mode was written into the Zarr arrays by _epoch
        if on_commit is not None:
            on_commit(e, "timeseries")
        ck_name = f"state/epoch_{e:05d}.pkl"
        write_atomic(out / ck_name, pickle.dumps({"next_epoch": e + 1, "transmitted_MJ": transmitted, "modes": states},
                                                  protocol=5))  # fmt: skip
        if on_commit is not None:
            on_commit(e, "checkpoint")
        if name not in epoch_files:
            epoch_files.append(name)
        man_new = {"format": FORMAT, "config_sha256": hashlib.sha256(cfg_bytes).hexdigest(), "epochs": ag.epochs,
                   "committed_epochs": e + 1, "checkpoint": ck_name, "epoch_files": epoch_files,
                   "complete": e + 1 == ag.epochs}  # fmt: skip
        write_atomic(out / MANIFEST, json.dumps(man_new, indent=1).encode())
        if on_commit is not None:
            on_commit(e, "manifest")
        for old in (out / "state").glob("epoch_*.pkl"):  # older checkpoints are no longer needed
            if old.name != Path(ck_name).name:
                old.unlink(missing_ok=True)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    t_epochs = time.perf_counter() - t_epochs
    epochs = read_epochs(out)
    summary = life_summary(cfg, epochs)
    if su.damping_off is not None:  # why the damped modes start (and the fixed one stays) off
        summary["damping_off"] = su.damping_off
    summary["wall_s_this_session"] = time.perf_counter() - t_wall
    # the epochs' own speed: the vehicle's simulated ticks a second (an epoch's drive counted once,
    # whatever the modes: 300 epochs of 60 s are 18 M ticks)
    n_run = ag.epochs - first
    summary["setup_s_this_session"], summary["epochs_s_this_session"] = t_setup, t_epochs
    summary["epoch_ticks_per_s_this_session"] = n_run * n_ticks / t_epochs if n_run and t_epochs > 0 else None
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if figures:
        life_report(out, cfg, summary, epochs)
    return LifeResults(cfg, summary, epochs, out)


def _aging_law(ag, search_path=()):
    """The aging law: :func:`sim.aging.plant_at` or the plug-in ``[aging] law`` names."""
    if ag.law is None:
        return plant_at
    return load_callable(ag.law, "aging law", search_path)


def _unpickle(path: Path):
    try:
        return pickle.loads(path.read_bytes())
    except Exception as e:  # a checkpoint from another version of the tool, or damaged
        raise ResumeError(f"{path}: cannot be loaded ({type(e).__name__}: {e}); start the run again") from None


def _epoch(cfg: ExperimentConfig, su, law, e: int, age: float, transmitted: float, vehicle, states: dict, reps: float,
           arrays: dict, n_dec: int) -> tuple[list[dict], float]:  # fmt: skip
    """One epoch: the aged drive train, the drive without damping and in each mode; the rows
    of the epoch table; the Zarr rows; the transmitted work after the epoch."""
    ag = cfg.aging
    ts = cfg.timing.sample_time_s
    plant = law(cfg.plant, ag, vehicle, age, transmitted)
    if not isinstance(plant, PlantConfig):
        raise PluginError(f"aging law {ag.law!r} returned {type(plant).__name__}, not a sim.config.PlantConfig")
    seed = _epoch_seed(cfg.seed, e)
    sc = cfg.scenario[0].model_copy(update={"seed": seed})
    cfg_e = cfg.model_copy(update={"plant": plant, "seed": seed})
    off = uncontrolled(cfg_e, sc, su.ps0, record=_OFF_RECORD + tuple(ag.timeseries_signals))
    f0 = mode_hz(plant, off["T_gear_Nm"], ts)
    inertias = (plant.J1_kgm2, effective_J2(plant))
    T, w2 = off["T_gear_Nm"], off["w2_rad_s"]
    work = float(np.sum(np.abs(T * w2))) * ts * reps / 1.0e6  # MJ the gears transmit in this epoch
    common = {"epoch": e, "age_years": age, "km": (e + 1) * ag.km_per_epoch, "ambient_C": ambient_temperature_C(ag.temperature, age),
              "transmitted_MJ": transmitted + work, "true_J2_kgm2": effective_J2(plant),
              "true_stiffness_Nm_per_rad": plant.stiffness_Nm_per_rad,
              "true_backlash_half_width_rad": plant.backlash_half_width_rad,
              "true_damping_Nms_per_rad": plant.damping_Nms_per_rad, "true_f0_hz": f0}  # fmt: skip
    rows = []
    memo: dict = {}  # the reference's spectrum and settling, once for all modes
    ends: dict[str, ParameterSet] = {}  # the set each mode has active at the end of the drive
    for mode in ag.modes:
        st = states[mode]
        row = dict(common, mode=mode)
        orc, believed, designs = None, None, 0  # believed: the model the mode's set is for
        if mode == "off":
            on, r = off, None
        elif mode == "oracle":
            orc = oracle_design(su, plant, st.oracle)
            designs = orc.designs - (st.oracle.designs if st.oracle is not None else 0)
            r = su.oracle_ocm(orc.parameter_set, plant).run(plant, cfg.sensors, cfg.timing, sc, seed=seed)
            on, believed = r.columns(), plant
        else:
            vehicle_ocm = su.fixed_ocm() if mode == "fixed" else dataclasses.replace(su.fixed_ocm(), cognitive=su.cognitive())
            r = vehicle_ocm.run(plant, cfg.sensors, cfg.timing, sc, seed=seed, start=st.end)
            on, believed = r.columns(), (r.end.cognitive.model if mode == "adaptive" else su.model)
        ends[mode] = r.end.supervisor_state.active if r is not None else off_set(su.ps0)
        row["oracle_designs"] = designs
        row.update({"identified_J2_kgm2": effective_J2(believed) if believed is not None else math.nan,
                    "identified_stiffness_Nm_per_rad": believed.stiffness_Nm_per_rad if believed is not None else math.nan,
                    "identified_backlash_half_width_rad": believed.backlash_half_width_rad if believed is not None else math.nan,
                    "active_set": r.active_ids[-1] if r is not None and r.active_ids else "off"})  # fmt: skip
        if mode == "off":  # no reduction against itself; its settling is the uncontrolled one
            row.update({n: math.nan for n in ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
                                              "stationary_torque_change")})  # fmt: skip
            stl = run_settling_times(off, ts, f0, inertias, memo)
            row["settling_time_s"] = float(stl.max()) if stl.size else math.nan
        else:
            k = damping_kpis(off, on, ts, f0, inertias, reference_memo=memo)
            row.update({n: k[n] for n in ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db",
                                          "settling_time_s", "stationary_torque_change")})  # fmt: skip
        Tc = on["T_ctrl_Nm"]
        row["residual_oscillation_Nm"] = band_rms(on["T_gear_Nm"], ts, f0)
        row["effort_rms_Nm"] = float(np.sqrt(np.mean(Tc * Tc)))
        row["max_abs_T_ctrl_Nm"] = float(np.max(np.abs(Tc)))
        tr = r.transitions if r is not None else ()
        row["switches"] = sum(t.reason.startswith("switched to") for t in tr)
        row["fallbacks"] = sum(t.dst == "FALLBACK" for t in tr)
        row["rollbacks"] = sum(t.reason.startswith("rollback") for t in tr)
        row["reidentifications"] = sum(j.done >= 0 for j in r.jobs) if r is not None else 0
        dmg = fatigue_damage(on["T_gear_Nm"], ag.fatigue, reps)
        # the oracle starts each epoch afresh with its set; the others carry their OCM over
        states[mode] = ModeState(r.end if r is not None and mode != "oracle" else st.end, st.damage + dmg, orc)
        row["damage_epoch"], row["damage_total"] = dmg, states[mode].damage
        rows.append(row)
        if mode in arrays:  # one chunk per mode and epoch: the stored signals decimated
            buf = np.full((len(ag.timeseries_signals), n_dec), np.nan, dtype=np.float32)
            for i, name in enumerate(ag.timeseries_signals):
                x = np.asarray(on[name][:: ag.timeseries_decimation], dtype=np.float32)[:n_dec]
                buf[i, : x.size] = x
            arrays[mode][e] = buf
    probe = tip_in_probe(plant, cfg.sensors, cfg.timing, ends, f0, seed=seed)
    for row in rows:
        row["probe_settling_s"] = probe[row["mode"]]
        row["probe_damping_ratio"] = equivalent_damping_ratio(probe[row["mode"]], f0)
    ref = next((x for x in rows if x["mode"] == "oracle"), None)
    for row in rows:  # the loss against the oracle (positive: worse than it)
        has = ref is not None  # (off has no peak reduction: its loss in dB is NaN)
        row["loss_peak_reduction_db"] = ref["peak_reduction_db"] - row["peak_reduction_db"] if has else math.nan
        row["loss_probe_settling_s"] = row["probe_settling_s"] - ref["probe_settling_s"] if has else math.nan
        row["loss_damping_ratio"] = ref["probe_damping_ratio"] - row["probe_damping_ratio"] if has else math.nan
    return rows, transmitted + work
