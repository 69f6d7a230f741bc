"""FMU plants (``[plant] model = "fmu"``): test FMUs built here from C (FMI 2.0 by a C wrapper,
FMI 3.0 by FMPy's template), run inside the compiled loop; the same shaft torque as the
built-in two-mass model, the OCM damping them, bad FMUs."""

from __future__ import annotations

import contextlib
import json
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ocm import loop as lp
from ocm.cli import app
from ocm.evaluate.paper import paper_drive, paper_setup
from ocm.jobs.fmu_build import build_fmu, parameters_for
from sim.config import FmuConfig
from sim.fmu import FmuError, load_fmu

# the module on one xdist worker: its module fixtures (FMUs built from C, a design) are built once,
# not on each worker
pytestmark = pytest.mark.xdist_group("fmu")

ROOT = Path(__file__).resolve().parents[2]
NAMES = ("T_gear_Nm", "w1_rad_s", "w2_rad_s", "T_mot_Nm", "w1_meas_rad_s")


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmus")
    return {(k, v): build_fmu(k, d / f"{k}{v[0]}.fmu", v) for k in ("two_mass", "three_mass") for v in ("2.0", "3.0")}


@pytest.fixture(scope="module")
def paper_set():
    """The default design on the paper plant, with the 100 Nm envelope (one per module)."""
    from cognitive import design as ds
    from controller.params import Envelope

    plant, sensors, timing = paper_setup()
    return ds.design_convex(ds.NominalPlant.from_plant(plant), timing.sample_time_s, sensors.w2_delay_samples,
                            envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set  # fmt: skip


def fmu_plant(path, plant, timing, **params):
    f = FmuConfig(path=str(path), torque_input="T_ref", load_input="T_load", brake_input="T_brake", motor_speed="w1",
                  wheel_speed="w2", shaft_torque="T_gear", motor_torque="T_mot",
                  parameters=parameters_for(plant, timing) | params)  # fmt: skip
    return plant.model_copy(update={"model": "fmu", "fmu": f})


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_two_mass_fmu_is_the_builtin_model(fmus, version, paper_set):
    """On the paper drive (tip-ins, zero crossings, braking) with the real-time layer closing the
    loop, the FMU gives the built-in model's shaft torque and speeds (here bit for bit: the same
    equations and RK4), run in chunks and after a fresh start alike."""
    plant, sensors, timing = paper_setup()
    ps = paper_set
    drive = paper_drive(5.0)
    ref = lp.simulate(lp.make_closed_loop(plant, sensors, timing, drive, ps), record=NAMES)
    loop = lp.make_closed_loop(fmu_plant(fmus["two_mass", version], plant, timing), sensors, timing, drive, ps)
    for chunk in (1 << 16, 1000):
        res = lp.simulate(loop, record=NAMES, chunk_ticks=chunk)
        for n in NAMES:
            a, b = ref.signals[n][:, 0], res.signals[n][:, 0]
            assert np.max(np.abs(a - b)) <= 1e-6 * np.max(np.abs(a)), n
    # forward only: an earlier state of the same loop is refused
    st = lp.initial_state(loop)
    st1, _ = lp.advance(loop, st, 100)
    with pytest.raises(FmuError, match="runs forward only"):
        lp.advance(loop, st, 100)


@pytest.mark.slow
def test_ocm_damps_the_fmu_as_the_builtin_model(fmus, paper_set):
    """The design on the two-mass keys, on the FMU and on the built-in model, around the same
    first mode: the same KPIs (to 0.5 dB; here the same bits); the three-mass FMU (tyre and
    body), which the design does not know, damped too, around its own measured mode; and `ocm
    run`'s OCM (fixed mode) on the FMU."""
    import ocm
    from ocm.config import parse_config
    from ocm.evaluate.paper import with_and_without
    from sim.plant import first_mode_hz

    plant, sensors, timing = paper_setup()
    ps = paper_set
    drive, f0 = paper_drive(6.0), first_mode_hz(plant)
    k = {name: with_and_without(pl, sensors, timing, drive, ps, f0_hz=f0)[2]
         for name, pl in (("builtin", plant), ("fmu", fmu_plant(fmus["two_mass", "2.0"], plant, timing)))}  # fmt: skip
    for key in ("peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db"):
        assert abs(k["fmu"][key] - k["builtin"][key]) <= 0.5, key
    assert k["builtin"]["peak_reduction_db"] > 20.0
    three = with_and_without(fmu_plant(fmus["three_mass", "3.0"], plant, timing, J2=0.1, J3=1.6667), sensors, timing,
                             drive, ps)[2]  # fmt: skip
    assert three["peak_reduction_db"] > 15.0, three
    cfg = parse_config({"plant": json.loads(fmu_plant(fmus["two_mass", "2.0"], plant, timing).model_dump_json()),
                        "sensors": sensors.model_dump(), "ocm": {"mode": "fixed"},
                        "scenario": [{"name": "p", "duration_s": 6.0, "driver": drive.driver.model_dump()}]})  # fmt: skip
    summary = ocm.run(cfg).summary
    assert summary["scenarios"]["p"]["kpis"]["peak_reduction_db"] > 20.0
    assert "two-mass keys" in summary["scenarios"]["p"]["final_truth"]["sources"]["closed_loop_damping_ratio"]
    # the FMU's outputs turn NaN at 3 s: a sensor fault, and the supervisor falls back
    bad = json.loads(cfg.model_dump_json())
    bad["plant"]["fmu"]["parameters"]["nan_at"] = 3.0
    sv = ocm.run(parse_config(bad)).summary["scenarios"]["p"]["supervision"]
    assert sv["fallbacks"] >= 1, sv


def _cli(*args, cwd):
    """``ocm ARGS`` in this process (typer's CliRunner; a subprocess costs seconds of imports),
    from ``cwd``: (returncode, stdout, stderr)."""
    with contextlib.chdir(cwd):
        r = CliRunner().invoke(app, [str(a) for a in args])
    return types.SimpleNamespace(returncode=r.exit_code, stdout=r.stdout, stderr=r.stderr)


def _config(tmp: Path, fmu: Path, **fmu_keys) -> Path:
    keys = {"path": str(fmu), "torque_input": "T_ref", "motor_speed": "w1", "wheel_speed": "w2", "shaft_torque": "T_gear"}
    keys |= fmu_keys
    body = "[plant]\nmodel = \"fmu\"\n[plant.fmu]\n" + "".join(
        f"{k} = {json.dumps(v) if not isinstance(v, dict) else '{ ' + ', '.join(f'{a} = {b!r}' for a, b in v.items()) + ' }'}\n"
        for k, v in keys.items()) + "[[scenario]]\nname = \"s\"\nduration_s = 2.0\n" + \
        'driver = { kind = "tip_in", high_Nm = 60.0, period_s = 1.0, ramp_s = 0.05 }\n'  # fmt: skip
    p = tmp / "cfg.toml"
    p.write_text(body)
    return p


def test_bad_fmus_exit_2(fmus, tmp_path):
    good = fmus["two_mass", "2.0"]
    cases = {
        "no such variable": (good, {"torque_input": "T_demand"}),
        "causality 'output', needs input": (good, {"torque_input": "w1"}),
        "no such FMU file": (tmp_path / "missing.fmu", {}),
    }
    for match, (fmu, keys) in cases.items():
        r = _cli("validate", _config(tmp_path, fmu, **keys), cwd=tmp_path)
        assert r.returncode == 2 and match in r.stderr, (match, r.stderr)
    # not an FMU at all; a model-exchange FMU
    (tmp_path / "junk.fmu").write_bytes(b"not a zip file")
    r = _cli("validate", _config(tmp_path, tmp_path / "junk.fmu"), cwd=tmp_path)
    assert r.returncode == 2 and "not a valid FMU" in r.stderr, r.stderr
    me = tmp_path / "me.fmu"
    with zipfile.ZipFile(good) as zi, zipfile.ZipFile(me, "w") as zo:
        for item in zi.infolist():
            data = zi.read(item)
            if item.filename == "modelDescription.xml":
                data = data.replace(b"<CoSimulation", b"<ModelExchange").replace(b' canHandleVariableCommunicationStepSize="true"', b"")
            zo.writestr(item, data)
    r = _cli("validate", _config(tmp_path, me), cwd=tmp_path)
    assert r.returncode == 2 and "model exchange" in r.stderr, r.stderr
    # outputs that are not finite after initialisation
    r = _cli("validate", _config(tmp_path, good, parameters={"nan_at": 0.0}), cwd=tmp_path)
    assert r.returncode == 2 and "not finite after initialisation" in r.stderr, r.stderr
    # a doStep that fails at 0.5 s: the run stops with exit 2, naming the time
    r = _cli("run", _config(tmp_path, good, parameters={"fail_at": 0.5}), "--out", tmp_path / "out", "--no-figures",
             cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "doStep" in r.stderr and "t = 0.5" in r.stderr, r.stderr


def test_non_finite_output_in_a_run_is_a_sensor_fault(fmus, paper_set):
    """From 1 s the FMU's wheel-speed output is NaN: the CAN wheel speed turns invalid, the
    real-time layer never gives a non-finite torque, the drive goes on (and in the OCM the
    supervisor falls back: test_ocm_damps_the_fmu_as_the_builtin_model)."""
    plant, sensors, timing = paper_setup()
    ps = paper_set
    loop = lp.make_closed_loop(fmu_plant(fmus["two_mass", "2.0"], plant, timing, nan_at=1.0), sensors, timing,
                               paper_drive(2.0), ps)  # fmt: skip
    res = lp.simulate(loop, record=("w2_valid", "T_ctrl_Nm", "T_gear_Nm", "w1_meas_rad_s"))
    v, Tc, Tg = (res.signals[n][:, 0] for n in ("w2_valid", "T_ctrl_Nm", "T_gear_Nm"))
    assert np.all(v[200:1000] == 1.0) and np.all(v[1100:] == 0.0)
    assert np.all(np.isfinite(Tc)) and np.all(np.isfinite(Tg)) and np.all(np.isfinite(res.signals["w1_meas_rad_s"]))


def test_fmu_is_loaded_once_per_content(fmus, tmp_path):
    plant, _, timing = paper_setup()
    a = load_fmu(fmu_plant(fmus["two_mass", "2.0"], plant, timing))
    assert load_fmu(fmu_plant(fmus["two_mass", "2.0"], plant, timing)) is a
    assert load_fmu(fmu_plant(fmus["two_mass", "2.0"], plant, timing, d=0.1)) is not a


_CACHED_RUN = """
import json, sys
import numpy as np
from ocm import loop as lp
from ocm.evaluate.paper import paper_drive, paper_setup
from ocm.loop.kernel import run_tiles
from tests.sim.test_fmu import fmu_plant
plant, sensors, timing = paper_setup()
extra = json.loads(sys.argv[2])
res = lp.simulate(lp.make_closed_loop(fmu_plant(sys.argv[1], plant, timing, **extra), sensors, timing, paper_drive(0.5), None),
                  record=("T_gear_Nm",))
s = run_tiles.stats
print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                  "T_gear": float(np.abs(res.signals["T_gear_Nm"]).sum())}))
"""


def test_every_fmu_runs_on_the_loops_cached_code(fmus, tmp_path):
    """The FMU kernels are one code for every FMU (their functions called by the addresses in
    the parameter bank): a process that runs an FMU after another process ran a different one
    (another FMI version, another model, other outputs) compiles nothing, it loads the loop
    from numba's cache; and it gives what the same FMU gives in this process."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(ROOT))

    def run(path, **extra):
        p = subprocess.run([sys.executable, "-c", _CACHED_RUN, str(path), json.dumps(extra)], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=600)  # fmt: skip
        assert p.returncode == 0, p.stderr[-3000:]
        return json.loads(p.stdout.strip().splitlines()[-1])

    run(fmus["two_mass", "2.0"])
    second = run(fmus["three_mass", "3.0"], J2=0.1, J3=1.6667)
    assert second["misses"] == 0 and second["hits"] >= 1, second
    plant, sensors, timing = paper_setup()
    here = lp.simulate(lp.make_closed_loop(fmu_plant(fmus["three_mass", "3.0"], plant, timing, J2=0.1, J3=1.6667), sensors,
                                           timing, paper_drive(0.5), None), record=("T_gear_Nm",))  # fmt: skip
    assert second["T_gear"] == float(np.abs(here.signals["T_gear_Nm"]).sum()) > 0.0


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_the_kernel_steps_an_fmu_as_fmpy_does_with_fewer_inputs_and_outputs(fmus, version):
    """An FMU mapped with the torque input alone (it keeps its own load), without a motor-torque
    output and two FMU steps a tick: the loop's w1, w2 and shaft torque are what FMPy's own
    calls give when they feed the same FMU the same torque demand, bit for bit (the kernel's
    branches on what the parameter record says the FMU has: inputs, outputs, steps)."""
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    plant, sensors, timing = paper_setup()
    f = FmuConfig(path=str(fmus["two_mass", version]), torque_input="T_ref", motor_speed="w1", wheel_speed="w2",
                  shaft_torque="T_gear", parameters=parameters_for(plant, timing), steps_per_tick=2)  # fmt: skip
    fp = plant.model_copy(update={"model": "fmu", "fmu": f})
    n = 1500
    res = lp.simulate(lp.make_closed_loop(fp, sensors, timing, paper_drive(2.0), None), n=n,
                      record=("T_ref_Nm", "w1_rad_s", "w2_rad_s", "T_gear_Nm", "T_mot_Nm"))  # fmt: skip
    sig = {k: v[:, 0] for k, v in res.signals.items()}
    # no motor-torque output: the demand the FMU stepped with stands for it (0 before the first step)
    assert sig["T_mot_Nm"][0] == 0.0 and np.array_equal(sig["T_mot_Nm"][1:], sig["T_ref_Nm"][:-1])
    model = load_fmu(fp)
    cls = FMU2Slave if version == "2.0" else FMU3Slave
    s = cls(guid=model.guid, unzipDirectory=model.unzip_dir, modelIdentifier=model.model_identifier, instanceName="fmpy")
    s.instantiate()
    try:
        model.initialise(s)
        vr_in, vr_out = list(model.vr_inputs), list(model.vr_outputs)
        set_, get = (s.setReal, s.getReal) if version == "2.0" else (s.setFloat64, s.getFloat64)
        out = np.empty((n, 3))
        t, hs = 0.0, timing.sample_time_s / 2
        for k in range(n):
            out[k] = get(vr_out)
            set_(vr_in, [float(sig["T_ref_Nm"][k])])
            for _ in range(2):
                s.doStep(currentCommunicationPoint=t, communicationStepSize=hs)
                t = t + hs
    finally:
        s.terminate()
        s.freeInstance()
    assert np.abs(out[:, 2]).max() > 10.0  # the drive moves the shaft
    for j, name in enumerate(("w1_rad_s", "w2_rad_s", "T_gear_Nm")):
        assert np.array_equal(sig[name], out[:, j]), name


def test_a_sweep_and_a_fleet_of_the_fmus_own_start_values(fmus):
    """[sweep] and [monte_carlo] over the FMU's start values (plant.fmu.parameters.NAME) expand
    into runs on other truths (the shaft half as stiff: its mode 1/sqrt 2 as high) with
    the same design model, the two-mass keys; a sweep of [plant]'s own keys, which the FMU does
    not read, is refused naming the path and what to sweep instead."""
    import ocm
    from ocm.config import ConfigError, parse_config
    from ocm.jobs.fleet import expand

    plant, sensors, timing = paper_setup()
    base = {"plant": json.loads(fmu_plant(fmus["two_mass", "2.0"], plant, timing).model_dump_json()),
            "sensors": sensors.model_dump(), "ocm": {"mode": "fixed"},
            "scenario": [{"name": "tip", "duration_s": 2.0, "driver": {"kind": "steps", "points": [[0.0, 0.0], [0.5, 60.0]]}}]}  # fmt: skip
    C = base["plant"]["fmu"]["parameters"]["C"]
    runs = expand(parse_config(base | {"sweep": {"plant.fmu.parameters.C": [C, 0.5 * C]}}))
    assert [r.config.plant.fmu.parameters["C"] for r in runs] == [C, 0.5 * C]
    assert runs[0].config.plant.stiffness_Nm_per_rad == runs[1].config.plant.stiffness_Nm_per_rad == plant.stiffness_Nm_per_rad
    s = [ocm.run(r.config).summary for r in runs]
    assert s[0]["initial_set"] == s[1]["initial_set"] != "off"  # one design model, one design
    f0 = [x["scenarios"]["tip"]["kpis"]["f0_hz"] for x in s]
    assert 0.6 < f0[1] / f0[0] < 0.8  # the softer truth's mode (1/sqrt 2), measured on its shaft torque
    drawn = expand(parse_config(base | {"monte_carlo": {"vehicles": 3, "parameters": {
        "plant.fmu.parameters.J2": {"kind": "lognormal", "rel_std": 0.1}}}}))  # fmt: skip
    assert len({r.config.plant.fmu.parameters["J2"] for r in drawn}) == 3
    with pytest.raises(ConfigError, match=r"\[sweep\] plant\.J2_kgm2 would change \[plant\]'s keys.*plant\.fmu\.parameters\.NAME"):
        parse_config(base | {"sweep": {"plant.J2_kgm2": [0.1, 0.2]}})
