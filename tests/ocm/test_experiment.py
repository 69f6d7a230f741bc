"""`ocm run` / `ocm.run`: a config in, the results folder out; bad configs rejected with exit
code 2 naming the key; the OCM's pieces (plant drift, the recorded innovation, the shadow's
warm start) checked against what they must equal."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ocm import loop as lp
from ocm.cli import app
from ocm.config import parse_config
from ocm.jobs.experiment import run
from ocm.store.columns import TIMESERIES_COLUMNS
from ocm.store.files import ResultsFolderError
from ocm.evaluate.paper import paper_drive, paper_setup
from ocm.store.tables import read_table
from ocm.report import write_report
from ocm.store.events import read_events

# the module's fixtures run lives, designs or user-plant compiles; the module on one xdist worker,
# so that they are built once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("experiment")]

PLANT = {"J1_kgm2": 0.1, "J2_kgm2": 0.1, "stiffness_Nm_per_rad": 183.08, "backlash_half_width_rad": 0.02,
         "load": {"kind": "road"}}  # fmt: skip
SMALL = {
    "plant": PLANT,
    "sensors": {"w2_delay_samples": 10, "w2_quantisation_rad_s": 0.5},
    "ocm": {"mode": "fixed"},
    "scenario": [
        {"name": "tips", "duration_s": 6.0,
         "driver": {"kind": "steps", "ramp_s": 0.04, "points": [[0.0, 0.0], [1.0, 60.0], [3.0, -30.0], [4.5, 50.0]]},
         "faults": [{"kind": "w2_lost", "time_s": 2.0, "duration_s": 0.3}],
         "candidates": [{"kind": "unstable", "time_s": 1.5}, {"kind": "gc1_nonzero", "time_s": 3.6}]},
    ],
}  # fmt: skip


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "res"
    return run(parse_config(SMALL), out), out


def test_run_writes_the_results_folder(results):
    res, out = results
    for f in ("config.json", "summary.json", "events.parquet", "report.html", "timeseries/tips.parquet",
              "timeseries/uncontrolled/tips.parquet", f"paramsets/{res.summary['initial_set']}.json",
              "figures/time_series_tips.png", "figures/spectrum_tips.png", "figures/root_locus.png", "figures/bode.png"):
        assert (out / f).is_file(), f
    ts = read_table(out / "timeseries" / "tips.parquet")
    assert set(TIMESERIES_COLUMNS) <= set(ts) and ts["t_s"].size == 6000
    assert json.loads((out / "config.json").read_text())["ocm"]["mode"] == "fixed"
    s = json.loads((out / "summary.json").read_text())
    k = s["scenarios"]["tips"]["kpis"]
    assert k["peak_reduction_db"] > 10.0 and abs(k["max_abs_T_ctrl_Nm"]) <= 100.0 + 1e-9
    # the injected bad candidates were rejected, the w2 loss fell back and recovered
    sv = s["scenarios"]["tips"]["supervision"]
    assert len(sv["rejected"]) == 2 and sv["fallbacks"] == 1 and sv["final_set"] == res.summary["initial_set"]
    fr = s["fault_report"]
    assert fr["n_faults"] == 1 and fr["detected"] == 1 and fr["within_20_ms"] == 1 and fr["recovered"] == 1
    assert fr["T_ctrl_always_finite"] and fr["T_ctrl_always_in_envelope"]
    ev = read_events(out / "events.parquet")
    kinds = {e["kind"] for e in ev}
    assert {"transition", "fault"} <= kinds
    assert any(e["dst"] == "FALLBACK" and 2.0 <= e["t_s"] <= 2.03 for e in ev)
    # the uncontrolled reference has no T_ctrl; the run with control the same driver input
    un = read_table(out / "timeseries" / "uncontrolled" / "tips.parquet")
    assert np.all(un["T_ctrl_Nm"] == 0.0) and np.array_equal(un["T_driver_Nm"], ts["T_driver_Nm"])
    # the clean tip-in at the end: the paper drive settles, and what is left at the probe's end
    # is a small part of the uncontrolled ring still decaying then
    t = s["scenarios"]["tips"]["final_truth"]
    assert t["tip_in_settled"] is True and t["tip_in_settling_time_s"] < 0.3
    assert t["tip_in_settled_uncontrolled"] is False  # the undamped ring (zeta about 0.006) outlasts the probe
    assert 0.0 < t["tip_in_residual_Nm"] < 0.2 * t["tip_in_residual_uncontrolled_Nm"]


def test_report_is_rebuilt_from_the_folder_alone(results, tmp_path):
    _, out = results
    (out / "report.html").unlink()
    write_report(out)
    text = (out / "report.html").read_text()
    assert "KPIs per scenario" in text and "figures/spectrum_tips.png" in text and "FALLBACK" in text
    # the scenario's settling and the clean tip-in's are named apart
    assert "scenario settling: longest after its tip-ins/outs [s] (settling_time_s)" in text
    assert "clean tip-in settling [s]" in text
    r = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 2 and "missing summary.json" in r.output


def test_nothing_is_written_into_an_existing_folder_without_overwrite(results):
    _, out = results
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ResultsFolderError, match="--overwrite"):
        run(parse_config(SMALL), out)
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}


@pytest.mark.parametrize("text, needle", [
    ("[ocm]\nmode = 'sometimes'\n", "ocm.mode"),
    ("[ocm]\nmodes = 'off'\n", "ocm.modes: unknown key"),
    ("[ocm]\nT_ctrl_max_Nm = -1.0\n", "ocm.T_ctrl_max_Nm"),
    ("[[scenario]]\nname = 'a'\n[[scenario]]\nname = 'a'\n", "used twice"),
    ("[[scenario]]\nname = 'a'\nduration_s = 2.0\nfaults = [{kind = 'w2_lost', time_s = 5.0}]\n", "faults[0].time_s"),
    ("[[scenario]]\nname = 'a'\nfaults = [{kind = 'w3_gone', time_s = 1.0}]\n", "scenario[0].faults[0].kind"),
    ("[sensors]\nw2_quantisation_rad_s = 0.0\n[ocm]\nw2_deadband = true\n", "sensors.w2_quantisation_rad_s is 0"),
])  # fmt: skip
def test_bad_configs_exit_2_naming_the_key(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    for cmd in (["validate", str(p)], ["run", str(p), "--out", str(tmp_path / "out")]):
        r = CliRunner().invoke(app, cmd)
        assert r.exit_code == 2, r.output
        assert needle in r.output
    assert not (tmp_path / "out").exists()


def test_the_w2_deadband_is_on_by_default_where_the_wheel_speed_has_a_quantum():
    """``[ocm] w2_deadband`` unset: on where ``[sensors]`` has a quantum (the quantum is the
    deadband's), off without one; given, as given. A sweep of the quantum resolves it per run
    (the stored config keeps it unset)."""
    assert parse_config({"sensors": {"w2_quantisation_rad_s": 0.5}}).w2_deadband_quantum == 0.5
    assert parse_config({"sensors": {"w2_quantisation_rad_s": 0.0}}).w2_deadband_quantum is None
    assert parse_config({"sensors": {"w2_quantisation_rad_s": 0.5}, "ocm": {"w2_deadband": False}}).w2_deadband_quantum is None
    assert parse_config({"sensors": {"w2_quantisation_rad_s": 0.25}, "ocm": {"w2_deadband": True}}).w2_deadband_quantum == 0.25
    cfg = parse_config({"sensors": {"w2_quantisation_rad_s": 0.5}})
    assert cfg.model_dump(mode="json")["ocm"]["w2_deadband"] is None
    swept = cfg.model_dump(mode="json") | {"sensors": cfg.sensors.model_dump(mode="json") | {"w2_quantisation_rad_s": 0.0}}
    assert parse_config(swept).w2_deadband_quantum is None


def test_plant_drift_innovation_and_warm_shadow():
    """set_plant changes the truth from the next tick (the run before is unchanged, the plant
    state carries over); the recorded innovation is w1_meas - w1_hat of the active observer,
    and a shadow replay of the active set from the live state reproduces it exactly."""
    from cognitive import design as ds
    from controller.params import Envelope
    from ocm.evaluate.paper import corner_plant
    from ocm.layers.shadow import warm_replay
    from ocm.store.columns import RT_INPUTS
    from reflective.monitor import innovations

    plant, sensors, timing = paper_setup()
    ps = ds.design_convex(ds.NominalPlant.from_plant(plant), 0.001, 10, zeta_ref=1.0, envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set
    loop = lp.make_closed_loop(plant, sensors, timing, paper_drive(duration_s=8.0), ps)
    rec = ("w1_innovation_rad_s", "T_gear_Nm", "w1_rad_s") + RT_INPUTS
    st, a = lp.advance(loop, lp.initial_state(loop), 5003, record=rec)
    layer, rst = warm_replay(loop, st, ps)
    st2, b = lp.advance(loop, st, 400, record=rec)
    e = innovations(layer, rst, np.column_stack([b[c][:, 0] for c in RT_INPUTS]))
    assert np.array_equal(e, b["w1_innovation_rad_s"][:, 0])
    soft = lp.set_plant(loop, corner_plant(plant, 1.0, 0.5, backlash=1.0), timing)
    st3, c = lp.advance(soft, st, 400, record=rec)
    assert not np.array_equal(c["T_gear_Nm"], b["T_gear_Nm"])
    assert c["w1_rad_s"][0, 0] == b["w1_rad_s"][0, 0]  # the state carries over
    assert c["T_gear_Nm"][0, 0] == pytest.approx(0.5 * b["T_gear_Nm"][0, 0], rel=0.02)  # half the stiffness at once
    with pytest.raises(ValueError, match="model"):
        lp.set_plant(loop, plant.model_copy(update={"model": "extended"}), timing)


@pytest.mark.slow
def test_pareto_design_picks_from_the_front_with_the_target_vector(tmp_path):
    import ocm
    from cognitive.design import parameter_set_id
    from controller.params import ParameterSet
    from ocm.layers.module import OCM

    assert ocm.OCM is OCM
    cfg = dict(SMALL, ocm={"mode": "fixed", "design": "pareto", "target": {"comfort": 1.0, "robustness": 0.0,
                                                                           "effort": 0.0, "stress": 0.0}})  # fmt: skip
    cfg["scenario"] = [{"name": "tip", "duration_s": 3.0, "driver": {"kind": "steps", "points": [[0.0, 0.0], [1.0, 60.0]],
                                                                     "ramp_s": 0.04}}]  # fmt: skip
    res = run(parse_config(cfg), tmp_path / "res")
    pa = res.summary["pareto"]
    # the OCM's first set is the chosen one with the w2 deadband (on by default: SMALL's wheel
    # speed has a quantum); without the deadband's two fields it is the chosen set itself
    first = ParameterSet.model_validate_json((tmp_path / "res" / "paramsets" / f"{res.summary['initial_set']}.json").read_text())
    assert first.observer.w2_deadband_depth > 0.0
    linear = first.model_copy(update={"observer": first.observer.model_copy(update={"w2_deadband_rad_s": 0.0, "w2_deadband_depth": 0.0})})
    assert pa["chosen"] in pa["front"] and parameter_set_id(linear) == pa["sets"][pa["chosen"]]
    # comfort only: the chosen design has the best comfort on the front
    comfort = [pa["F"][i][pa["objectives"].index("comfort")] for i in pa["front"]]
    assert pa["F"][pa["chosen"]][pa["objectives"].index("comfort")] == min(comfort)
    assert (tmp_path / "res" / "figures" / "pareto_front.png").is_file()
    with pytest.raises(Exception, match="at least one weight"):
        parse_config(dict(cfg, ocm={"design": "pareto", "target": {"comfort": 0, "robustness": 0, "effort": 0, "stress": 0}}))


def test_the_uncontrolled_reference_equals_the_supervised_loop_switched_off():
    from cognitive import design as ds
    from ocm.layers.module import OCM
    from ocm.jobs.setup import drifted, uncontrolled
    from reflective.gate import GateLimits
    from reflective.monitor import MonitorConfig
    from reflective.supervisor import Supervisor, SupervisorConfig

    cfg = parse_config(dict(SMALL, scenario=[{"name": "d", "duration_s": 3.0, "drift": [{"time_s": 1.2345, "stiffness_factor": 0.5}],
                                              "driver": {"kind": "steps", "points": [[0.0, 0.0], [0.5, 60.0]], "ramp_s": 0.04}}]))  # fmt: skip
    sc = cfg.scenario[0]
    nominal = ds.NominalPlant.from_plant(cfg.plant)
    ps = ds.template_set(nominal, 0.001, 10, L=ds.default_kalman_gains(nominal, 0.001, 10))
    changes = tuple((d.time_s, drifted(cfg.plant, d)) for d in sc.drift)
    sup = Supervisor(SupervisorConfig(limits=GateLimits(sample_time_s=0.001, delay_samples=10)))
    r = OCM(ps, sup, MonitorConfig(ts=0.001, f0_hz=nominal.f0_hz)).run(cfg.plant, cfg.sensors, cfg.timing, sc,
                                                                       enabled=False, plant_changes=changes)  # fmt: skip
    a, b = uncontrolled(cfg, sc, ps, changes), r.columns()
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_missing_candidate_file_fails_before_anything_is_computed(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[[scenario]]\nname = "b"\nduration_s = 1.0\ncandidates = [{ kind = "file", time_s = 0.2, path = "set.json" }]\n')
    r = CliRunner().invoke(app, ["run", str(p), "--out", str(tmp_path / "out"), "--quiet"])
    assert r.exit_code == 2 and "candidate file" in r.output and str(tmp_path / "set.json") in r.output
    assert not (tmp_path / "out").exists()
    (tmp_path / "set.json").write_text('{"id": "x"}')
    r = CliRunner().invoke(app, ["run", str(p), "--out", str(tmp_path / "out"), "--quiet"])
    assert r.exit_code == 2 and "not a valid parameter set" in r.output


def test_an_adaptive_ocm_whose_first_set_does_not_suit_its_vehicle_ends_with_damping_off(tmp_path):
    """A heavy-motor 30 Hz drive (J1/J2 = 5, a 100 Hz torque loop, 5 ticks) whose engineer
    believes the motor ten times heavier: the first set oscillates at the envelope's limit,
    set_unstable switches it off and rejects it, the re-identification that had started when
    the objectives degraded records again from there (the abandoned window kept in the jobs),
    and the summary's probe at the end is the drive train without damping (it was the rejected
    first set's: a damping ratio of -1 and 320 Nm left, where the vehicle drove with damping
    off). The identified model cannot be right with J1 wrong (not a parameter the
    identification frees): damping stays off, said so."""
    plant = {"J1_kgm2": 0.5, "J2_kgm2": 0.1, "stiffness_Nm_per_rad": 2961.0, "backlash_half_width_rad": 0.01,
             "motor": {"bandwidth_hz": 100.0, "damping_ratio": 0.7}, "load": {"kind": "road"}}
    cfg = parse_config({
        "seed": 3, "plant": plant, "nominal": plant | {"J1_kgm2": 5.0},
        "sensors": {"w2_delay_samples": 5, "w2_quantisation_rad_s": 0.5}, "ocm": {"mode": "adaptive"},
        "scenario": [{"name": "tip", "duration_s": 14.0, "driver": {"kind": "steps", "ramp_s": 0.04, "points": [
            [0.0, 0.0], [0.5, 60.0], [4.0, 20.0], [7.0, 80.0], [10.0, 30.0]]}}],
    })  # fmt: skip
    res = run(cfg, tmp_path / "res", figures=False)
    sc = json.loads((tmp_path / "res" / "summary.json").read_text())["scenarios"]["tip"]
    sv = sc["supervision"]
    assert sv["final_set"] == "off" and sv["rejected"] == [res.summary["initial_set"]] and sv["fallbacks"] == 1
    jobs = sv["jobs"]
    assert jobs[0]["outcome"].startswith("window abandoned: the set") and jobs[0]["window_done_s"] is None
    assert jobs[1]["requested_s"] > jobs[0]["requested_s"] and jobs[1]["outcome"].startswith("damping stays off")
    ft = sc["final_truth"]
    assert ft["parameter_set"] == "off" and ft["tip_in_residual_Nm"] == ft["tip_in_residual_uncontrolled_Nm"]
    assert 0.0 < ft["closed_loop_damping_ratio"] < 0.01  # the drive train's own
