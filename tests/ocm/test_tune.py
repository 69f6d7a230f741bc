"""Tuning on the nonlinear loop: the score and one short run."""

import math

import numpy as np
import pytest

from ocm.evaluate.tune import TARGETS, score


def test_score_is_zero_exactly_when_every_target_is_met():
    good = {"peak_reduction_db": 25.0, "peak_reduction_at_f0_db": 33.0, "out_of_band_excess_db": 1.0,
            "settling_time_s": 0.15, "stationary_torque_change": 0.0005}
    assert score(good, 0.55) == 0.0
    for key, bad in (("peak_reduction_db", 15.0), ("peak_reduction_at_f0_db", 20.0), ("out_of_band_excess_db", 6.0),
                     ("settling_time_s", 1.0), ("stationary_torque_change", 0.01), ("settling_time_s", math.nan)):
        assert score(dict(good, **{key: bad}), 0.55) > 0.0
    assert score(good, 0.3) > 0.0
    assert set(TARGETS) >= {"peak_reduction_db", "modulus_margin"}


@pytest.mark.slow
def test_a_short_tuning_run_returns_a_valid_set():
    from cognitive.design import NominalPlant
    from ocm.jobs import bench
    from ocm.evaluate.tune import tune_controller

    plant, sensors, timing, _, _ = bench.spec_setup()
    nom = NominalPlant(0.1, 0.35, plant.stiffness_Nm_per_rad, 0.05, 0.02, 40.0, 0.7, 0.5)
    L = np.array([[0.32, -0.03], [0.013, 0.016], [-0.036, 0.01]])
    ps, k, f = tune_controller(plant, sensors, timing, nom, L, 10, popsize=2, generations=1, seed=3)
    b = np.convolve([1.0, -1.0], ps.controller.num)
    assert abs(np.sum(b)) < 1e-9
    assert f >= 0.0 and np.isfinite(k["peak_reduction_db"]) and np.isfinite(k["modulus_margin"])
