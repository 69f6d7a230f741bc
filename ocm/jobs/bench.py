"""The reference closed-loop workload of ``shared/bench/SPEC.md``, built through the public API
(config models -> parameter records -> compiled closed-loop runner), and its measurement.

Nothing here is a dedicated kernel: the SPEC's plant is a :class:`sim.config.PlantConfig`, its
sensors a :class:`sim.config.SensorConfig`, its driver and disturbance a
:class:`sim.config.DriveConfig`, its observer and controller a record of
:func:`controller.kernels.seed_record`, all run by :func:`ocm.loop.simulate`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

import numpy as np

from controller.kernels import seed_record
from ocm import loop as lp
from sim.config import (
    CoefficientLoadConfig,
    DriveConfig,
    MotorConfig,
    PlantConfig,
    SensorConfig,
    SinusoidDisturbance,
    TimingConfig,
    TipInProfile,
)

__all__ = ["REFERENCE", "spec_setup", "spec_batch_plants", "single_vehicle_run", "run_benchmark"]

#: reference values of SPEC.md (plain Python = C -O2 = numba, bit-identical)
REFERENCE = {
    "w1_end_20000": 11.568179718389034,
    "max_abs_T_gear_20000": 102.88353218658975,
    "batch_sum_w1_end": 12655.71732338639,
    "batch_max_max_abs_T_gear": 108.9766193752905,
    "w1_end_1e7": 11.366798503391236,
    "max_abs_T_gear_1e7": 103.32369437142178,
    "c_steps_per_s_spec": 3.0e7,
}
TOLERANCE = 1e-6


def spec_setup(duration_s: float = 1.0e4):
    """(plant, sensors, timing, drive, controller record) of the SPEC workload."""
    J1, J2 = 0.1, 0.35
    C = (2.0 * math.pi * 7.0) ** 2 * J1 * J2 / (J1 + J2)
    plant = PlantConfig(
        model="two_mass",
        J1_kgm2=J1,
        J2_kgm2=J2,
        stiffness_Nm_per_rad=C,
        damping_Nms_per_rad=0.05,
        backlash_half_width_rad=0.02,
        motor=MotorConfig(bandwidth_hz=40.0, damping_ratio=0.7),
        load=CoefficientLoadConfig(constant_Nm=5.0, linear_Nms_per_rad=0.5),
    )
    sensors = SensorConfig(w2_delay_samples=10, w2_quantisation_rad_s=0.5)
    timing = TimingConfig(sample_time_s=0.001, rk4_substeps=1)
    drive = DriveConfig(
        duration_s=duration_s,
        driver=TipInProfile(high_Nm=100.0, low_Nm=0.0, period_s=4.0, duty=0.5, ramp_s=0.0),
        disturbances=[SinusoidDisturbance(amplitude_Nm=8.0, frequency_hz=1.3)],
    )
    ctrl = seed_record(
        J1_kgm2=J1,
        J2_kgm2=J2,
        stiffness_Nm_per_rad=C,
        backlash_half_width_rad=0.02,
        L=[[0.32, -0.03], [0.013, 0.016], [-0.036, 0.01]],
        b=[-8.0, 19.2, -14.8, 3.6],
        a=[1.0, -2.3000000000000003, 1.7400000000000002, -0.43200000000000005],
        sample_time_s=0.001,
        T_ctrl_max_Nm=50.0,
    )
    return plant, sensors, timing, drive, ctrl


def spec_batch_plants(plant: PlantConfig, B: int) -> list[PlantConfig]:
    """The SPEC's batch: deterministic spread of J2, backlash and c1 (vehicle 0 nominal)."""
    i = np.arange(B)

    def u(g: float) -> np.ndarray:
        return np.fmod(i * g + 0.5, 1.0) - 0.5

    J2 = 0.35 * (1.0 + 0.4 * u(0.6180339887498949))
    phiB = 0.02 * (1.0 + 1.0 * u(0.7548776662466927))
    c1 = 0.5 * (1.0 + 0.4 * u(0.5698402909980532))
    return [
        plant.model_copy(
            update=dict(
                J2_kgm2=float(J2[j]),
                backlash_half_width_rad=float(phiB[j]),
                load=CoefficientLoadConfig(constant_Nm=5.0, linear_Nms_per_rad=float(c1[j])),
            )
        )
        for j in range(B)
    ]


def single_vehicle_run(n: int):
    """``n`` ticks of the single-vehicle SPEC workload: (loop, result, seconds)."""
    plant, sensors, timing, drive, ctrl = spec_setup()
    loop = lp.make_closed_loop(plant, sensors, timing, drive, ctrl)
    t0 = time.perf_counter()
    res = lp.simulate(loop, lp.initial_state(loop), n)
    dt = time.perf_counter() - t0
    return loop, res, dt


def _first_call_s() -> tuple[float | None, float | None]:
    """First-call time of the single-vehicle workload in a fresh process: with an empty JIT
    cache (the compile), then again in another fresh process (loaded from the cache)."""
    code = ("import time; from ocm.jobs.bench import single_vehicle_run as run; t = time.perf_counter(); run(10); "
            "print(time.perf_counter() - t)")
    times: list[float | None] = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
            times.append(float(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else None)
    return times[0], times[1]


def _c_reference(n: int) -> dict | None:
    """Compile and run the C reference (gcc -O2) if a C compiler is here."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    src = resources.files("ocm").joinpath("_reference/spec_workload.c")
    with tempfile.TemporaryDirectory() as d:
        exe = os.path.join(d, "spec_workload")
        with resources.as_file(src) as path:
            build = subprocess.run([cc, "-O2", "-o", exe, str(path), "-lm"], capture_output=True, text=True)
        if build.returncode != 0:
            return None
        best = math.inf
        w1 = mx = None
        for _ in range(3):
            out = subprocess.run([exe, str(n)], capture_output=True, text=True, check=True).stdout.split()
            w1, mx, sec = float(out[0]), float(out[1]), float(out[2])
            best = min(best, sec)
    return {"c_steps_per_s": n / best, "c_w1_end": w1, "c_max_abs_T_gear": mx, "c_compiler": os.path.basename(cc)}


#: the tuned C reference of the SPEC workload (``shared/bench/reference_c`` beside the project,
#: or the folder ``OCM_TUNED_C_DIR`` names): the speed to beat
TUNED_C_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "bench" / "reference_c"


@contextlib.contextmanager
def _tuned_c_built():
    """The tuned C reference (``sim_c.c``, gcc -O2 as its README says) built in a temporary
    folder: (its executable, its source), or None without it or without a C compiler."""
    src = Path(os.environ.get("OCM_TUNED_C_DIR", TUNED_C_DIR)) / "sim_c.c"
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None or not src.is_file():
        yield None
        return
    with tempfile.TemporaryDirectory() as tmp:
        exe = os.path.join(tmp, "sim_c")
        ok = subprocess.run([cc, "-O2", "-o", exe, str(src), "-lm"], capture_output=True, text=True).returncode == 0
        yield (exe, src) if ok else None


def _run_tuned_c(exe: str, n: int, reps: int) -> dict | None:
    """(steps per second of its best run, w1 at the end) of ``n`` steps, best of ``reps`` in
    its process; None for another sim_c than the one expected."""
    run = subprocess.run([exe, str(n), str(reps)], capture_output=True, text=True)
    try:
        out = json.loads(run.stdout)
        return {"steps_per_s": n / out["t_min"], "w1_end": out["w1_end"]}
    except (json.JSONDecodeError, KeyError, TypeError, ZeroDivisionError):
        return None


def _tuned_c_best(built: tuple | None, n: int) -> dict | None:
    """The built tuned C reference (:func:`_tuned_c_built`) run for ``n`` steps, best of 3 in
    its process: its speed, w1 at the end and its source; None without it."""
    r = _run_tuned_c(built[0], n, 3) if built else None
    if r is None:
        return None
    return {"tuned_c_steps_per_s": r["steps_per_s"], "tuned_c_w1_end": r["w1_end"], "tuned_c_source": str(built[1])}


def _tuned_c_reference(n: int) -> dict | None:
    """The tuned C reference built and run for ``n`` steps, best of 3 in its process; None
    without it or without a C compiler."""
    with _tuned_c_built() as built:
        return _tuned_c_best(built, n)


def _tuned_c_paired(exe: str, n: int, rounds: int) -> dict | None:
    """The single vehicle against the built tuned C reference in ``rounds`` alternating pairs
    (ours, then the C, ``n`` steps each): this machine's speed drifts by 10 % within a minute,
    so a ratio of runs a minute apart can be off by that much; the median of paired ratios is
    not."""
    ours, theirs = [], []
    for _ in range(rounds):
        ours.append(n / single_vehicle_run(n)[2])
        r = _run_tuned_c(exe, n, 1)
        if r is None:
            return None
        theirs.append(r["steps_per_s"])
    ratios = [a / b for a, b in zip(ours, theirs)]
    return {"speed_vs_tuned_c": float(np.median(ratios)), "speed_vs_tuned_c_rounds": [round(r, 4) for r in ratios],
            "paired_steps": n, "tuned_c_steps_per_s": max(theirs), "steps_per_s_paired_best": max(ours)}


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def run_benchmark(quick: bool = False, cold_compile: bool = True) -> dict:
    """Measure the SPEC workload; returns one JSON-serialisable dict."""
    n_single = 10**6 if quick else 10**7
    B, n_batch = (200, 10**4) if quick else (1000, 10**4)
    out: dict = {"workload": "shared/bench/SPEC.md closed loop, ts = 1 ms", "quick": quick}
    if cold_compile:
        out["compile_s"], out["first_call_s_cached"] = _first_call_s()
    loop, res, _ = single_vehicle_run(10)
    # check values at n = 20,000
    _, res, _ = single_vehicle_run(20_000)
    w1 = float(lp.plant_state(loop, res.state)[0, 0])
    mx = float(res.stats["max_abs_T_gear_Nm"][0])
    out["w1_end"] = w1
    out["max_abs_T_gear"] = mx
    # speed, single vehicle (best of 3)
    runs = [single_vehicle_run(n_single) for _ in range(3)]
    best = min(r[2] for r in runs)
    if n_single == 10**7:  # the SPEC also gives the values after 10^7 steps
        _, res_long, _ = runs[0]
        out["w1_end_1e7"] = float(lp.plant_state(loop, res_long.state)[0, 0])
        out["max_abs_T_gear_1e7"] = float(res_long.stats["max_abs_T_gear_Nm"][0])
    out["steps"] = n_single
    out["steps_per_s"] = n_single / best
    out["real_time_factor"] = out["steps_per_s"] * loop.ts
    # batch
    plant, sensors, timing, drive, ctrl = spec_setup()
    plants = spec_batch_plants(plant, 1000)
    bl = lp.make_closed_loop(plants, sensors, timing, drive, ctrl)
    res_b = lp.simulate(bl, lp.initial_state(bl), 20_000)
    out["batch_sum_w1_end"] = float(lp.plant_state(bl, res_b.state)[:, 0].sum())
    out["batch_max_max_abs_T_gear"] = float(res_b.stats["max_abs_T_gear_Nm"].max())
    bt = bl if B == 1000 else lp.make_closed_loop(plants[:B], sensors, timing, drive, ctrl)
    best_b = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        lp.simulate(bt, lp.initial_state(bt), n_batch)
        best_b = min(best_b, time.perf_counter() - t0)
    out["batch_vehicles"] = B
    out["batch_steps"] = n_batch
    out["threads"] = bt.n_threads
    out["vehicle_steps_per_s"] = B * n_batch / best_b
    # agreement with the SPEC's reference values
    checks = {
        "w1_end": _rel(w1, REFERENCE["w1_end_20000"]),
        "max_abs_T_gear": _rel(mx, REFERENCE["max_abs_T_gear_20000"]),
        "batch_sum_w1_end": _rel(out["batch_sum_w1_end"], REFERENCE["batch_sum_w1_end"]),
        "batch_max_max_abs_T_gear": _rel(out["batch_max_max_abs_T_gear"], REFERENCE["batch_max_max_abs_T_gear"]),
    }
    if "w1_end_1e7" in out:
        checks["w1_end_1e7"] = _rel(out["w1_end_1e7"], REFERENCE["w1_end_1e7"])
        checks["max_abs_T_gear_1e7"] = _rel(out["max_abs_T_gear_1e7"], REFERENCE["max_abs_T_gear_1e7"])
    out["check_rel_diff"] = checks
    out["checks_pass"] = all(v <= TOLERANCE for v in checks.values())
    c = _c_reference(n_single)
    if c is not None:
        out.update(c)
        out["speed_vs_c"] = out["steps_per_s"] / c["c_steps_per_s"]
    with _tuned_c_built() as built:  # built once: its best of 3, then the pairs
        t = _tuned_c_best(built, n_single)
        if t is not None:
            out.update(t)
            out["speed_vs_tuned_c_unpaired"] = out["steps_per_s"] / t["tuned_c_steps_per_s"]
            paired = _tuned_c_paired(built[0], n_single // 2, 3 if quick else 7)
            if paired is not None:  # the ratio reported: the median of paired runs
                out.update(paired)
    out["c_steps_per_s_spec"] = REFERENCE["c_steps_per_s_spec"]
    return out


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run_benchmark(quick="--quick" in sys.argv), indent=2))
