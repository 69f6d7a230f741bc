"""The FMU issue's speed target, measured: the cost per tick of an FMU plant in the compiled
closed loop above the FMU's own work.

- the empty test FMU (a doStep that does nothing; FMI 2.0 and 3.0) in the loop without
  control: time per tick;
- the same FMU's SetReal + DoStep + GetReal calls (three inputs, four outputs: what the loop
  makes per tick) from a compiled loop of their own: the FMU's own cost;
- the overhead per tick is the difference (target <= 10 us); beside it FMPy's convenience calls
  (setReal, doStep, getReal from Python) per tick, and the two-mass FMU against the built-in
  two-mass model in the same loop.

Usage: python benchmarks/fmu.py   (prints one JSON object; --save writes benchmarks/results/fmu-<date>.json)
"""

from __future__ import annotations

import datetime
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ocm import loop as lp  # noqa: E402
from ocm.evaluate.paper import paper_setup  # noqa: E402
from ocm.jobs.fmu_build import build_fmu, parameters_for  # noqa: E402
from sim.config import DriveConfig, FmuConfig  # noqa: E402
from sim.fmu import _fmi2_do_step, _fmi2_values, _fmi3_do_step, _fmi3_values, load_fmu  # noqa: E402

N = 200_000


def fmu_plant(path, plant, timing):
    f = FmuConfig(path=str(path), torque_input="T_ref", load_input="T_load", brake_input="T_brake", motor_speed="w1",
                  wheel_speed="w2", shaft_torque="T_gear", motor_torque="T_mot", parameters=parameters_for(plant, timing))  # fmt: skip
    return plant.model_copy(update={"model": "fmu", "fmu": f})


def per_tick(plant, sensors, timing, drive, repeat=3) -> float:
    loop = lp.make_closed_loop(plant, sensors, timing, drive, None)
    lp.simulate(loop, n=1000)  # compile
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        lp.simulate(loop, n=N)
        best = min(best, time.perf_counter() - t0)
    return best / N


def raw_calls(fp, v2: bool) -> float:
    """SetReal x3, DoStep, GetReal x4 per tick from compiled code (the loop's calls, nothing else)."""
    inst = fp.instantiate(1)
    inst.initial_rows()
    SET, GET, STEP = fp.functions  # their addresses, called as the loop calls them (sim.fmu's intrinsics)
    vr = np.array(fp.vr_inputs + fp.vr_outputs, dtype=np.uint32)
    val = np.zeros(8)
    if v2:

        @njit
        def run(n, c, vr, val):
            t = 0.0
            for k in range(n):
                for j in range(3):
                    _fmi2_values(SET, c, vr.ctypes.data + 4 * j, 1, val.ctypes.data + 8 * j)
                _fmi2_do_step(STEP, c, t, 0.001, 1)
                t += 0.001
                for j in range(4):
                    _fmi2_values(GET, c, vr.ctypes.data + 4 * (3 + j), 1, val.ctypes.data + 8 * (3 + j))
    else:

        @njit
        def run(n, c, vr, val):
            t = 0.0
            fl = val.ctypes.data + 56  # 8 bytes of scratch for the three flags
            for k in range(n):
                for j in range(3):
                    _fmi3_values(SET, c, vr.ctypes.data + 4 * j, 1, val.ctypes.data + 8 * j, 1)
                _fmi3_do_step(STEP, c, t, 0.001, 1, fl, fl + 1, fl + 2, val.ctypes.data + 48)
                t += 0.001
                for j in range(4):
                    _fmi3_values(GET, c, vr.ctypes.data + 4 * (3 + j), 1, val.ctypes.data + 8 * (3 + j), 1)
    c = np.uint64(inst.addresses[0])
    run(10, c, vr, val)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        run(N, c, vr, val)
        best = min(best, time.perf_counter() - t0)
    # FMPy's convenience calls, from Python
    s = inst.slaves[0]
    set_, get_ = (s.setReal, s.getReal) if v2 else (s.setFloat64, s.getFloat64)
    ins, outs = list(fp.vr_inputs), list(fp.vr_outputs)
    t0 = time.perf_counter()
    t = 0.0
    for _ in range(20_000):
        set_(ins, [0.0, 0.0, 0.0])
        s.doStep(currentCommunicationPoint=t, communicationStepSize=0.001)
        get_(outs)
        t += 0.001
    fmpy_s = (time.perf_counter() - t0) / 20_000
    inst.free()
    return best / N, fmpy_s


def main() -> None:
    plant, sensors, timing = paper_setup()
    sensors = sensors.model_copy(update={"w2_noise_rad_s": 0.0})
    drive = DriveConfig(duration_s=N * timing.sample_time_s + 1.0)
    out = {"date": datetime.date.today().isoformat(), "ticks": N}
    with tempfile.TemporaryDirectory() as d:
        out["builtin_two_mass_us"] = round(1e6 * per_tick(plant, sensors, timing, drive), 3)
        for v in ("2.0", "3.0"):
            empty = fmu_plant(build_fmu("empty", Path(d) / f"e{v[0]}.fmu", v), plant, timing)
            two = fmu_plant(build_fmu("two_mass", Path(d) / f"t{v[0]}.fmu", v), plant, timing)
            loop_us = 1e6 * per_tick(empty, sensors, timing, drive)
            raw, fmpy_s = raw_calls(load_fmu(empty), v == "2.0")
            out[f"fmi{v[0]}"] = {"empty_fmu_in_loop_us": round(loop_us, 3), "empty_fmu_calls_us": round(1e6 * raw, 3),
                                 "overhead_us": round(loop_us - 1e6 * raw, 3), "target_overhead_us": 10.0,
                                 "met": loop_us - 1e6 * raw <= 10.0, "fmpy_convenience_calls_us": round(1e6 * fmpy_s, 2),
                                 "two_mass_fmu_in_loop_us": round(1e6 * per_tick(two, sensors, timing, drive), 3)}  # fmt: skip
            print(v, json.dumps(out[f"fmi{v[0]}"]), file=sys.stderr, flush=True)
    text = json.dumps(out, indent=1)
    print(text)
    if "--save" in sys.argv:
        (Path(__file__).resolve().parent / "results" / f"fmu-{out['date']}.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
