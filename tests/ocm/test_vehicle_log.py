"""Vehicle logs (``ocm import``, identification from logs, ``ocm replay``): simulated drives sent
as the frames of the example EV's DBC, written with python-can's writers in every format, read
back; the round trip simulate -> log -> import -> identify -> design -> replay; bad inputs."""

from __future__ import annotations

import contextlib
import json
import types
import math
from pathlib import Path

import can
import numpy as np
import pytest
from typer.testing import CliRunner

from cognitive.identify import Record, identify
from controller import rt
from ocm import loop as lp
from ocm.cli import app
from ocm.config import load_config
from ocm.jobs import canlog, logsim
from ocm.jobs.replay import ReplayError, replay
from sim.plant import effective_J2

ROOT = Path(__file__).resolve().parents[2]
EX = ROOT / "examples" / "vehicle_log"
SMAP = canlog.load_signal_map(EX / "signals.toml")


def spec(wheel_s=0.02, inverter_s=0.002, bus_off=(8.0, 0.3)):
    return logsim.LogSpec(messages={
        "INV_Status": logsim.MessageTiming(inverter_s, 0.0, 0.0005, 0.0003),
        "ESP_WheelSpeeds": logsim.MessageTiming(wheel_s, 0.007, 0.005, 0.002, 0.01),
    }, bus_off_s=bus_off)  # fmt: skip


@pytest.fixture(scope="module")
def cfg():
    return load_config(EX / "vehicle.toml")


@pytest.fixture(scope="module")
def vehicle_set(cfg):
    """The default design on the example vehicle, with the 100 Nm envelope (one per module)."""
    from cognitive import design as ds
    from controller.params import Envelope

    return ds.design_convex(ds.NominalPlant.from_plant(cfg.plant), 0.001, cfg.sensors.w2_delay_samples,
                            envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set  # fmt: skip


@pytest.fixture(scope="module")
def truth(cfg):
    return logsim.simulated_truth(cfg)


@pytest.fixture(scope="module")
def logs(truth, tmp_path_factory):
    """The same frames in every format python-can writes (and MF4)."""
    d = tmp_path_factory.mktemp("logs")
    frames = logsim.log_messages(truth, spec(inverter_s=0.01))
    return frames, {suf: logsim.write_log(frames, d / f"drive{suf}") for suf in logsim.LOG_SUFFIXES}


def test_every_format_imports_the_same_record(logs):
    frames, paths = logs
    recs = {suf: canlog.import_log(p, logsim.EV_DBC, SMAP) for suf, p in paths.items()}
    ref = recs[".blf"]
    for suf, r in recs.items():
        for col in ("w1_rad_s", "T_mot_Nm", "w2_rad_s", "w2_valid", "w2_frame", "w1_frame"):
            # the formats keep the time to ns (BLF), us (candump, TRC) or, in ASC, as an offset from
            # a header time of day to the second: a frame on a tick's edge may fall one tick apart
            a, b = ref.columns[col], r.columns[col]
            n = min(a.size, b.size)
            same = np.mean((a[:n] == b[:n]) | (np.isnan(a[:n]) & np.isnan(b[:n])))
            assert same > (0.97 if suf == ".asc" else 0.999), (suf, col, same)
        for col in ("w1_rad_s", "w2_rad_s"):
            m, s = ref.metadata["signals"][col], r.metadata["signals"][col]
            assert (m["frames"], m["lost"], m["stale"], len(m["gaps"])) == (s["frames"], s["lost"], s["stale"], len(s["gaps"]))
    # epoch timestamps, as loggers write them
    assert abs(ref.metadata["start_epoch_s"] - logsim.LogSpec().epoch_s) < 0.01
    assert sum(1 for f in frames if f.arbitration_id == 0x1A0) == ref.metadata["signals"]["w2_rad_s"]["frames"]


def test_a_dbc_that_spells_its_units_otherwise_imports_the_same_record(logs, tmp_path):
    """German and other spellings DBC files use ("U/min", "Km/h ", "N m") read as rpm, km/h and
    Nm: the same record as the example DBC's; a unit that is none of them is still named."""
    _, paths = logs
    text = Path(logsim.EV_DBC).read_text()
    other = text.replace('"rpm"', '"U/min"').replace('"km/h"', '"Km/h "').replace('"Nm"', '"N m"')
    assert other != text
    (tmp_path / "de.dbc").write_text(other)
    a = canlog.import_log(paths[".blf"], logsim.EV_DBC, SMAP)
    b = canlog.import_log(paths[".blf"], tmp_path / "de.dbc", SMAP)
    for col in ("w1_rad_s", "T_mot_Nm", "w2_rad_s", "w2_valid"):
        assert np.array_equal(a.columns[col], b.columns[col], equal_nan=True), col
    (tmp_path / "odd.dbc").write_text(text.replace('"rpm"', '"Umdrehungen"'))
    with pytest.raises(canlog.LogImportError, match="unknown speed unit 'Umdrehungen'"):
        canlog.import_log(paths[".blf"], tmp_path / "odd.dbc", SMAP)


def test_import_measures_timing_and_holds_values_from_arrival(logs, truth):
    frames, paths = logs
    r = canlog.import_log(paths[".blf"], logsim.EV_DBC, SMAP)
    c, meta = r.columns, r.metadata["signals"]
    w2m = meta["w2_rad_s"]
    assert w2m["period_s"] == pytest.approx(0.02, rel=0.01) and w2m["jitter_s"] > 0.0
    # resolution: 0.03125 km/h at the wheel, referred to the motor
    assert w2m["resolution"] == pytest.approx(0.03125 / 3.6 / 0.3 * 9.0, rel=1e-12)
    assert meta["w1_rad_s"]["resolution"] == pytest.approx(0.5 * 2 * math.pi / 60, rel=1e-12)
    # frames lost at random (1 %) and in the bus-off gap of 0.3 s: 15 frames of 20 ms
    esp = [f.timestamp for f in frames if f.arbitration_id == 0x1A0]
    sent = round((esp[-1] - esp[0]) / 0.02) + 1  # between the first and the last received
    assert w2m["lost"] == sent - w2m["frames"] and w2m["lost"] >= 15
    assert any(abs(g[0] - 8.0) < 0.05 and g[1] > 0.3 for g in w2m["gaps"])
    k = np.arange(c["t_s"].size)
    gap = (k > 8080) & (k < 8290)
    assert np.all(c["w2_valid"][gap] == 0.0) and np.all(np.isnan(c["w1_rad_s"][gap]))
    # a value arrives at its receive tick and is held: compare with the truth at the send tick
    t0 = r.metadata["start_epoch_s"] - logsim.LogSpec().epoch_s
    arr = np.flatnonzero(c["w2_frame"] > 0)
    send = np.floor((arr * 0.001 + t0 - 0.007) / 0.02 + 0.5) * 0.02 + 0.007  # the frame's send time
    true_w2 = truth["w2"][np.floor(send / 0.001 + 1e-9).astype(int)]
    assert np.max(np.abs(c["w2_rad_s"][arr] - np.abs(true_w2))) <= w2m["resolution"]
    held = c["w2_rad_s"][arr[10] : arr[11]]
    assert np.all(held == held[0])


def test_alive_counter_marks_stale_and_lost_frames(truth, tmp_path):
    frames = logsim.log_messages(truth, spec(bus_off=None))
    esp = [f for f in frames if f.arbitration_id == 0x1A0]
    base = canlog.import_log(logsim.write_log(frames, tmp_path / "a.trc"), logsim.EV_DBC, SMAP).metadata
    # the sender repeats one frame unchanged 2 ms later (a stale value), and three frames vanish
    rep = esp[100]
    dup = can.Message(timestamp=rep.timestamp + 0.002, arbitration_id=rep.arbitration_id, is_extended_id=False,
                      data=rep.data)  # fmt: skip
    gone = {id(f) for f in esp[300:303]}
    edited = sorted([f for f in frames if id(f) not in gone] + [dup], key=lambda f: f.timestamp)
    r = canlog.import_log(logsim.write_log(edited, tmp_path / "b.trc"), logsim.EV_DBC, SMAP)
    m, m0 = r.metadata["signals"]["w2_rad_s"], base["signals"]["w2_rad_s"]
    assert (m["stale"], m0["stale"]) == (1, 0)
    assert m["lost"] == m0["lost"] + 3
    # the frame ages are measured on the fresh frames (a stale repeat 2 ms after its frame is no slot)
    assert m["lateness"]["estimated"] and "w2_late_samples" in r.columns
    # the stale frame's arrival is not a new sample
    assert r.columns["w2_frame"].sum() == m0["frames"] - 3 - 0 * m["stale"] - (m0["frames"] - np.sum(
        canlog.import_log(tmp_path / "a.trc", logsim.EV_DBC, SMAP).columns["w2_frame"]))


@pytest.mark.parametrize("wheel_s", [0.01, 0.02])
def test_round_trip_identifies_the_drive_train(cfg, truth, tmp_path, wheel_s):
    """Simulate, log (wheel speeds every 10 or 20 ms, the inverter every 2 ms), import,
    identify: J2 and C within 2 %, the backlash within 5 % (the issue's targets)."""
    path = logsim.write_log(logsim.log_messages(truth, spec(wheel_s)), tmp_path / "d.blf")
    r = canlog.import_log(path, logsim.EV_DBC, SMAP)
    rec = Record.from_columns(r.columns, 0.001)
    sens = cfg.sensors.model_copy(update={"w2_quantisation_rad_s": r.metadata["signals"]["w2_rad_s"]["resolution"]})
    res = identify(rec, cfg.nominal_plant, sens, cfg.timing, load="unknown")
    p = res.params
    assert p["J2_kgm2"] == pytest.approx(effective_J2(cfg.plant), rel=0.02)
    assert p["stiffness_Nm_per_rad"] == pytest.approx(cfg.plant.stiffness_Nm_per_rad, rel=0.02)
    assert p["backlash_half_width_rad"] == pytest.approx(cfg.plant.backlash_half_width_rad, rel=0.05)
    assert res.identifiable


def test_run_of_a_record_is_per_tick_step(vehicle_set):
    ps = vehicle_set
    rng = np.random.default_rng(1)
    U = np.column_stack([rng.normal(50, 3, 700), rng.normal(50, 3, 700), (rng.random(700) > 0.1) * 1.0,
                         (rng.random(700) > 0.5) * 1.0, rng.normal(20, 10, 700), rng.normal(20, 10, 700),
                         np.where(rng.random(700) > 0.2, rng.integers(0, 20, 700), np.nan)])  # fmt: skip
    U[300, 0] = np.nan
    layer = rt.make_realtime(ps, w2_jitter_samples=5)
    a, b = rt.initial_rt_state(layer), rt.initial_rt_state(layer)
    Y, E = rt.run(layer, a, U[:400])
    Y2, E2 = rt.run(layer, a, U[400:])
    ref = np.array([rt.step(layer, b, u).copy() for u in U])
    np.testing.assert_array_equal(np.vstack([Y, Y2]), ref)
    np.testing.assert_array_equal(a.S, b.S)


def test_replay_reproduces_the_closed_loop(cfg, vehicle_set):
    """Replayed on the signals its controller saw in a closed-loop run, a set commands exactly
    the T_ctrl that run recorded (the real-time layer is a function of its inputs)."""
    ps = vehicle_set
    names = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_driver_Nm", "T_ctrl_Nm", "T_gear_hat_Nm")
    res = lp.simulate(lp.make_closed_loop(cfg.plant, cfg.sensors, cfg.timing, cfg.scenario[0], ps, seed=3), record=names)
    s = {k: v[:, 0] for k, v in res.signals.items()}
    cols = {"t_s": res.t_s, "w1_rad_s": s["w1_meas_rad_s"], "w2_rad_s": s["w2_meas_rad_s"], "w2_valid": s["w2_valid"],
            "T_mot_Nm": s["T_mot_est_Nm"], "T_ref_Nm": s["T_driver_Nm"]}  # fmt: skip
    ticks, periods, summary = replay(cols, ps)
    np.testing.assert_array_equal(ticks["T_ctrl_Nm"], s["T_ctrl_Nm"])
    np.testing.assert_array_equal(ticks["T_gear_hat_Nm"], s["T_gear_hat_Nm"])
    assert summary["faults_s"] == {} and periods["t_s"].size == math.ceil(res.t_s.size / 100)
    with pytest.raises(ReplayError, match="sampled every"):
        replay(cols | {"t_s": res.t_s * 2}, ps)


def _ocm(*args, cwd):
    """``ocm ARGS`` in this process (typer's CliRunner; a subprocess costs seconds of imports),
    from ``cwd``: (returncode, stdout, stderr)."""
    with contextlib.chdir(cwd):
        r = CliRunner().invoke(app, [str(a) for a in args])
    return types.SimpleNamespace(returncode=r.exit_code, stdout=r.stdout, stderr=r.stderr)


@pytest.mark.slow
def test_cli_round_trip(tmp_path, truth):
    """ocm import -> identify -> design -> replay on a candump log, with the files they write."""
    log = logsim.write_log(logsim.log_messages(truth, spec()), tmp_path / "drive.log")
    r = _ocm("import", log, "--dbc", EX / "ev.dbc", "--signals", EX / "signals.toml", "--out", "drive.parquet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "ESP_WheelSpeeds" in r.stdout and (tmp_path / "drive.json").is_file()
    r = _ocm("identify", "drive.parquet", "--config", EX / "vehicle.toml", "--out", "ident", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "ident" / "identification.json").read_text())
    assert doc["from_import"]["w2_quantisation_rad_s"] == pytest.approx(0.03125 / 3.6 / 0.3 * 9.0)
    r = _ocm("design", EX / "vehicle.toml", "--identification", "ident/identification.json", "--out", "set.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # the set's model is the identified one: its J2 the estimated effective inertia (the
    # vehicle of the road load counted once)
    from controller.params import ParameterSet

    ps = ParameterSet.model_validate_json((tmp_path / "set.json").read_text())
    assert ps.observer.J2_kgm2 == pytest.approx(doc["params"]["J2_kgm2"], rel=1e-12)
    assert ps.observer.stiffness_Nm_per_rad == pytest.approx(doc["params"]["stiffness_Nm_per_rad"], rel=1e-12)
    r = _ocm("replay", "drive.parquet", "--params", "set.json", "--out", "replay", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "replay" / "replay.json").read_text())
    # the bus-off gap (0.3 s from 8 s) is the only fault, and the data after it is no drift
    assert set(summary["faults_s"]) == {"nonfinite_input"} and 0.2 <= summary["faults_s"]["nonfinite_input"] <= 0.5
    # open loop the set closes no loop: the faults that blame it are not judged (the undamped
    # car's record keeps the replayed set at its limit, which closed loop would be set_unstable)
    assert summary["faults_not_judged_open_loop"] == ["set_unstable", "oscillation_growth"]
    assert summary["ticks"] == 19998 and summary["first_drift_s"] is None
    assert (tmp_path / "replay" / "figures" / "replay.png").is_file()


def test_design_takes_the_identified_model_as_the_ocm_does(cfg, tmp_path):
    """`ocm design --identification`: the estimated J2 is the effective wheel-side inertia, so
    with a road load lumped into [nominal]'s J2 the vehicle is counted once (the set's observer
    has the estimated inertia), and an identification that says not identifiable is refused."""
    from cognitive.identify import IdentificationError
    from ocm.jobs.design import design_file

    c = cfg.model_copy(update={"nominal": cfg.nominal_plant.model_copy(update={"load": cfg.plant.load})})
    est = {"J2_kgm2": 1.75, "stiffness_Nm_per_rad": 155.0, "backlash_half_width_rad": 0.021}
    (tmp_path / "id.json").write_text(json.dumps({"params": est, "identifiable": {"value": True, "reason": ""}}))
    design_file(c, tmp_path / "set.json", tmp_path / "id.json")
    from controller.params import ParameterSet

    ps = ParameterSet.model_validate_json((tmp_path / "set.json").read_text())
    assert ps.observer.J2_kgm2 == pytest.approx(1.75, rel=1e-12) and ps.observer.stiffness_Nm_per_rad == 155.0
    (tmp_path / "no.json").write_text(json.dumps({"params": est, "identifiable": {"value": False, "reason": "loose"}}))
    with pytest.raises(IdentificationError, match="not designing on it"):
        design_file(c, tmp_path / "set2.json", tmp_path / "no.json")
    assert not (tmp_path / "set2.json").exists()


# --- bad input: a clear message, exit 2, nothing written ---------------------------------------


@pytest.fixture(scope="module")
def small_log(truth, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    return d, logsim.write_log(logsim.log_messages({k: v[:3000] if np.ndim(v) else v for k, v in truth.items()},
                                                   spec(bus_off=None)), d / "ok.blf")  # fmt: skip


def _bad(args, cwd, match):
    out = Path(cwd) / "out.parquet"
    r = _ocm("import", *args, "--out", out, cwd=cwd)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert match in r.stderr, r.stderr
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_bad_signal_map_and_dbc(small_log):
    d, log = small_log
    text = (EX / "signals.toml").read_text()
    cases = {
        "unknown key": text.replace("[motor_speed]", "[motor_speed]\nsignl = 1"),
        "has no signal 'INV_Speed'": text.replace('"INV_MotorSpeed"', '"INV_Speed"'),
        "unknown speed unit 'furlong/s'": text.replace('signal = "INV_MotorSpeed"', 'signal = "INV_MotorSpeed"\nunit = "furlong/s"'),
        "referral.gear_ratio": text.replace("gear_ratio = 9.0", "gear_ratio = -9.0"),
        "not valid TOML": text + "\n[[[",
        # wheel speeds from two messages: the error says what to name instead
        "signals = ['ESP_WheelSpeed_RL']": text.replace('"ESP_WheelSpeed_RR"', '"INV_DcCurrent"'),
    }  # fmt: skip
    for match, body in cases.items():
        (d / "map.toml").write_text(body)
        _bad([log, "--dbc", EX / "ev.dbc", "--signals", d / "map.toml"], d, match)
    (d / "broken.dbc").write_text("BO_ 1 X: 8 Y\n SG_ a : 0|99@1+ (1,0) [0|1] \"\" Z\n")
    _bad([log, "--dbc", d / "broken.dbc", "--signals", EX / "signals.toml"], d, "broken.dbc")


def test_bad_logs(small_log, truth):
    d, log = small_log
    args = ["--dbc", EX / "ev.dbc", "--signals", EX / "signals.toml"]
    frames = list(can.LogReader(str(log)))
    # no frames of a mapped message
    logsim.write_log([f for f in frames if f.arbitration_id != 0x1A0], d / "nowheel.blf")
    _bad([d / "nowheel.blf", *args], d, "0 frame(s) of message ESP_WheelSpeeds")
    # time going backwards (frame 1001)
    back = [can.Message(timestamp=f.timestamp - (2.0 if i == 1000 else 0.0), arbitration_id=f.arbitration_id,
                        data=f.data, is_extended_id=False) for i, f in enumerate(frames)]  # fmt: skip
    logsim.write_log(back, d / "back.log")
    _bad([d / "back.log", *args], d, "frame 1001")
    # truncated, and not of the format
    blob = log.read_bytes()
    (d / "cut.blf").write_bytes(blob[: len(blob) // 2])
    _bad([d / "cut.blf", *args], d, "truncated")
    asc = logsim.write_log(frames, d / "ok.asc").read_text()
    (d / "cut.asc").write_text(asc[: len(asc) // 2])
    _bad([d / "cut.asc", *args], d, "truncated")
    (d / "junk.blf").write_bytes(b"not a log " * 50)
    _bad([d / "junk.blf", *args], d, "not a readable BLF log")
    (d / "junk.mf4").write_bytes(b"not a log " * 50)
    _bad([d / "junk.mf4", *args], d, "not a readable MF4 file")
    _bad([d / "missing.trc", *args], d, "no such log file")
    _bad([d / "x.csv", *args], d, "unknown log format")


def test_column_decoder_equals_cantools():
    """The vectorised decode of the DBC's integer signals (both byte orders, signed and not)
    gives cantools' values on every frame."""
    import cantools

    db = cantools.database.load_file(str(logsim.EV_DBC))
    rng = np.random.default_rng(0)
    for m in db.messages:
        data = rng.integers(0, 256, (3000, 8), dtype=np.uint8)
        names = [s.name for s in m.signals]
        got = canlog.decode_columns(m, data, names)
        ref = [m.decode(bytes(r), decode_choices=False) for r in data]
        for s in names:
            np.testing.assert_array_equal(got[s], [r[s] for r in ref], err_msg=f"{m.name}.{s}")


def test_frame_lateness_against_the_senders_schedule():
    """A sender every 20 ms by a clock 50 ppm fast against the logger's, a transport delay of
    4 ms, a jitter uniform in 0 .. 3 ms, 2 % of the frames lost: each frame's lateness within
    0.1 ms of its jitter above the window's earliest; irregular timing has no schedule."""
    rng = np.random.default_rng(5)
    j = np.arange(3000)[rng.random(3000) > 0.02]
    jit = rng.uniform(0.0, 0.003, j.size)
    t = 100.0 + 0.004 + 0.02 * (1.0 + 50e-6) * j + jit
    late, info = canlog.frame_lateness(t)
    assert info["estimated"] and info["sender_period_s"] == pytest.approx(0.02 * (1.0 + 50e-6), rel=1e-5)
    from scipy.ndimage import minimum_filter1d

    want = jit - minimum_filter1d(jit, 2 * canlog.LATENESS_WINDOW_FRAMES + 1, mode="nearest")
    assert np.max(np.abs(late - want)) < 1e-4 and np.all(late >= 0.0)
    assert info["lateness_max_s"] == pytest.approx(0.003, abs=2e-4) and info["lateness_p50_s"] == pytest.approx(0.0015, abs=2e-4)
    # event-triggered frames (intervals of 1 - 30 ms) and a short log: no schedule, and why
    ev = np.cumsum(rng.uniform(0.001, 0.03, 500))
    assert canlog.frame_lateness(ev)[0] is None and "not a periodic schedule" in canlog.frame_lateness(ev)[1]["reason"]
    assert "too few" in canlog.frame_lateness(t[:10])[1]["reason"]


def test_import_gives_the_frame_ages_and_replay_compares_with_them(cfg, truth, vehicle_set, tmp_path):
    """Wheel speeds every 10 ms with 4 ms of jitter: the record's ``w2_late_samples`` (the ticks
    a frame was taken later than on time) gives each frame the age of its value less the same
    fraction of a tick for all (the on-time frames' wait for their tick, which the CAN delay
    stands for); replay compares a late frame at that age (the same as with the ages given),
    which it did not without them."""
    sp = logsim.LogSpec(messages={"INV_Status": logsim.MessageTiming(0.002, 0.0, 0.0005, 0.0003),
                                  "ESP_WheelSpeeds": logsim.MessageTiming(0.01, 0.007, 0.005, 0.004, 0.01)})  # fmt: skip
    frames = logsim.log_messages(truth, sp, seed=3)
    r = canlog.import_log(logsim.write_log(frames, tmp_path / "j.blf"), logsim.EV_DBC, SMAP)
    c, la = r.columns, r.metadata["signals"]["w2_rad_s"]["lateness"]
    assert la["estimated"] and la["lateness_max_s"] == pytest.approx(0.004, abs=3e-4)
    assert "frames late against the sender's schedule" in canlog.timing_table(r.metadata)
    N = cfg.sensors.w2_delay_samples
    arr = np.flatnonzero(c["w2_frame"] > 0)
    assert np.all(np.isfinite(c["w2_late_samples"][arr])) and np.all(np.isnan(np.delete(c["w2_late_samples"], arr)))
    # the true age: from the value's sampling (its send time) to the tick that takes the frame
    t0 = r.metadata["start_epoch_s"] - sp.epoch_s
    rx = np.array([f.timestamp - sp.epoch_s for f in frames if f.arbitration_id == 0x1A0])
    send = np.round((rx - 0.007 - 0.005 - 0.002) / 0.01) * 0.01 + 0.007
    k_arr = np.ceil((rx - t0) / 0.001 - 1e-9).astype(int)
    inside = k_arr < c["t_s"].size
    true_age = ((t0 + k_arr * 0.001) - send)[inside] / 0.001
    est = N + c["w2_late_samples"][k_arr[inside]]
    assert np.all(est == np.round(est)) and true_age.max() > N + 3  # (whole ticks; late frames there are)
    off = est - true_age
    assert np.ptp(off) < 0.05 and -1.0 < off.mean() <= 0.0
    a = replay(c, vehicle_set)[0]
    given = {k: v for k, v in c.items() if k != "w2_late_samples"} | {"w2_age_samples": N + np.round(c["w2_late_samples"])}
    b = replay(given, vehicle_set)[0]
    none = replay({k: v for k, v in c.items() if k != "w2_late_samples"}, vehicle_set)[0]
    assert np.array_equal(a["T_gear_hat_Nm"], b["T_gear_hat_Nm"], equal_nan=True)
    assert not np.array_equal(a["T_gear_hat_Nm"], none["T_gear_hat_Nm"], equal_nan=True)


@pytest.mark.parametrize("wheel_s, jitter_s", [(0.02, 0.008), (0.01, 0.0)])
def test_identification_takes_the_frame_ages_of_a_log(cfg, truth, tmp_path, wheel_s, jitter_s):
    """A log whose wheel speeds (every 20 ms) come up to 8 ms late identifies as one without
    jitter when the frames' ages are taken (J2 0.98 % off without them, -0.03 % with; the
    backlash -2.0 % and -0.25 %; here on the example's PRBS drive); without jitter every frame is
    on time and the identification is that without the column, bit for bit."""
    sp = logsim.LogSpec(messages={"INV_Status": logsim.MessageTiming(0.002, 0.0, 0.0005, 0.0003),
                                  "ESP_WheelSpeeds": logsim.MessageTiming(wheel_s, 0.007, 0.005, jitter_s, 0.01)})  # fmt: skip
    r = canlog.import_log(logsim.write_log(logsim.log_messages(truth, sp, seed=3), tmp_path / "j.blf"), logsim.EV_DBC, SMAP)
    sens = cfg.sensors.model_copy(update={"w2_quantisation_rad_s": r.metadata["signals"]["w2_rad_s"]["resolution"],
                                          "w2_frame_period_samples": round(wheel_s / 0.001)})  # fmt: skip
    bare = {k: v for k, v in r.columns.items() if k != "w2_late_samples"}
    a = identify(Record.from_columns(r.columns, 0.001), cfg.nominal_plant, sens, cfg.timing, load="unknown")
    b = identify(Record.from_columns(bare, 0.001), cfg.nominal_plant, sens, cfg.timing, load="unknown")
    err = {k: (a.params[k] / t - 1.0, b.params[k] / t - 1.0) for k, t in (("J2_kgm2", effective_J2(cfg.plant)),
           ("backlash_half_width_rad", cfg.plant.backlash_half_width_rad))}  # fmt: skip
    if jitter_s == 0.0:
        assert np.nanmax(r.columns["w2_late_samples"]) == 0.0
        assert a.params == b.params
        return
    assert abs(err["J2_kgm2"][0]) < 0.002 and abs(err["backlash_half_width_rad"][0]) < 0.01, err
    assert abs(err["J2_kgm2"][1]) > 0.005 and a.fit_percent["w2_rad_s"] > b.fit_percent["w2_rad_s"] + 1.0, err
