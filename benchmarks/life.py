"""Long-duration benchmarks of issues 7 and 19: a vehicle's life and a fleet.

1. One vehicle, 15 years, 300 epochs of 60 s at 1 kHz (18 M ticks), adaptive OCM only
   (examples/aging.toml with 300 epochs): wall clock (issue 7: <= 60 s; issue 19: <= 10 s).
   Cold JIT caches are not included (the caches are warm after the first run of the tool).
2. The same life in the four modes (off, fixed, adaptive, oracle): the damping ratio of the
   clean tip-in probe at the end of life per mode, the fixed mode's loss and the adaptive mode's
   regret against the oracle (target: adaptive within 10 % of the oracle), the peak reduction
   kept, the shaft's damage, the oracle's designs.
3. kill -9 at a random point of a life run through the CLI, then ``--resume``: every committed
   epoch kept and the epoch tables and Zarr chunks byte-identical to a run straight through.
4. A 100-vehicle fleet (examples/fleet.toml, 100 vehicles or ``--vehicles``, 10 epochs each in
   its four modes, no end-of-line test drive) on 1 and on 2 local Dask workers: parallel
   efficiency (target >= 80 %; issue 19: 85 %) and identical results. A worker's designs use
   the CPUs it may (``OCM_DESIGN_THREADS`` caps them, reported): set it to 1 to measure the
   workers' parallel efficiency alone.

Prints JSON and writes benchmarks/results/life-<date>.json (``--parts`` runs some of them).
The life part takes about 4 minutes on 2 cores; the fleet part, with the oracle in every
vehicle's life, well over an hour (the 8-vehicle example takes 256 s on 2 workers).
"""

from __future__ import annotations

import datetime
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _life_cfg(epochs: int, modes: list[str]):
    from ocm.config import load_config

    cfg = load_config(ROOT / "examples" / "aging.toml")
    return cfg.model_copy(update={"aging": cfg.aging.model_copy(update={"epochs": epochs, "modes": modes})})


def _files(out: Path) -> dict[str, bytes]:
    fs = sorted((out / "epochs").glob("*.parquet")) + sorted(p for p in (out / "timeseries.zarr").rglob("*") if p.is_file())
    return {str(p.relative_to(out)): p.read_bytes() for p in fs}


def _machine_speed() -> float | None:
    """The tuned C reference's steps a second now (ocm.jobs.bench): this machine's speed varies
    by a factor of 2 within an hour, so every wall time here is stated beside it."""
    from ocm.jobs.bench import _tuned_c_reference

    ref = _tuned_c_reference(10**7)
    return ref["tuned_c_steps_per_s"] if ref else None


def bench_life(tmp: Path) -> dict:
    from ocm.jobs.life import run_life

    out: dict = {"tuned_c_steps_per_s_before": _machine_speed()}
    t = time.perf_counter()
    r = run_life(_life_cfg(300, ["adaptive"]), tmp / "adaptive", figures=False)
    out["adaptive_only"] = {"epochs": 300, "ticks": 300 * 60000, "wall_s": time.perf_counter() - t,
                            "target_wall_s": 10.0, "setup_s": r.summary["setup_s_this_session"],
                            "epochs_s": r.summary["epochs_s_this_session"],
                            "epoch_ticks_per_s": r.summary["epoch_ticks_per_s_this_session"], "target_epoch_ticks_per_s": 5e6,
                            "summary": r.summary["modes"]["adaptive"]}  # fmt: skip
    t = time.perf_counter()
    r = run_life(_life_cfg(300, ["off", "fixed", "adaptive", "oracle"]), tmp / "four", figures=True)
    m = r.summary["modes"]
    out["four_modes"] = {"wall_s": time.perf_counter() - t,
                         "process": "after the adaptive-only life in this process: the designs it asks again "
                                    "(the first, the adaptive mode's re-designs) are kept (setup, design_convex's memo)",
                         "drive_train": r.summary["drive_train"],
                         "regret": r.summary.get("regret"), "target_adaptive_of_oracle_damping_ratio": 0.9,
                         "damping_ratio_end": {k: v["damping_ratio_end"] for k, v in m.items()},
                         "oracle_designs": m["oracle"]["oracle_designs"], "modes": m}  # fmt: skip
    out["tuned_c_steps_per_s_after"] = _machine_speed()
    return out


def bench_kill(tmp: Path, repeats: int = 3, epochs: int = 40) -> dict:
    cfg = _life_cfg(epochs, ["fixed", "adaptive"])
    cfg_path = tmp / "kill.json"
    cfg_path.write_text(cfg.model_dump_json())
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    base = [sys.executable, "-m", "ocm.cli", "run"]
    t = time.perf_counter()
    subprocess.run(base + [str(cfg_path), "--out", str(tmp / "straight"), "--quiet", "--no-figures"], env=env, check=True)
    straight_s = time.perf_counter() - t
    ref = _files(tmp / "straight")
    rng = random.Random(0)
    trials = []
    for i in range(repeats):
        out = tmp / f"killed{i}"
        at = rng.uniform(0.15, 0.9) * straight_s
        p = subprocess.Popen(base + [str(cfg_path), "--out", str(out), "--quiet", "--no-figures"], env=env)
        time.sleep(at)
        p.send_signal(signal.SIGKILL)
        p.wait()
        man = out / "manifest.json"
        committed = json.loads(man.read_text())["committed_epochs"] if man.exists() else 0
        r = subprocess.run(base + ["--resume", str(out), "--quiet", "--no-figures"], env=env, capture_output=True, text=True)
        trials.append({"killed_after_s": at, "committed_at_kill": committed, "resume_exit": r.returncode,
                       "identical": r.returncode == 0 and _files(out) == ref})  # fmt: skip
    return {"epochs": epochs, "straight_s": straight_s, "trials": trials, "all_identical": all(x["identical"] for x in trials)}


def bench_fleet(tmp: Path, vehicles: int = 100) -> dict:
    from ocm.config import load_config
    from ocm.jobs.fleet import run_fleet

    cfg = load_config(ROOT / "examples" / "fleet.toml")
    cfg = cfg.model_copy(update={"identification": None,
                                 "monte_carlo": cfg.monte_carlo.model_copy(update={"vehicles": vehicles})})  # fmt: skip
    res, speed = {}, {}
    for w in (1, 2):
        before = _machine_speed()
        t = time.perf_counter()
        r = run_fleet(cfg, tmp / f"fleet{w}", workers=w, figures=(w == 2))
        res[w] = (time.perf_counter() - t, r)
        speed[w] = (before, _machine_speed())
    t1, t2 = res[1][0], res[2][0]
    # the machine's speed drifts by up to 2x within an hour: each run's wall time in the tuned
    # C's steps (its speed the mean of before and after the run) as well
    mean = {w: (a + b) / 2.0 if a and b else None for w, (a, b) in speed.items()}
    work = {w: res[w][0] * mean[w] if mean[w] else None for w in (1, 2)}
    same = all((tmp / "fleet1" / "runs" / r.id / "epochs").is_dir() and
               _files(tmp / "fleet1" / "runs" / r.id) == _files(tmp / "fleet2" / "runs" / r.id) for r in res[1][1].runs)  # fmt: skip
    life = res[2][1].summary.get("life", {})
    return {"vehicles": vehicles, "epochs_per_vehicle": cfg.aging.epochs, "wall_1_worker_s": t1, "wall_2_workers_s": t2,
            "design_threads": os.environ.get("OCM_DESIGN_THREADS", "default (the CPUs, at most 4)"),
            "parallel_efficiency": t1 / (2.0 * t2), "tuned_c_steps_per_s_before_after": speed,
            "parallel_efficiency_speed_normalised": work[1] / (2.0 * work[2]) if work[1] and work[2] else None,
            "target_efficiency": 0.8, "identical_on_1_and_2_workers": same,
            "life": {m: {k: v for k, v in d.items() if k in ("peak_reduction_kept", "damage_total")} for m, d in life.items()}}  # fmt: skip


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="life,kill_resume,fleet", help="comma-separated: life, kill_resume, fleet; "
                    "the parts run replace theirs in today's results file")  # fmt: skip
    ap.add_argument("--vehicles", type=int, default=100, help="the fleet part's vehicles")
    args = ap.parse_args()
    parts = args.parts.split(",")
    res_dir = ROOT / "benchmarks" / "results"
    res_dir.mkdir(parents=True, exist_ok=True)
    path = res_dir / f"life-{datetime.date.today().isoformat()}.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    out |= {"date": datetime.date.today().isoformat(), "machine_cores": os.cpu_count()}
    benches = {"life": bench_life, "kill_resume": bench_kill, "fleet": lambda tmp: bench_fleet(tmp, args.vehicles)}
    with tempfile.TemporaryDirectory() as d:
        for part in parts:
            out[part] = benches[part](Path(d))
            out.setdefault("measured_at", {})[part] = datetime.datetime.now().isoformat(timespec="seconds")
            print(json.dumps({part: out[part]}, default=str)[:2000], flush=True)
    path.write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
