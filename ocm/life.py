"""A vehicle's life: epochs of aging with the OCM in the loop, stored so that a killed run resumes.

Per epoch (``[aging]``, :class:`ocm.config.LifeConfig`) the drive train is the aging laws'
(:func:`sim.aging.plant_at`: age, transmitted work, season, the vehicle's manufacturing
spread), and the experiment's one scenario is driven at the full rate (its seed changes per
epoch) without damping (the reference) and in each mode:

- ``fixed``: the start-of-life design, supervised (monitor and supervisor; no cognitive layer);
- ``adaptive``: the OCM, re-identifying and re-designing when its monitor asks.

The modes drive the same drive train: the wear follows the transmitted work of the drive
without damping (the damping, with G_c(1) = 0, moves no mean torque), so the lives are
identical and only the damping differs. The OCM of each mode carries over from epoch to epoch
(:class:`ocm.core.LayersState`: active set, monitor baselines, identification history).

The folder (``ocm run CONFIG --out DIR``):

- ``epochs/epoch_NNNNN.parquet``: one row per mode (:data:`EPOCH_COLUMNS`);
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
from ocm.config import ExperimentConfig, load_config
from ocm.store import config_bytes, write_atomic

__all__ = ["run_life", "LifeResults", "EPOCH_COLUMNS", "read_epochs", "fatigue_damage", "ResumeError", "MANIFEST"]

MANIFEST = "manifest.json"
FORMAT = "ocm-life/1"

#: columns of an epoch table, one row per mode
EPOCH_COLUMNS = (
    "epoch", "mode", "age_years", "km", "ambient_C", "transmitted_MJ",
    "true_J2_kgm2", "true_stiffness_Nm_per_rad", "true_backlash_half_width_rad", "true_damping_Nms_per_rad", "true_f0_hz",
    "identified_J2_kgm2", "identified_stiffness_Nm_per_rad", "identified_backlash_half_width_rad",
    "active_set", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "settling_time_s",
    "residual_oscillation_Nm", "effort_rms_Nm", "max_abs_T_ctrl_Nm", "stationary_torque_change",
    "switches", "fallbacks", "rollbacks", "reidentifications", "damage_epoch", "damage_total",
)  # fmt: skip


class ResumeError(ValueError):
    """The folder cannot be resumed (no manifest, another config, a damaged checkpoint)."""


@dataclass(frozen=True)
class LifeResults:
    config: ExperimentConfig
    summary: dict
    epochs: dict[str, np.ndarray]  # EPOCH_COLUMNS over all epochs and modes
    out: Path | None = None


@dataclass
class _ModeState:
    """What a mode carries from epoch to epoch (pickled in the checkpoint)."""

    end: object = None  # ocm.core.LayersState
    cognitive: object = None  # ocm.core.Reidentify (adaptive)
    damage: float = 0.0


def fatigue_damage(T_gear: np.ndarray, fatigue, repetitions: float = 1.0) -> float:
    """Miner's sum over the rainflow cycles of ``T_gear`` (:func:`sim.analysis.miner_sum`, on
    the signal's turning points) with the Basquin S-N curve of ``fatigue``
    (:class:`ocm.config.FatigueConfig`), times ``repetitions``."""
    from sim.analysis import miner_sum

    x = np.asarray(T_gear, dtype=float)
    if x.size < 3:
        return 0.0
    d = np.diff(x)
    keep = np.flatnonzero(d != 0.0)  # plateaus go; the turning points are where the slope changes sign
    if keep.size < 2:
        return 0.0
    s = np.sign(d[keep])
    turn = keep[1:][s[1:] != s[:-1]]
    pts = np.concatenate(([x[0]], x[turn], [x[-1]]))
    m, S, N = fatigue.sn_exponent, fatigue.reference_amplitude_Nm, fatigue.reference_cycles
    return miner_sum(pts, m) * (0.5 / S) ** m / N * repetitions  # amplitude = range / 2


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([int(seed), 0xA9E, int(epoch)]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def _band_rms(T_gear: np.ndarray, ts: float, f0: float) -> float:
    """RMS of T_gear band-passed over the first mode's band (f0/sqrt 2 .. f0 sqrt 2): the oscillation left."""
    from scipy.signal import butter, sosfiltfilt

    from ocm.kpi import band_of

    lo, hi = band_of(f0)
    sos = butter(2, [lo, min(hi, 0.45 / ts)], btype="band", fs=1.0 / ts, output="sos")
    y = sosfiltfilt(sos, np.asarray(T_gear, float) - float(np.mean(T_gear)))
    return float(np.sqrt(np.mean(y * y)))


def _table_bytes(rows: list[dict]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {c: [r[c] for r in rows] for c in EPOCH_COLUMNS}
    types = {"epoch": pa.int64(), "mode": pa.string(), "active_set": pa.string(), "switches": pa.int64(),
             "fallbacks": pa.int64(), "rollbacks": pa.int64(), "reidentifications": pa.int64()}  # fmt: skip
    table = pa.table({c: pa.array(v, type=types.get(c, pa.float64())) for c, v in cols.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def read_epochs(out: str | Path) -> dict[str, np.ndarray]:
    """The committed epochs of a life folder, all modes: column -> array (rows by epoch, mode)."""
    import pyarrow.parquet as pq

    out = Path(out)
    man = _read_manifest(out)
    if man is None:
        raise ResumeError(f"{out}: no {MANIFEST}; not a life results folder")
    tables = [pq.read_table(out / f) for f in man["epoch_files"]]
    if not tables:
        return {c: np.array([]) for c in EPOCH_COLUMNS}
    return {c: np.concatenate([t.column(c).to_numpy(zero_copy_only=False) for t in tables]) for c in EPOCH_COLUMNS}


def _read_manifest(out: Path) -> dict | None:
    p = out / MANIFEST
    if not p.exists():
        return None
    try:
        man = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ResumeError(f"{p}: cannot be read ({e})") from None
    if man.get("format") != FORMAT:
        raise ResumeError(f"{p}: format {man.get('format')!r}, expected {FORMAT!r}")
    return man


#: a hook for tests: called with (epoch, phase) at each step of the commit; may raise to stop
#: the run there as a kill would (phases: "data", "timeseries", "checkpoint", "manifest")
_commit_hook = None


def _phase(epoch: int, phase: str) -> None:
    if _commit_hook is not None:
        _commit_hook(epoch, phase)


@single_threaded
def run_life(config: ExperimentConfig | str | Path, out: str | Path, *, overwrite: bool = False, resume: bool = False,
             progress: bool = False, figures: bool = True) -> LifeResults:  # fmt: skip
    """Run (or with ``resume``, continue) the life of the experiment's vehicle into ``out``.
    ``config`` may be None with ``resume`` (the folder's ``config.json`` is used); given, it
    must be the folder's."""
    from ocm.experiment import ResultsFolderError, setup

    out = Path(out)
    if resume:
        man = _read_manifest(out)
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
        cfg = stored
    else:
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
        man = None
    if cfg.aging is None:
        raise ValueError("run_life needs an [aging] section")
    from sim.aging import vehicle_spread

    ag = cfg.aging
    law = _aging_law(ag)  # a plug-in law that cannot be loaded fails here, before anything runs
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
        su = setup(cfg, truth=law(base, ag, vehicle, 0.0, 0.0))  # the end-of-line test drive on the new vehicle
        write_atomic(setup_path, pickle.dumps(su, protocol=5))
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
        states = {m: _ModeState(cognitive=su.cognitive() if m == "adaptive" else None) for m in modes if m != "off"}
        states["off"] = _ModeState()
    epoch_files = list(man["epoch_files"]) if man is not None else []
    import zarr

    zg = zarr.open_group(str(out / "timeseries.zarr"), mode="a")
    n_sig = len(ag.timeseries_signals)
    arrays = {m: zg.require_array(m, shape=(ag.epochs, n_sig, n_dec), chunks=(1, n_sig, n_dec), dtype="float32",
                                  fill_value=np.nan) for m in modes}  # fmt: skip
    zg.attrs.update({"sample_time_s": ts * ag.timeseries_decimation, "decimation": ag.timeseries_decimation,
                     "signals": list(ag.timeseries_signals), "dims": ["epoch", "signal", "sample"]})  # fmt: skip
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=ag.epochs, initial=first, unit="epoch", desc="life")
    ages = (np.arange(ag.epochs) + 0.5) * ag.years_per_epoch
    reps = ag.repetitions(sc.duration_s)
    for e in range(first, ag.epochs):
        rows, transmitted = _epoch(cfg, su, e, float(ages[e]), transmitted, vehicle, states, reps, arrays, n_dec)
        name = f"epochs/epoch_{e:05d}.parquet"
        write_atomic(out / name, _table_bytes(rows))
        _phase(e, "data")
        # the decimated drive of each mode was written into the Zarr arrays by _epoch
        _phase(e, "timeseries")
        ck_name = f"state/epoch_{e:05d}.pkl"
        write_atomic(out / ck_name, pickle.dumps({"next_epoch": e + 1, "transmitted_MJ": transmitted, "modes": states},
                                                  protocol=5))  # fmt: skip
        _phase(e, "checkpoint")
        if name not in epoch_files:
            epoch_files.append(name)
        man_new = {"format": FORMAT, "config_sha256": hashlib.sha256(cfg_bytes).hexdigest(), "epochs": ag.epochs,
                   "committed_epochs": e + 1, "checkpoint": ck_name, "epoch_files": epoch_files,
                   "complete": e + 1 == ag.epochs}  # fmt: skip
        write_atomic(out / MANIFEST, json.dumps(man_new, indent=1).encode())
        _phase(e, "manifest")
        for old in (out / "state").glob("epoch_*.pkl"):  # older checkpoints are no longer needed
            if old.name != Path(ck_name).name:
                old.unlink(missing_ok=True)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    epochs = read_epochs(out)
    summary = life_summary(cfg, epochs)
    summary["wall_s_this_session"] = time.perf_counter() - t_wall
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if figures:
        from ocm.store import write_life_report

        write_life_report(out, cfg, summary, epochs)
    return LifeResults(cfg, summary, epochs, out)


def _aging_law(ag):
    """The aging law: :func:`sim.aging.plant_at` or the plug-in ``[aging] law`` names."""
    from sim.aging import plant_at

    if ag.law is None:
        return plant_at
    from ocm.plugins import load_callable

    return load_callable(ag.law, "aging law")


def _unpickle(path: Path):
    try:
        return pickle.loads(path.read_bytes())
    except Exception as e:  # a checkpoint from another version of the tool, or damaged
        raise ResumeError(f"{path}: cannot be loaded ({type(e).__name__}: {e}); start the run again") from None


def _epoch(cfg: ExperimentConfig, su, e: int, age: float, transmitted: float, vehicle, states: dict, reps: float,
           arrays: dict, n_dec: int) -> tuple[list[dict], float]:  # fmt: skip
    """One epoch: the aged drive train, the drive without damping and in each mode; the rows
    of the epoch table; the Zarr rows; the transmitted work after the epoch."""
    from ocm.experiment import _columns, uncontrolled
    from ocm.kpi import damping_kpis, run_settling_times
    from ocm.paper import mode_hz
    from sim.aging import ambient_temperature_C
    from sim.config import PlantConfig
    from sim.plant import effective_J2

    ag = cfg.aging
    ts = cfg.timing.sample_time_s
    plant = _aging_law(ag)(cfg.plant, ag, vehicle, age, transmitted)
    if not isinstance(plant, PlantConfig):
        from ocm.plugins import PluginError

        raise PluginError(f"aging law {ag.law!r} returned {type(plant).__name__}, not a sim.config.PlantConfig")
    seed = _epoch_seed(cfg.seed, e)
    sc = cfg.scenario[0].model_copy(update={"seed": seed})
    cfg_e = cfg.model_copy(update={"plant": plant, "seed": seed})
    off = uncontrolled(cfg_e, sc, su.ps0)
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
    for mode in ag.modes:
        st = states[mode]
        row = dict(common, mode=mode)
        if mode == "off":
            on, r = off, None
        else:
            ocm_ = su.fixed_ocm() if mode == "fixed" else dataclasses.replace(su.fixed_ocm(), cognitive=st.cognitive)
            r = ocm_.run(plant, cfg.sensors, cfg.timing, sc, seed=seed, start=st.end)
            st.end = r.end
            on = _columns(r, ts)
        believed = st.cognitive.model if st.cognitive is not None else (su.model if mode == "fixed" else None)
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
        row["residual_oscillation_Nm"] = _band_rms(on["T_gear_Nm"], ts, f0)
        row["effort_rms_Nm"] = float(np.sqrt(np.mean(Tc * Tc)))
        row["max_abs_T_ctrl_Nm"] = float(np.max(np.abs(Tc)))
        tr = r.transitions if r is not None else ()
        row["switches"] = sum(t.reason.startswith("switched to") for t in tr)
        row["fallbacks"] = sum(t.dst == "FALLBACK" for t in tr)
        row["rollbacks"] = sum(t.reason.startswith("rollback") for t in tr)
        row["reidentifications"] = sum(j.done >= 0 for j in r.jobs) if r is not None else 0
        dmg = fatigue_damage(on["T_gear_Nm"], ag.fatigue, reps)
        st.damage += dmg
        row["damage_epoch"], row["damage_total"] = dmg, st.damage
        rows.append(row)
        if mode in arrays:  # one chunk per mode and epoch: the stored signals decimated
            buf = np.full((len(ag.timeseries_signals), n_dec), np.nan, dtype=np.float32)
            for i, name in enumerate(ag.timeseries_signals):
                x = np.asarray(on[name][:: ag.timeseries_decimation], dtype=np.float32)[:n_dec]
                buf[i, : x.size] = x
            arrays[mode][e] = buf
    return rows, transmitted + work


def life_summary(cfg: ExperimentConfig, ep: dict[str, np.ndarray]) -> dict:
    """Per mode over the life: peak reduction at the start and the end (mean over the first and
    the last tenth of the epochs) and the share kept, the residual oscillation, damage, switches,
    fallbacks, re-identifications; the drive train at the start and the end."""
    out: dict = {"kind": "life", "epochs_committed": int(np.unique(ep["epoch"]).size) if ep["epoch"].size else 0,
                 "epochs": cfg.aging.epochs, "years": cfg.aging.years, "km": cfg.aging.km, "modes": {}}  # fmt: skip
    if not ep["epoch"].size:
        return out
    n = int(ep["epoch"].max()) + 1
    w = max(1, n // 10)
    for mode in cfg.aging.modes:
        sel = ep["mode"] == mode
        e = ep["epoch"][sel]
        def mean_of(col, lo, hi):
            v = ep[col][sel][(e >= lo) & (e < hi)]
            v = v[np.isfinite(v)]
            return float(np.mean(v)) if v.size else None
        start, end = mean_of("peak_reduction_db", 0, w), mean_of("peak_reduction_db", n - w, n)
        out["modes"][mode] = {
            "peak_reduction_start_db": start, "peak_reduction_end_db": end,
            "peak_reduction_kept": end / start if start and end is not None and start > 0 else None,
            "residual_oscillation_start_Nm": mean_of("residual_oscillation_Nm", 0, w),
            "residual_oscillation_end_Nm": mean_of("residual_oscillation_Nm", n - w, n),
            "settling_end_s": mean_of("settling_time_s", n - w, n),
            "damage_total": float(ep["damage_total"][sel][-1]),
            "switches": int(ep["switches"][sel].sum()), "fallbacks": int(ep["fallbacks"][sel].sum()),
            "rollbacks": int(ep["rollbacks"][sel].sum()), "reidentifications": int(ep["reidentifications"][sel].sum()),
            "final_set": str(ep["active_set"][sel][-1]),
        }  # fmt: skip
    first = ep["epoch"] == ep["epoch"].min()
    last = ep["epoch"] == ep["epoch"].max()
    out["drive_train"] = {k: {"start": float(ep[f"true_{k}"][first][0]), "end": float(ep[f"true_{k}"][last][0])}
                          for k in ("stiffness_Nm_per_rad", "backlash_half_width_rad", "damping_Nms_per_rad", "f0_hz")}  # fmt: skip
    return out
