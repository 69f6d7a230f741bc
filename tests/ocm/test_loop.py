"""The compiled closed-loop runner: SPEC reference values, determinism, chunking, batches."""

from dataclasses import replace

import numpy as np
import pytest

from ocm.jobs import bench
from ocm import loop as lp
from sim.config import DriveConfig, PRBSProfile, SensorConfig, StepsProfile, TimingConfig, UnevenPedal
from tests.conftest import two_mass

NOISY = SensorConfig(w2_delay_samples=7, w2_quantisation_rad_s=0.25, w1_noise_rad_s=0.05, w2_noise_rad_s=0.1,
                     w2_jitter_samples=2, w2_frame_loss_probability=0.05, T_mot_lag_s=0.002)
DRIVE = DriveConfig(duration_s=2.0, driver=StepsProfile(points=[(0.0, 0.0), (0.3, 80.0), (1.0, -40.0), (1.6, 30.0)],
                    ramp_s=0.03), uneven=UnevenPedal(std_Nm=2.0), seed=3)


@pytest.mark.slow
def test_spec_reference_values_single_and_batch():
    """The SPEC's check values at n = 20,000, built through configs and records: same bits."""
    plant, sensors, timing, drive, ctrl = bench.spec_setup()
    loop = lp.make_closed_loop(plant, sensors, timing, drive, ctrl)
    res = lp.simulate(loop, n=20_000)
    assert lp.plant_state(loop, res.state)[0, 0] == bench.REFERENCE["w1_end_20000"]
    assert res.stats["max_abs_T_gear_Nm"][0] == bench.REFERENCE["max_abs_T_gear_20000"]
    plants = bench.spec_batch_plants(plant, 1000)
    bl = lp.make_closed_loop(plants, sensors, timing, drive, ctrl)
    rb = lp.simulate(bl, n=20_000)
    w1 = lp.plant_state(bl, rb.state)[:, 0]
    assert w1[0] == bench.REFERENCE["w1_end_20000"]  # vehicle 0 is the nominal one
    assert w1.sum() == pytest.approx(bench.REFERENCE["batch_sum_w1_end"], rel=1e-12)
    assert rb.stats["max_abs_T_gear_Nm"].max() == bench.REFERENCE["batch_max_max_abs_T_gear"]


def test_control_reduces_the_oscillation_as_the_spec_says():
    from ocm.jobs.simulate import run_spec_demo

    import tempfile, pathlib

    with tempfile.TemporaryDirectory() as d:
        s = run_spec_demo(pathlib.Path(d))
        for name in ("time_series", "spectrum", "root_locus"):
            png = pathlib.Path(d) / "figures" / f"{name}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert s["linear"]["modulus_margin"] == pytest.approx(0.04, abs=0.006)  # SPEC: about 0.04
    assert s["kpis"]["peak_reduction_db"] > 10.0
    assert s["without_control"]["oscillation_rms_T_gear_Nm"] == pytest.approx(28.8, abs=0.05)
    assert s["with_control"]["oscillation_rms_T_gear_Nm"] == pytest.approx(5.3, abs=0.05)
    assert s["without_control"]["max_abs_T_gear_Nm"] == pytest.approx(160.7, abs=0.05)
    assert s["with_control"]["max_abs_T_gear_Nm"] == pytest.approx(102.9, abs=0.05)


def _run(loop, chunk, record=("T_gear_Nm", "w2_meas_rad_s", "T_ctrl_Nm"), decimation=1):
    return lp.simulate(loop, record=record, chunk_ticks=chunk, decimation=decimation)


@pytest.mark.slow
@pytest.mark.parametrize("ctrl", [False, True])
def test_chunked_runs_equal_one_straight_run(ctrl):
    c = bench.spec_setup()[4] if ctrl else None
    loop = lp.make_closed_loop(two_mass(9.0, backlash_half_width_rad=0.01), NOISY, TimingConfig(), DRIVE, c, seed=5)
    whole = _run(loop, 1 << 20)
    for chunk in (1, 7, 333):
        part = _run(loop, chunk)
        for k in whole.signals:
            np.testing.assert_array_equal(whole.signals[k], part.signals[k])
        np.testing.assert_array_equal(whole.state.S, part.state.S)
    dec = _run(loop, 77, decimation=5)
    np.testing.assert_array_equal(dec.signals["T_gear_Nm"], whole.signals["T_gear_Nm"][::5])
    np.testing.assert_array_equal(dec.t_s, whole.t_s[::5])


def test_same_seed_same_bits_other_seed_other_bits():
    def go(seed):
        loop = lp.make_closed_loop(two_mass(7.0), NOISY, TimingConfig(), DRIVE, seed=seed)
        return _run(loop, 1000).signals["w2_meas_rad_s"]

    np.testing.assert_array_equal(go(1), go(1))
    assert not np.array_equal(go(1), go(2))


@pytest.mark.slow
def test_batch_equals_single_runs_and_threads_do_not_matter():
    rng = np.random.default_rng(0)
    plants = [two_mass(f, J1=0.08 + 0.05 * rng.random(), J2=0.2 + 0.3 * rng.random(),
                       backlash_half_width_rad=0.03 * rng.random()) for f in np.linspace(3.0, 30.0, 11)]
    c = bench.spec_setup()[4]
    rec = ("T_gear_Nm", "w1_rad_s", "T_ctrl_Nm")
    batch1 = lp.simulate(lp.make_closed_loop(plants, NOISY, TimingConfig(), DRIVE, c, seed=9, n_threads=1), record=rec)
    batch2 = lp.simulate(lp.make_closed_loop(plants, NOISY, TimingConfig(), DRIVE, c, seed=9, n_threads=2), record=rec)
    for k in rec:
        np.testing.assert_array_equal(batch1.signals[k], batch2.signals[k])
    for i, p in enumerate(plants):
        single = lp.simulate(lp.make_closed_loop(p, NOISY, TimingConfig(), DRIVE, c, seed=9, vehicle_ids=[i]), record=rec)
        for k in rec:
            np.testing.assert_array_equal(single.signals[k][:, 0], batch1.signals[k][:, i])


def test_substeps_converge_to_the_same_trajectory():
    plant = two_mass(25.0, backlash_half_width_rad=0.005)
    drive = DriveConfig(duration_s=0.5, driver=PRBSProfile(clock_period_samples=5))
    sens = SensorConfig(w2_delay_samples=0, w2_quantisation_rad_s=0.0)
    out = {}
    for m in (1, 4, 16):
        loop = lp.make_closed_loop(plant, sens, TimingConfig(rk4_substeps=m), drive)
        out[m] = lp.simulate(loop, record=("T_gear_Nm",)).signals["T_gear_Nm"][:, 0]
    e1 = np.max(np.abs(out[1] - out[16]))
    e4 = np.max(np.abs(out[4] - out[16]))
    assert e4 < e1 and e4 < 1e-3 * np.max(np.abs(out[16]))


def test_advance_does_not_modify_its_input_state():
    loop = lp.make_closed_loop(two_mass(7.0), NOISY, TimingConfig(), DRIVE, bench.spec_setup()[4])
    s0 = lp.initial_state(loop)
    copy = s0.copy()
    s1, _ = lp.advance(loop, s0, 500)
    for a in ("S", "SR", "CR"):
        np.testing.assert_array_equal(getattr(s0, a), getattr(copy, a))
    assert s0.k == 0 and s1.k == 500
    assert not loop.P.flags.writeable


def test_bad_arguments_are_named():
    loop = lp.make_closed_loop(two_mass(7.0), NOISY, TimingConfig(), DRIVE)
    with pytest.raises(ValueError, match="unknown signal"):
        lp.advance(loop, lp.initial_state(loop), 10, record=("T_gearbox",))
    with pytest.raises(ValueError, match="plant_state must have shape"):
        lp.initial_state(loop, np.zeros(3))
    with pytest.raises(ValueError, match="same plant model"):
        from sim.config import PlantConfig, RoadLoadConfig

        lp.make_closed_loop([two_mass(7.0), PlantConfig(model="extended", load=RoadLoadConfig())], NOISY,
                            TimingConfig(), DRIVE)
    with pytest.raises(ValueError, match="controller record must have shape"):
        lp.make_closed_loop(two_mass(7.0), NOISY, TimingConfig(), DRIVE, np.zeros(3))


def _rt_sets():
    from controller.params import DampingController, ObserverParams, ParameterSet

    def ps(id, num):
        return ParameterSet(id=id, sample_time_s=0.001,
                            observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=150.45663598105114,
                                                    backlash_half_width_rad=0.02, delay_samples=10,
                                                    L=((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))),
                            controller=DampingController(num=num, den=(1.0, -2.3, 1.74, -0.432)))

    return ps("a", (-8.0, 11.2, -3.6)), ps("b", (-5.0, 7.0, -2.25))


def test_the_loop_compares_late_frames_at_their_age_when_the_age_is_known():
    """CAN frames with latency jitter (NOISY: up to 2 ticks late): the loop's real-time layer
    is the per-tick layer given the frames' age, with a ring of N + J estimates; with
    ``w2_age_known = false`` it is the layer that takes every frame as N ticks old (ring N);
    the two differ (the age is used)."""
    from controller import rt

    plant, sensors, timing, drive, _ = bench.spec_setup(3.0)
    a, _ = _rt_sets()
    rec = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_est_Nm", "T_driver_Nm", "w2_age_samples",
           "T_gear_hat_Nm")  # fmt: skip
    out = {}
    for known in (True, False):
        sens = NOISY.model_copy(update={"w2_age_known": known, "w2_delay_samples": a.observer.delay_samples})
        loop = lp.make_closed_loop(plant, sens, timing, drive, a, seed=4)
        assert int(loop.ints[lp.I_NRING]) == a.observer.delay_samples + (NOISY.w2_jitter_samples if known else 0)
        sig = {k: v[:, 0] for k, v in lp.simulate(loop, record=rec).signals.items()}
        R = rt.make_realtime(a, w2_jitter_samples=NOISY.w2_jitter_samples if known else 0)
        Y, _ = rt.run(R, rt.initial_rt_state(R), np.column_stack([sig[k] for k in rec[:7]]))
        np.testing.assert_array_equal(Y[:, 2], sig["T_gear_hat_Nm"])
        out[known] = sig["T_gear_hat_Nm"]
    assert np.max(np.abs(out[True] - out[False])) > 1e-3


@pytest.mark.parametrize("crossfade_s", [0.0, 0.1])
def test_per_tick_api_equals_the_compiled_loop_across_a_swap(crossfade_s):
    from controller import rt

    plant, sensors, timing, drive, _ = bench.spec_setup(6.0)
    a, b = _rt_sets()
    loop = lp.make_closed_loop(plant, NOISY, timing, drive, a, seed=4)
    rec = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_est_Nm", "T_driver_Nm", "w2_age_samples",
           "T_ctrl_Nm", "T_ref_Nm", "T_gear_hat_Nm")  # fmt: skip
    s0 = lp.initial_state(loop)
    s1, r1 = lp.advance(loop, s0, 2500, record=rec)
    loop2, s1b = lp.swap_parameters(loop, s1, b, crossfade_s=crossfade_s)
    s2, r2 = lp.advance(loop2, s1b, 3500, record=rec)
    sig = {k: np.r_[r1[k][:, 0], r2[k][:, 0]] for k in rec}
    R = rt.make_realtime(a, w2_jitter_samples=NOISY.w2_jitter_samples)
    S = rt.initial_rt_state(R)
    U = np.column_stack([sig[k] for k in rec[:7]])
    out = []
    for k in range(U.shape[0]):
        if k == 2500:
            R, S = rt.swap(R, S, b, crossfade_s=crossfade_s)
        out.append(rt.step(R, S, U[k]).copy())
    out = np.array(out)
    np.testing.assert_array_equal(out[:, 1], sig["T_ctrl_Nm"])
    np.testing.assert_array_equal(out[:, 0], sig["T_ref_Nm"])
    np.testing.assert_array_equal(out[:, 2], sig["T_gear_hat_Nm"])
    c = lp.rt_counters(loop2, s2)
    assert c["n_swaps"][0] == (1.0 if crossfade_s else 0.0)
    assert c["active_slot"][0] == (1.0 if crossfade_s else 0.0)


@pytest.mark.slow
def test_swap_selected_vehicles_of_a_batch():
    plant, sensors, timing, drive, _ = bench.spec_setup(1.0)
    a, b = _rt_sets()
    plants = bench.spec_batch_plants(plant, 20)
    loop = lp.make_closed_loop(plants, sensors, timing, drive, a)
    s, _ = lp.advance(loop, lp.initial_state(loop), 300)
    loop2, s2 = lp.swap_parameters(loop, s, b, crossfade_s=0.05, vehicles=[3, 17])
    s3, _ = lp.advance(loop2, s2, 300)
    c = lp.rt_counters(loop2, s3)
    assert list(np.flatnonzero(c["n_swaps"])) == [3, 17]
    with pytest.raises(ValueError, match="vehicles must be"):
        lp.swap_parameters(loop, s, b, vehicles=[20])
    with pytest.raises(ValueError, match="ParameterSet"):
        lp.swap_parameters(lp.make_closed_loop(plant, sensors, timing, drive, None), s, b)


def test_an_injected_fault_compiles_its_selects_in_and_clearing_it_restores_the_bits():
    """``inject_sensor_fault`` sets the loop's F_FAULTS feature (the fault selects compiled in)
    while some vehicle has a fault, and clears it with the last one: a run that had a w1 NaN
    fault for 50 ticks differs from a clean one there; with the fault cleared, the loop with
    the selects compiled out and the same loop with them compiled in (forced) give the same
    bits on the same state, so compiling them out changes nothing but the speed."""
    from ocm.loop.layout import F_FAULTS

    plant, sensors, timing, drive, _ = bench.spec_setup(2.0)
    a, _ = _rt_sets()
    loop = lp.make_closed_loop(plant, sensors, timing, drive, a, seed=1)
    assert not loop.features & F_FAULTS
    s0, _ = lp.advance(loop, lp.initial_state(loop), 300)
    faulty = lp.inject_sensor_fault(loop, "w1", "nan")
    assert faulty.features & F_FAULTS
    both = lp.inject_sensor_fault(faulty, "T_mot", "stuck", 3.0)
    assert lp.inject_sensor_fault(both, "w1", None).features & F_FAULTS  # T_mot still has one
    s1, r1 = lp.advance(faulty, s0, 50, record=("T_ctrl_Nm",))
    _, r_clean = lp.advance(loop, s0, 50, record=("T_ctrl_Nm",))
    assert not np.array_equal(r1["T_ctrl_Nm"], r_clean["T_ctrl_Nm"])
    cleared = lp.inject_sensor_fault(faulty, "w1", None)
    assert not cleared.features & F_FAULTS
    forced = replace(cleared, features=cleared.features | F_FAULTS)
    rec = ("T_ctrl_Nm", "T_gear_Nm", "w1_meas_rad_s", "T_mot_est_Nm", "w2_meas_rad_s")
    e1, x1 = lp.advance(cleared, s1, 700, record=rec)
    e2, x2 = lp.advance(forced, s1, 700, record=rec)
    for k in rec:
        np.testing.assert_array_equal(x1[k], x2[k])
    np.testing.assert_array_equal(e1.S, e2.S)
