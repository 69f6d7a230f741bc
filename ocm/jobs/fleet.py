"""Sweeps and fleets: one config expands into runs, executed on dask.distributed.

``[sweep]`` is a grid over dotted config paths (``"plant.stiffness_Nm_per_rad" = [150.0, 200.0]``;
list items by index, ``"scenario.0.duration_s"``); ``[monte_carlo]`` makes ``vehicles`` runs of
each grid point, vehicle i with its own seed (drawn from the experiment's seed) and a value per
path in ``parameters`` drawn from its distribution. Every run is a resolved config (no sweep,
no Monte Carlo) whose id is a hash of its JSON: the same config gives the same runs, ids and
results, on one worker or many, straight through or resumed.

:func:`run_fleet` executes them on a local cluster (``workers`` processes, one thread each) or
on the scheduler at ``scheduler`` (or ``DASK_SCHEDULER_ADDRESS``): the same code. The folder:
``fleet.json`` (the runs and their labels), ``runs/<id>/`` (each run's own results folder: a
life with its epochs and manifest, or an experiment), ``summary.json`` (distributions over the
runs), ``figures/fleet.png`` and ``report.html``. A run whose folder is complete is not run
again (``--resume``).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from cognitive.blas import single_threaded
from ocm.config import ConfigError, ExperimentConfig, format_validation_error
from ocm.jobs.experiment import run as run_experiment
from ocm.jobs.life import run_life
from ocm.plugins import import_plugins
from ocm.report.fleet import fleet_report
from ocm.store.files import ResultsFolderError, check_results_folder, config_bytes, write_atomic
from ocm.store.fleet import Run, fleet_manifest_bytes
from ocm.store.life import read_manifest
from sim.plant import IntegrationAccuracyWarning

__all__ = ["Run", "expand", "run_fleet", "FleetResults", "set_path", "get_path", "fleet_summary"]


def _key(part: str):
    return int(part) if part.isdigit() else part


def get_path(d, path: str):
    """The value at a dotted path of a config mapping (list items by index)."""
    cur = d
    for part in path.split("."):
        k = _key(part)
        try:
            cur = cur[k]
        except (KeyError, IndexError, TypeError):
            raise ConfigError(f"{path}: no such key in the configuration (at {part!r})") from None
    return cur


def set_path(d, path: str, value) -> None:
    """Set the value at a dotted path of a config mapping, in place; the path must exist."""
    parts = path.split(".")
    parent = get_path(d, ".".join(parts[:-1])) if len(parts) > 1 else d
    k = _key(parts[-1])
    try:
        parent[k]
    except (KeyError, IndexError, TypeError):
        raise ConfigError(f"{path}: no such key in the configuration (at {parts[-1]!r})") from None
    parent[k] = value


def _draw(dist, rng: np.random.Generator, current):
    if dist.kind == "normal":
        x = rng.normal(dist.mean, dist.std)
    elif dist.kind == "uniform":
        x = rng.uniform(dist.low, dist.high)
    else:
        x = dist.scale * math.exp(math.log1p(dist.rel_std) * rng.standard_normal())
    if dist.relative:
        if not isinstance(current, (int, float)) or isinstance(current, bool):
            raise ConfigError(f"a relative distribution needs a number at its path, found {current!r}")
        return float(current) * float(x)
    return float(x)


def _vehicle_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([int(seed), 0xF1EE7, i]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def _run_id(data: dict) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:12]


def expand(cfg: ExperimentConfig) -> list[Run]:
    """The runs of a sweep and/or Monte Carlo config (a plain config: itself, one run)."""
    base = cfg.model_dump(mode="json")
    base["sweep"], base["monte_carlo"] = None, None
    sweep = cfg.sweep or {}
    paths = list(sweep)
    runs = []
    inaccurate: list[tuple[int | None, str]] = []  # (vehicle, what IntegrationAccuracyWarning said)
    mc = cfg.monte_carlo
    for combo in itertools.product(*(sweep[p] for p in paths)) if paths else [()]:
        point = copy.deepcopy(base)
        for p, v in zip(paths, combo):
            set_path(point, p, v)
        for i in range(mc.vehicles) if mc is not None else [None]:
            d = copy.deepcopy(point)
            labels = {"sweep": dict(zip(paths, combo))}
            if i is not None:
                d["seed"] = _vehicle_seed(cfg.seed, i)
                rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xD157, i]))
                for p, dist in sorted(mc.parameters.items()):  # by path: the same draws whatever the file's order
                    try:
                        set_path(d, p, _draw(dist, rng, get_path(d, p)))
                    except ConfigError as e:
                        raise ConfigError(f"monte_carlo.parameters.{e}") from None
                labels["vehicle"] = i
            try:
                with warnings.catch_warnings(record=True) as said:  # said once for the fleet, below
                    warnings.simplefilter("always", IntegrationAccuracyWarning)
                    rc = ExperimentConfig.model_validate(d)
                for w in said:
                    if issubclass(w.category, IntegrationAccuracyWarning):
                        inaccurate.append((i, str(w.message)))
                    else:
                        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            except ValidationError as err:
                where = ", ".join(f"{p} = {v!r}" for p, v in labels["sweep"].items()) or "the base config"
                veh = f", vehicle {i}" if i is not None else ""
                raise ConfigError(f"the run for {where}{veh} is not a valid configuration:\n"
                                  f"{format_validation_error(err)}") from None  # fmt: skip
            runs.append(Run(_run_id(rc.model_dump(mode="json")), rc, labels))
    if inaccurate and len(runs) > 1:
        i, first = inaccurate[0]
        warnings.warn(f"{len(inaccurate)} of the {len(runs)} runs' drive trains are integrated inaccurately, the first "
                      f"({'vehicle ' + str(i) if i is not None else 'a sweep point'}): {first}",
                      IntegrationAccuracyWarning, stacklevel=2)  # fmt: skip
    elif inaccurate:
        warnings.warn(inaccurate[0][1], IntegrationAccuracyWarning, stacklevel=2)
    ids = [r.id for r in runs]
    if len(set(ids)) != len(ids):
        dup = sorted({x for x in ids if ids.count(x) > 1})
        raise ConfigError(f"the sweep gives identical runs (ids {dup}); a path is swept over equal values")
    return runs


@single_threaded
def _run_one(run_id: str, config_json: str, out: str, resume: bool, search_path: tuple[str, ...]) -> dict:
    """One run in a worker: a life (resumed when its folder holds a manifest) or an experiment;
    its plug-ins are looked up in ``search_path`` (the fleet's config folder)."""
    # a worker runs its tasks on threads, where cognitive.convex.quiet_solver cannot silence
    # cvxpy's inaccurate-solution warning (an inaccurate solution is checked like any other):
    # one filter for that message in the worker's process, as the main thread has around a design
    warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
    cfg = ExperimentConfig.model_validate_json(config_json)
    import_plugins(cfg, search_path)
    out_p = Path(out)
    t0 = time.perf_counter()
    if cfg.aging is not None:
        man = read_manifest(out_p) if resume and out_p.exists() else None
        if man is not None and man.get("complete") and (out_p / "summary.json").exists():
            summary = json.loads((out_p / "summary.json").read_text())
        else:  # fresh, or resumed from its last committed epoch
            summary = run_life(cfg, out_p, resume=man is not None, overwrite=True, figures=False,
                               search_path=search_path).summary
    else:
        if resume and (out_p / "summary.json").exists():
            summary = json.loads((out_p / "summary.json").read_text())
        else:
            summary = run_experiment(cfg, out_p, overwrite=True, figures=False, search_path=search_path).summary
    return {"id": run_id, "summary": summary, "wall_s": time.perf_counter() - t0}


@dataclass(frozen=True)
class FleetResults:
    runs: list[Run]
    summaries: dict[str, dict]
    summary: dict
    out: Path
    wall_s: float


def _client(workers: int | None, scheduler: str | None):
    from distributed import Client, LocalCluster  # (imported when a fleet runs)

    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    if address:
        return Client(address), None
    cluster = LocalCluster(n_workers=max(1, workers or os.cpu_count() or 1), threads_per_worker=1, processes=True,
                           dashboard_address=None)  # fmt: skip
    return Client(cluster), cluster


def run_fleet(cfg: ExperimentConfig, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              overwrite: bool = False, resume: bool = False, progress: bool = False, figures: bool = True,
              search_path=()) -> FleetResults:  # fmt: skip
    """Expand ``cfg`` (:func:`expand`) and run every run on dask.distributed into ``out``; the
    workers look the config's plug-ins up in ``search_path``."""
    from distributed import as_completed  # (imported when a fleet runs)

    out = Path(out)
    runs = expand(cfg)
    check_results_folder(out, overwrite or resume, ", or --resume to complete the fleet in it")
    if resume and (out / "config.json").exists():
        stored = json.loads((out / "config.json").read_text())
        if stored != cfg.model_dump(mode="json"):
            raise ResultsFolderError(f"{out} holds a fleet of another configuration; start the new one in another folder")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    write_atomic(out / "config.json", config_bytes(cfg))
    write_atomic(out / "fleet.json", fleet_manifest_bytes(runs))
    t0 = time.perf_counter()
    # dask's nanny sets OMP/MKL/OPENBLAS_NUM_THREADS=1 (and more) in this process's environment
    # for its workers and leaves them there: every process started later would inherit them
    environ = dict(os.environ)
    client, cluster = _client(workers, scheduler)
    summaries: dict[str, dict] = {}
    walls: dict[str, float] = {}
    try:
        futs = client.map(_run_one, [r.id for r in runs], [r.config.model_dump_json() for r in runs],
                          [str(out / "runs" / r.id) for r in runs], [resume] * len(runs),
                          [tuple(str(d) for d in search_path)] * len(runs), pure=False)  # fmt: skip
        bar = None
        if progress:
            from tqdm import tqdm  # (imported when a bar is shown)

            bar = tqdm(total=len(runs), unit="run", desc="fleet")
        for fut in as_completed(futs):
            res = fut.result()
            summaries[res["id"]], walls[res["id"]] = res["summary"], res["wall_s"]
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        os.environ.clear()
        os.environ.update(environ)
    wall = time.perf_counter() - t0
    summary = fleet_summary(runs, summaries)
    summary["wall_s"] = wall
    summary["run_wall_s_total"] = float(sum(walls.values()))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if figures:
        fleet_report(out, runs, summary)
    return FleetResults(runs, summaries, summary, out, wall)


def _quantiles(v: list[float]) -> dict | None:
    x = np.array([a for a in v if a is not None and math.isfinite(a)], dtype=float)
    if not x.size:
        return None
    q = np.percentile(x, [0, 10, 50, 90, 100])
    return {"n": int(x.size), "min": q[0], "p10": q[1], "median": q[2], "p90": q[3], "max": q[4], "mean": float(x.mean())}


def fleet_summary(runs: list[Run], summaries: dict[str, dict]) -> dict:
    """Distributions over the runs: for lives per mode the peak reduction at the start and the
    end of life, the share kept, the damage and the re-identifications; for experiments the
    scenarios' KPIs."""
    out: dict = {"kind": "fleet", "runs": len(runs)}
    lives = [summaries[r.id] for r in runs if summaries[r.id].get("kind") == "life"]
    if lives:
        modes = sorted({m for s in lives for m in s["modes"]})
        out["life"] = {m: {k: _quantiles([s["modes"][m].get(k) for s in lives if m in s["modes"]])
                           for k in ("peak_reduction_start_db", "peak_reduction_end_db", "peak_reduction_kept",
                                     "residual_oscillation_end_Nm", "damping_ratio_end", "probe_settling_end_s",
                                     "loss_end_db", "loss_end_damping_ratio", "damage_total", "reidentifications",
                                     "switches", "fallbacks")} for m in modes}  # fmt: skip
        regrets = [s["regret"] for s in lives if "regret" in s]
        if regrets:  # the adaptive mode's regret and the fixed mode's loss over the vehicles
            out["regret"] = {k: _quantiles([r.get(k) for r in regrets]) for k in regrets[0]}
    exps = [(r, summaries[r.id]) for r in runs if summaries[r.id].get("kind") != "life"]
    if exps:
        names = sorted({n for _, s in exps for n in s.get("scenarios", {})})
        out["scenarios"] = {n: {k: _quantiles([s["scenarios"][n]["kpis"].get(k) for _, s in exps if n in s.get("scenarios", {})])
                                for k in ("peak_reduction_db", "peak_reduction_at_f0_db", "settling_time_s")} for n in names}  # fmt: skip
    return out
