"""The seed's drive with and without a damping controller: backlash crossings and KPIs."""

import numpy as np
import pytest

from controller.params import DampingController, ObserverParams, ParameterSet
from ocm.jobs import bench
from ocm.evaluate.paper import crossing_growth, paper_drive, with_and_without


@pytest.mark.slow
def test_no_growth_of_the_oscillation_at_backlash_crossings():
    plant, sensors, timing, _, _ = bench.spec_setup()
    ps = ParameterSet(
        id="spec-structure", sample_time_s=0.001,
        observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=plant.stiffness_Nm_per_rad,
                                backlash_half_width_rad=0.02, delay_samples=10,
                                L=((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))),
        controller=DampingController(num=(-8.0, 11.2, -3.6), den=(1.0, -2.3, 1.74, -0.432)),
    )  # fmt: skip
    off, on, k = with_and_without(plant, sensors, timing, paper_drive(), ps)
    np.testing.assert_array_equal(off["T_driver_Nm"], on["T_driver_Nm"])  # identical driver input
    # at every crossing of a tip-in or tip-out through zero the oscillation is smaller with control
    g = crossing_growth(off, on, 0.001, 7.0)
    assert g.size >= 5 and np.all(g <= 1.0), g
    assert k["peak_reduction_db"] > 15.0
    assert k["stationary_torque_change"] < 0.01
    from ocm.evaluate.paper import damping_report

    rep = damping_report(plant, sensors, timing, ps)
    assert rep["settling_time_uncontrolled_s"] > 1.0  # the undamped mode rings for seconds
    assert np.isfinite(rep["settling_time_s"])
    # (this controller never settles below 5 % either: its lightly damped 27 Hz loop mode and
    # the w2 quantisation keep T_gear moving; a real design must)


@pytest.mark.slow
def test_the_default_design_for_the_paper_scenario_meets_the_damping_targets(tmp_path):
    """`ocm.jobs.simulate.run_paper_design`: the OCM's default design method (``[ocm] design``,
    convex) on the paper plant (7 Hz, 40 Hz torque loop, 10 ticks of CAN delay, w2 quantised to
    0.5 rad/s), run on the nonlinear loop over the seed's drive. The real-time issue's nominal
    targets, no growth at the zero crossings, robustness on two corners with the backlash
    doubled. The full set of numbers, with the other methods beside it, is in
    benchmarks/damping.py."""
    import json

    from controller.params import ParameterSet
    from ocm.evaluate.paper import corner_plant, damping_report, paper_setup
    from ocm.config import OCMConfig
    from ocm.jobs.simulate import run_paper_design

    s = run_paper_design(tmp_path)
    assert s["method"] == OCMConfig().design == "convex"
    for name in ("time_series", "spectrum", "root_locus", "root_locus_seed_literal"):
        png = tmp_path / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert json.loads((tmp_path / "summary.json").read_text())["parameter_set"] == s["parameter_set"]
    ps = ParameterSet.model_validate_json((tmp_path / "paramsets" / f"{s['parameter_set']}.json").read_text())
    rep, k = s["design_report"], s["kpis"]
    assert rep["drive_train_damping"][0] >= 0.5 and rep["min_damping_1_40_hz"][0] >= 0.4
    assert rep["modulus_margin"][0] >= 0.5 and abs(rep["Gc_at_1"]) < 1e-12
    assert k["peak_reduction_db"] >= 20.0 and k["peak_reduction_at_f0_db"] >= 30.0
    assert k["out_of_band_excess_db"] <= 3.0
    assert k["stationary_torque_change"] < 1e-3
    assert k["settling_time_s"] <= 0.2 and k["settling_time_uncontrolled_s"] > 2.0
    assert k["crossing_growth_max"] < 1.0
    # the seed's literal root-locus structure damps far less at the same margin
    lit = s["seed_literal_structure"]
    assert lit["modulus_margin"] >= 0.5 and lit["drive_train_damping"] < 0.5 * rep["drive_train_damping"][0]

    plant, sensors, timing = paper_setup()
    for a, b in ((0.7, 0.7), (1.3, 1.3)):
        kc = damping_report(corner_plant(plant, a, b), sensors, timing, ps)
        assert kc["peak_reduction_db"] >= 18.0 and kc["settling_time_s"] <= 0.3


def test_corner_plants_scale_the_first_mode_as_the_two_mass_formula_says():
    from ocm.evaluate.paper import corner_plant, paper_plant
    from sim.plant import effective_J2, first_mode_hz

    p = paper_plant()
    for a, b in ((0.7, 0.7), (1.3, 1.3), (0.7, 1.3)):
        q = corner_plant(p, a, b)
        assert effective_J2(q) == pytest.approx(a * effective_J2(p))
        assert q.backlash_half_width_rad == pytest.approx(2 * p.backlash_half_width_rad)
        J1, J2 = p.J1_kgm2, effective_J2(p)
        f = first_mode_hz(p) * np.sqrt(b * (1 / J1 + 1 / (a * J2)) / (1 / J1 + 1 / J2))
        assert first_mode_hz(q) == pytest.approx(f)
    spec = bench.spec_setup()[0]  # a plant with a coefficient load scales its J2 alone
    assert corner_plant(spec, 1.3, 1.0).J2_kgm2 == pytest.approx(1.3 * spec.J2_kgm2)


def test_the_tip_in_residual_is_the_oscillation_left_at_the_probe_end():
    """`tip_in_residual`: the envelope of the mode's oscillation over the probe's last second
    before the filter's edge: the amplitude of a forced oscillation that does not decay, and the
    value at the tail's start of a decaying one (the quasi-static shaft torque taken off)."""
    from ocm.evaluate.paper import tip_in_residual

    ts, f0, n = 0.001, 12.0, 4000
    t = np.arange(n) * ts
    period = round(1.0 / (f0 * ts))
    J = (0.1, 0.4)
    T_mot = np.where(t >= 0.5, 60.0, 0.0)  # the quasi-static shaft torque: 0.4 / 0.5 of it
    base = {"T_mot_Nm": T_mot, "T_load_Nm": np.zeros(n)}
    forced = dict(base, T_gear_Nm=0.8 * T_mot + 1.5 * np.sin(2 * np.pi * f0 * t))
    assert tip_in_residual(forced, ts, f0, J) == pytest.approx(1.5, rel=0.02)
    decay = dict(base, T_gear_Nm=0.8 * T_mot + np.where(t >= 0.5, 20.0 * np.exp(-(t - 0.5)) * np.sin(2 * np.pi * f0 * (t - 0.5)), 0.0))
    start = (n - 2 * period - 1000) * ts  # the tail's first tick
    assert tip_in_residual(decay, ts, f0, J) == pytest.approx(20.0 * np.exp(-(start - 0.5)), rel=0.05)
    with pytest.raises(ValueError, match="no tail"):
        tip_in_residual({k: v[:2 * period] for k, v in forced.items()}, ts, f0, J)


def test_the_summary_table_marks_a_tip_in_that_never_settles():
    from ocm.report.text import summary_table

    sv = {"switches": 0, "fallbacks": 0, "final_set": "ps-x"}
    truth = {"parameter_set": "ps-x", "closed_loop_damping_ratio": 0.3, "tip_in_settling_time_s": 3.408,
             "tip_in_settled": False, "tip_in_residual_Nm": 2.04, "tip_in_residual_uncontrolled_Nm": 2.12}
    ok = dict(truth, tip_in_settling_time_s=0.147, tip_in_settled=True)
    summary = {"scenarios": {"a": {"kpis": {}, "supervision": sv, "final_truth": truth},
                             "b": {"kpis": {}, "supervision": sv, "final_truth": ok}}}
    lines = summary_table(summary).splitlines()
    assert "3.408*" in lines[2] and "0.147 " in lines[3] and "*" not in lines[3]
    assert lines[-1].startswith("* the tip-in's oscillation does not stay below 5 %") and "a 2.04 Nm (without control 2.12 Nm)" in lines[-1]
