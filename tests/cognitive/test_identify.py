"""Grey-box identification: recovers the truth from guesses a factor 2 off, standard errors that
match the spread over noise realisations, on-board windows without T_load, bad input."""

import json

import numpy as np
import pytest

from cognitive.identify import IdentificationError, Record, design_prbs, identify, identify_window
from ocm.jobs.identification import simulated_record
from ocm.evaluate.paper import paper_setup
from sim.config import CoefficientLoadConfig, DriveConfig, SensorConfig, StepsProfile, TimingConfig, UnevenPedal
from sim.plant import effective_J2
from tests.conftest import two_mass

TIMING = TimingConfig(sample_time_s=0.001)
REALISTIC = dict(w1_noise_rad_s=0.01, w2_noise_rad_s=0.05, T_load_noise_Nm=1.0)
NAMES = ("J2_kgm2", "stiffness_Nm_per_rad", "backlash_half_width_rad")


def columns(plant, sensors, drive, seed=0, timing=TIMING, input_kind="T_ref"):
    return simulated_record(plant, sensors, timing, drive, seed=seed, input_kind=input_kind)


def truth_of(plant):
    return {"J2_kgm2": effective_J2(plant), "stiffness_Nm_per_rad": plant.stiffness_Nm_per_rad,
            "backlash_half_width_rad": plant.backlash_half_width_rad}  # fmt: skip


def guess(plant, j2=1.0, c=1.0, b=1.0):
    return plant.model_copy(update=dict(J2_kgm2=effective_J2(plant) * j2, stiffness_Nm_per_rad=plant.stiffness_Nm_per_rad * c,
                                        backlash_half_width_rad=plant.backlash_half_width_rad * b, load=CoefficientLoadConfig()))  # fmt: skip


def rel_errors(res, truth):
    return {k: abs(res.params[k] / truth[k] - 1.0) for k in truth}


@pytest.fixture(scope="module")
def paper():
    plant, sensors, _ = paper_setup()
    return plant, sensors


@pytest.mark.parametrize("factors", [(2, 2, 2), (0.5, 0.5, 0.5), (2, 0.5, 0.5), (0.5, 2, 2)])
def test_prbs_noise_free_recovers_the_truth_from_guesses_a_factor_2_off(paper, factors):
    plant, sensors = paper
    sensors = sensors.model_copy(update=dict(w2_quantisation_rad_s=0.0))
    drive = design_prbs(plant, 0.001, 20.0)
    rec = Record.from_columns(columns(plant, sensors, drive), 0.001)
    res = identify(rec, guess(plant, *factors), sensors, TIMING)
    err = rel_errors(res, truth_of(plant))
    assert max(err.values()) < 0.002, err
    assert res.identifiable and res.at_bound == ()
    assert min(res.fit_percent.values()) > 99.0


def test_a_stiffness_guess_far_off_restarts_from_the_records_own_oscillation(paper):
    """From a stiffness 8 times low (the guessed first mode 2.5 Hz against 7) the local fit ends
    on the search bound; the identification then starts again where the guess's first mode is
    the record's own oscillation (w1's spectrum: the paper drive's 7 Hz) and recovers the truth,
    saying it restarted. From a guess a factor 2 off no restart is needed (above)."""
    from cognitive.identify import _identify, record_mode_hz
    from sim.plant import first_mode_hz

    plant, sensors = paper
    sensors = sensors.model_copy(update=dict(w2_quantisation_rad_s=0.0))
    rec = Record.from_columns(columns(plant, sensors, design_prbs(plant, 0.001, 20.0)), 0.001)
    assert record_mode_hz(rec) == pytest.approx(first_mode_hz(plant), rel=0.05)
    far = guess(plant, 1.0, 1.0 / 8.0, 1.0)
    kw = dict(estimate=NAMES, horizon_s=0.2, load="measured", max_rel_std_error=0.05, min_fit_percent=80.0, max_iter=100)
    once = _identify(rec, far, sensors, TIMING, **kw)
    assert not once.identifiable and "stiffness_Nm_per_rad" in once.at_bound
    res = identify(rec, far, sensors, TIMING)
    assert max(rel_errors(res, truth_of(plant)).values()) < 0.002 and res.identifiable, res.reason
    assert "restarted from the stiffness" in res.reason and res.nfev > once.nfev


@pytest.mark.slow
def test_prbs_with_realistic_sensors_within_1_percent_and_fit_above_95(paper):
    plant, sensors = paper
    sensors = sensors.model_copy(update=REALISTIC)
    rec = Record.from_columns(columns(plant, sensors, design_prbs(plant, 0.001, 20.0)), 0.001)
    res = identify(rec, guess(plant, 1.8, 0.6, 1.7), sensors, TIMING)
    err = rel_errors(res, truth_of(plant))
    assert max(err.values()) < 0.01, err
    assert min(res.fit_percent.values()) >= 95.0, res.fit_percent
    assert res.identifiable, res.reason
    assert 0.5 < res.confidence <= 1.0
    # the free run over the whole record is reported beside the horizon fit
    assert set(res.free_run_fit_percent) == {"w1_rad_s", "w2_rad_s"}
    json.dumps(res.as_dict())


@pytest.mark.slow
def test_standard_errors_match_the_spread_over_noise_realisations(paper):
    """Cluster-robust errors against the spread of the estimates over 8 sensor-noise seeds (the
    Gauss-Newton errors that assume white residuals are reported too small by a factor 10-30)."""
    plant, sensors = paper
    sensors = sensors.model_copy(update=REALISTIC)
    drive = design_prbs(plant, 0.001, 20.0)
    nominal = guess(plant, 1.5, 0.7, 1.5)
    est, se = [], []
    for seed in range(8):
        res = identify(Record.from_columns(columns(plant, sensors, drive, seed=seed), 0.001), nominal, sensors, TIMING)
        est.append([res.params[k] for k in NAMES])
        se.append([res.std_errors[k] for k in NAMES])
    spread = np.std(est, axis=0, ddof=1)
    ratio = np.median(se, axis=0) / spread
    assert np.all((ratio > 0.5) & (ratio < 2.0)), dict(zip(NAMES, ratio))


def normal_driving(duration_s=60.0, seed=0):
    """Uneven tip-ins and tip-outs through zero torque, no PRBS, no measuring wheels."""
    rng = np.random.default_rng(seed)
    t, pts = 0.0, [(0.0, 0.0)]
    while t < duration_s - 2.0:
        t += rng.uniform(1.2, 2.5)
        pts.append((t, float(rng.choice([-1, 1]) * rng.uniform(10, 40) + rng.uniform(0, 50))))
    return DriveConfig(duration_s=duration_s, driver=StepsProfile(points=pts, ramp_s=0.04),
                       uneven=UnevenPedal(std_Nm=1.0, band_hz=(0.2, 2.0)), seed=seed)  # fmt: skip


@pytest.mark.slow
def test_onboard_window_without_T_load_estimates_stiffness_and_backlash(paper):
    plant, sensors = paper
    sensors = sensors.model_copy(update=REALISTIC)
    cols = columns(plant, sensors, normal_driving(), input_kind="T_mot")
    cols.pop("T_load_Nm")
    rec = Record.from_columns(cols, 0.001)
    res = identify_window(rec, guess(plant, 1.3, 0.7, 1.6), sensors, TIMING)
    err = rel_errors(res, truth_of(plant))
    assert err["stiffness_Nm_per_rad"] < 0.05 and err["backlash_half_width_rad"] < 0.10, err
    assert res.identifiable and res.confidence > 0.5, res.reason


@pytest.mark.slow
@pytest.mark.parametrize(
    "f0, J1, J2, delay, frame, q",
    [(2.0, 0.3, 2.0, 4, 1, 0.2), (20.0, 0.05, 0.2, 3, 5, 0.3), (40.0, 0.02, 0.1, 15, 2, 0.5)],
)
def test_other_drive_trains_delays_and_frame_periods(f0, J1, J2, delay, frame, q):
    plant = two_mass(f0, J1=J1, J2=J2, backlash_half_width_rad=0.015, damping_Nms_per_rad=0.02)
    sensors = SensorConfig(w2_delay_samples=delay, w2_frame_period_samples=frame, w2_quantisation_rad_s=q,
                           w2_noise_rad_s=0.02, w1_noise_rad_s=0.005)  # fmt: skip
    rec = Record.from_columns(columns(plant, sensors, design_prbs(plant, 0.001, 20.0)), 0.001)
    res = identify(rec, guess(plant, 0.6, 1.7, 0.6), sensors, TIMING)
    err = rel_errors(res, truth_of(plant))
    assert max(err.values()) < 0.01, err
    assert res.identifiable, res.reason


@pytest.fixture(scope="module")
def prbs_columns(paper):
    plant, sensors = paper
    return columns(plant, sensors.model_copy(update=REALISTIC), design_prbs(plant, 0.001, 20.0)), plant, sensors


def test_nan_rows_leave_their_segments_out(prbs_columns):
    cols, plant, sensors = prbs_columns
    cols = {k: v.copy() for k, v in cols.items()}
    cols["w1_rad_s"][5000:5010] = np.nan
    cols["T_ref_Nm"][12345] = np.nan
    res = identify(Record.from_columns(cols, 0.001), guess(plant, 1.5, 1.5, 1.5), sensors, TIMING)
    assert res.excluded_segments >= 2
    assert max(rel_errors(res, truth_of(plant)).values()) < 0.01


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda c: c.pop("w1_rad_s"), "lacks the column"),
        (lambda c: (c.pop("T_ref_Nm"),), "lacks the column"),
        (lambda c: c["t_s"].__setitem__(100, c["t_s"][98]), "increase strictly"),
        (lambda c: c["t_s"].__setitem__(slice(500, None), c["t_s"][500:] + 0.0005), "uniformly sampled"),
        (lambda c: c.__setitem__("t_s", c["t_s"] * 2.0), "sample_time_s"),
    ],
)
def test_bad_records_get_a_clear_error(prbs_columns, mutate, message):
    cols = {k: v.copy() for k, v in prbs_columns[0].items()}
    mutate(cols)
    with pytest.raises(IdentificationError, match=message):
        Record.from_columns(cols, 0.001)


def test_short_and_unexciting_records_are_refused(prbs_columns):
    cols, plant, sensors = prbs_columns
    short = Record.from_columns({k: v[:800] for k, v in cols.items()}, 0.001)
    with pytest.raises(IdentificationError, match="at least"):
        identify(short, plant, sensors, TIMING)
    flat = {k: v.copy() for k, v in cols.items()}
    flat["T_ref_Nm"][:] = 5.0
    with pytest.raises(IdentificationError, match="no excitation"):
        identify(Record.from_columns(flat, 0.001), plant, sensors, TIMING)
    with pytest.raises(IdentificationError, match="T_load_Nm"):
        no_load = {k: v for k, v in cols.items() if k != "T_load_Nm"}
        identify(Record.from_columns(no_load, 0.001), plant, sensors, TIMING, load="measured")


def test_backlash_without_zero_crossings_is_marked_not_identifiable(paper):
    """A PRBS that never leaves one flank of the gear: the backlash is not in the data."""
    plant, sensors = paper
    sensors = sensors.model_copy(update=REALISTIC)
    drive = design_prbs(plant, 0.001, 20.0, level_Nm=3.0, offset_Nm=60.0)
    rec = Record.from_columns(columns(plant, sensors, drive), 0.001)
    res = identify(rec, guess(plant, 1.2, 0.8, 1.5), sensors, TIMING)
    assert not res.identifiable
    assert "backlash_half_width_rad" in res.reason
    assert res.confidence < 0.5


def test_cli_identify_writes_the_result_and_the_figure(tmp_path, prbs_columns):
    from typer.testing import CliRunner

    from ocm.cli import app
    from ocm.store.tables import write_table

    cols, plant, sensors = prbs_columns
    data = write_table(tmp_path / "drive.parquet", cols)
    cfg = tmp_path / "exp.toml"
    cfg.write_text(
        "[nominal]\nJ1_kgm2 = 0.1\nJ2_kgm2 = 3.0\nstiffness_Nm_per_rad = 90.0\nbacklash_half_width_rad = 0.03\n"
        "[sensors]\nw2_delay_samples = 10\nw2_quantisation_rad_s = 0.5\nw2_noise_rad_s = 0.05\n"
    )
    r = CliRunner().invoke(app, ["identify", str(data), "--config", str(cfg), "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "out" / "identification.json").read_text())
    assert set(doc) >= {"params", "std_errors", "fit_percent", "identifiable", "elapsed_s"}
    assert abs(doc["params"]["stiffness_Nm_per_rad"] / plant.stiffness_Nm_per_rad - 1) < 0.01
    assert doc["identifiable"]["value"] is True
    assert (tmp_path / "out" / "figures" / "identification_fit.png").stat().st_size > 10_000
    # CSV reads the same way; a bad file and a bad column are input errors (exit 2)
    write_table(tmp_path / "drive.csv", {k: v[:800] for k, v in cols.items()})
    bad = CliRunner().invoke(app, ["identify", str(tmp_path / "drive.csv"), "--config", str(cfg), "--out", str(tmp_path / "o2")])
    assert bad.exit_code == 2 and "at least" in bad.output
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    bad = CliRunner().invoke(app, ["identify", str(tmp_path / "junk.parquet"), "--config", str(cfg), "--out", str(tmp_path / "o3")])
    assert bad.exit_code == 2 and "junk.parquet" in bad.output
    bad = CliRunner().invoke(app, ["identify", str(data), "--config", str(cfg), "--out", str(tmp_path / "o4"), "--estimate", "mass"])
    assert bad.exit_code == 2 and "mass" in bad.output


def test_structured_solver_reaches_the_optimum_scipy_least_squares_finds(prbs_columns):
    """The block Levenberg-Marquardt (Schur complement on theta) against scipy's trf with the
    problem's sparsity pattern, as the oracle, on a 3 s record."""
    from scipy.optimize import least_squares

    import cognitive.identify as ci

    cols, plant, sensors = prbs_columns
    rec = Record.from_columns({k: v[:3000] for k, v in cols.items()}, 0.001)
    prob = ci._Problem(rec, ci.open_loop_model(guess(plant, 1.3, 0.8, 1.2)), TIMING, ci.DEFAULT_ESTIMATE, 10, 1, 100,
                       True, (0.15, 0.15))  # fmt: skip
    x0 = np.concatenate([np.zeros(3), prob.initial_segments(prob.guess).ravel()])
    ours = ci._lm(prob, x0, 200, ftol=1e-12)
    ref = least_squares(prob.residuals, x0, jac_sparsity=prob.sparsity(), method="trf", x_scale="jac",
                        tr_solver="lsmr", ftol=1e-12, xtol=1e-12, gtol=1e-12)  # fmt: skip
    assert ours.success
    # the backlash makes the cost piecewise smooth: both end in minima within 1e-4 of each
    # other's cost and 0.1 % of each other's parameters
    assert ours.cost <= ref.cost * (1 + 1e-4)
    assert np.allclose(ours.x[:3], ref.x[:3], atol=1e-3)


def test_shaft_damping_and_motor_bandwidth_can_be_estimated_too(paper):
    """From T_ref (the motor loop in the model): d and the torque loop's bandwidth beside J2, C
    and the backlash; from T_mot the bandwidth is not in the data and is refused."""
    plant, sensors = paper
    plant = plant.model_copy(update={"damping_Nms_per_rad": 0.5})
    sensors = sensors.model_copy(update=dict(w2_quantisation_rad_s=0.05))
    rec = Record.from_columns(columns(plant, sensors, design_prbs(plant, 0.001, 20.0)), 0.001)
    names = NAMES + ("damping_Nms_per_rad", "motor_bandwidth_hz")
    g = guess(plant, 1.3, 0.8, 1.3).model_copy(update={"damping_Nms_per_rad": 1.0,
                                                       "motor": plant.motor.model_copy(update={"bandwidth_hz": 30.0})})
    res = identify(rec, g, sensors, TIMING, estimate=names)
    assert abs(res.params["damping_Nms_per_rad"] / 0.5 - 1) < 0.05
    assert abs(res.params["motor_bandwidth_hz"] / plant.motor.bandwidth_hz - 1) < 0.01
    assert max(rel_errors(res, truth_of(plant)).values()) < 0.005
    cols = columns(plant, sensors, design_prbs(plant, 0.001, 20.0), input_kind="T_mot")
    with pytest.raises(IdentificationError, match="bandwidth"):
        identify(Record.from_columns(cols, 0.001), g, sensors, TIMING, estimate=names)


@pytest.mark.parametrize("input_kind, load", [("T_ref", "measured"), ("T_mot", "unknown"), ("T_ref", "unknown")])
def test_the_jacobians_lane_runs_are_the_single_runs_bit_for_bit(paper, input_kind, load):
    """The forward-difference Jacobian's runs eight at a time (sim.openloop.run_segments_lanes)
    give each run's residuals as its own run does: theta and segment perturbations, a tile
    that is not full, and a second tile; with the motor bandwidth estimated (its lanes' motor
    states differ) where T_ref drives the motor loop."""
    from cognitive.identify import _Problem, open_loop_model

    plant, sensors = paper
    drive = DriveConfig(duration_s=4.0, driver=StepsProfile(points=[(0.0, 0.0), (0.5, 60.0), (2.0, -20.0), (3.0, 40.0)],
                                                          ramp_s=0.03), uneven=UnevenPedal(std_Nm=2.0), seed=2)  # fmt: skip
    rec = Record.from_columns(columns(plant, sensors, drive, input_kind=input_kind), 0.001)
    est = NAMES + (("motor_bandwidth_hz",) if input_kind == "T_ref" else ())
    prob = _Problem(rec, open_loop_model(guess(plant, 1.3, 0.8, 1.2)), TIMING, est, sensors.w2_delay_samples,
                    sensors.w2_frame_period_samples, 60, load == "measured", (0.1, 0.2))  # fmt: skip
    x0 = np.concatenate([np.zeros(len(est)), prob.initial_segments(prob.plant(np.zeros(len(est)))).ravel()])
    rng = np.random.default_rng(0)
    xs = []
    for m in range(11):  # two tiles, the second one not full
        x = x0.copy()
        x[: len(est)] += rng.normal(0.0, 0.05, len(est)) if m % 2 else 0.0
        prob.seg(x)[:, m % prob.n_seg_par] += 1e-3 * (m + 1)
        xs.append(x)
    lanes = prob.residuals_lanes(xs)
    for x, r in zip(xs, lanes):
        assert np.array_equal(r, prob.residuals(x))
    assert not np.array_equal(lanes[0], lanes[1])
