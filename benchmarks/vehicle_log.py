"""The vehicle-log issue's targets, measured.

- Round trip: the example vehicle's PRBS drive (examples/vehicle_log/vehicle.toml) simulated,
  sent as the frames of the example DBC (wheel speeds every 10 or 20 ms with 2 ms of receive
  jitter, 1 % lost frames and a 0.3 s bus-off gap; the inverter's speed and torque every 2 or
  10 ms), written as BLF, imported, identified from guesses a factor 1.6 to 2 off (no T_load:
  on-board style): errors of J2, C and the backlash against the truth, and the verdict.
- Import speed: one hour of the same drive with three messages every 10 ms (1.08 million
  frames), written with python-can's writers in every format; the time of ``import_log``.
- Replay speed: the hour's record replayed with a designed set (warm, the real-time layer
  compiled), against real time.

Usage: python benchmarks/vehicle_log.py [--quick]  (quick: a 6-minute log for the speeds)
Prints one JSON object; with --save, writes it to benchmarks/results/vehicle_log-<date>.json.
"""

from __future__ import annotations

import datetime
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cognitive import design as ds  # noqa: E402
from cognitive.identify import Record, identify  # noqa: E402
from controller.params import Envelope  # noqa: E402
from ocm.config import load_config  # noqa: E402
from ocm.jobs import canlog, logsim  # noqa: E402
from ocm.jobs.replay import replay  # noqa: E402
from sim.plant import effective_J2  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EX = ROOT / "examples" / "vehicle_log"
SMAP = canlog.load_signal_map(EX / "signals.toml")


def round_trip(cfg, tmp: Path) -> list[dict]:
    truth = logsim.simulated_truth(cfg)
    out = []
    for inverter_s in (0.002, 0.01):
        for wheel_s in (0.01, 0.02):
            spec = logsim.LogSpec(messages={
                "INV_Status": logsim.MessageTiming(inverter_s, 0.0, 0.0005, 0.0003),
                "ESP_WheelSpeeds": logsim.MessageTiming(wheel_s, 0.007, 0.005, 0.002, 0.01)}, bus_off_s=(8.0, 0.3))  # fmt: skip
            path = logsim.write_log(logsim.log_messages(truth, spec), tmp / "rt.blf")
            r = canlog.import_log(path, logsim.EV_DBC, SMAP)
            sens = cfg.sensors.model_copy(update={"w2_quantisation_rad_s": r.metadata["signals"]["w2_rad_s"]["resolution"]})
            t0 = time.perf_counter()
            res = identify(Record.from_columns(r.columns, 0.001), cfg.nominal_plant, sens, cfg.timing, load="unknown")
            true = {"J2_kgm2": effective_J2(cfg.plant), "stiffness_Nm_per_rad": cfg.plant.stiffness_Nm_per_rad,
                    "backlash_half_width_rad": cfg.plant.backlash_half_width_rad}  # fmt: skip
            err = {k: round(100.0 * (res.params[k] / v - 1.0), 3) for k, v in true.items()}
            row = {"wheel_period_ms": 1e3 * wheel_s, "inverter_period_ms": 1e3 * inverter_s, "error_percent": err,
                   "identifiable": res.identifiable, "reason": res.reason, "identify_s": round(time.perf_counter() - t0, 2),
                   "targets_met": abs(err["J2_kgm2"]) <= 2 and abs(err["stiffness_Nm_per_rad"]) <= 2
                   and abs(err["backlash_half_width_rad"]) <= 5}  # fmt: skip
            print(json.dumps(row), file=sys.stderr, flush=True)
            out.append(row)
    return out


def speeds(cfg, tmp: Path, duration_s: float) -> dict:
    long = cfg.model_copy(update={"scenario": [cfg.scenario[0].model_copy(update={"duration_s": duration_s})]})
    t0 = time.perf_counter()
    truth = logsim.simulated_truth(long)
    spec = logsim.LogSpec(messages={"INV_Status": logsim.MessageTiming(0.01, 0.0, 0.0005, 0.0003),
                                    "VCU_TorqueRequest": logsim.MessageTiming(0.01, 0.003, 0.0005, 0.0003),
                                    "ESP_WheelSpeeds": logsim.MessageTiming(0.01, 0.007, 0.005, 0.002, 0.01)})  # fmt: skip
    frames = logsim.log_messages(truth, spec)
    res = {"duration_s": duration_s, "frames": len(frames), "make_frames_s": round(time.perf_counter() - t0, 1),
           "formats": {}}  # fmt: skip
    rec = None
    for suf in logsim.LOG_SUFFIXES:
        t0 = time.perf_counter()
        path = logsim.write_log(frames, tmp / f"hour{suf}")
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = canlog.import_log(path, logsim.EV_DBC, SMAP)
        t_imp = time.perf_counter() - t0
        target = 5.0 if suf == ".mf4" else 20.0
        scaled = t_imp * 3600.0 / duration_s
        res["formats"][suf] = {"write_s": round(t_write, 2), "import_s": round(t_imp, 2), "per_hour_s": round(scaled, 2),
                               "us_per_frame": round(1e6 * t_imp / len(frames), 2), "target_per_hour_s": target,
                               "met": scaled <= target, "size_MB": round(path.stat().st_size / 1e6, 1)}  # fmt: skip
        print(suf, json.dumps(res["formats"][suf]), file=sys.stderr, flush=True)
        path.unlink()
        rec = r
    ps = ds.design_convex(ds.NominalPlant.from_plant(cfg.plant), 0.001, cfg.sensors.w2_delay_samples,
                          envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set  # fmt: skip
    replay({k: v[:2000] for k, v in rec.columns.items()}, ps)  # compile
    t0 = time.perf_counter()
    _, _, summary = replay(rec.columns, ps)
    wall = time.perf_counter() - t0
    res["replay"] = {"ticks": summary["ticks"], "wall_s": round(wall, 3), "times_real_time": round(summary["duration_s"] / wall, 1),
                     "target_times_real_time": 1000.0, "met": summary["duration_s"] / wall >= 1000.0,
                     "elapsed_s": summary["elapsed_s"]}  # fmt: skip
    return res


def main() -> None:
    quick = "--quick" in sys.argv
    cfg = load_config(EX / "vehicle.toml")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {"date": datetime.date.today().isoformat(), "round_trip": round_trip(cfg, tmp),
               "speed": speeds(cfg, tmp, 360.0 if quick else 3600.0)}  # fmt: skip
    text = json.dumps(out, indent=1)
    print(text)
    if "--save" in sys.argv:
        (ROOT / "benchmarks" / "results" / f"vehicle_log-{out['date']}.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
