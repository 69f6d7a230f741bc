"""The EKF observer against filterpy's ExtendedKalmanFilter, and its safety."""

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from controller import ekf
from ocm import loop as lp
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig


def params(N=10):
    return ekf.make_ekf(0.1, 0.35, 150.45663598105114, 0.02, 0.001, N)


def recorded_inputs(n=1500, N=10):
    plant = PlantConfig(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=150.45663598105114, backlash_half_width_rad=0.02)
    drive = DriveConfig(duration_s=n * 0.001, driver=StepsProfile(points=[(0.0, 0.0), (0.1, 60.0), (0.8, -20.0)], ramp_s=0.03))
    loop = lp.make_closed_loop(plant, SensorConfig(w2_delay_samples=N, w2_quantisation_rad_s=0.5), TimingConfig(), drive)
    r = lp.simulate(loop, record=("w1_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_Nm", "T_gear_Nm")).signals
    return {k: v[:, 0] for k, v in r.items()}


class _Oracle(ExtendedKalmanFilter):
    def __init__(self, p):
        super().__init__(p.n, 2)
        self.rec = p.record()
        self.Q = p.Q.copy()
        self.R = p.R.copy()
        self.P = np.eye(p.n)

    def predict_x(self, u=0):
        out = np.empty_like(self.x)
        ekf.f_model(self.rec, self.x, u, out)
        self.x = out


@pytest.mark.slow
@pytest.mark.parametrize("N", [0, 10])
def test_ekf_equals_filterpy(N):
    p = params(N)
    s = ekf.initial_ekf_state(p)
    o = _Oracle(p)
    o.x = np.zeros(p.n)
    H = np.zeros((2, p.n))
    H[0, 0] = 1.0
    H[1, 2 + N if N else 1] = 1.0
    u = recorded_inputs(N=N)
    for k in range(1, 1500):  # from tick 1: w2 is valid once the first frame has arrived
        if u["w2_valid"][k] == 0.0:
            continue
        ekf.step(p, s, u["w1_rad_s"][k], u["w2_meas_rad_s"][k], 1.0, u["T_mot_Nm"][k])
        o.update(np.array([u["w1_rad_s"][k], u["w2_meas_rad_s"][k]]), lambda x: H, lambda x: H @ x)
        F = np.empty((p.n, p.n))
        ekf.jacobian(o.rec, o.x, F)
        o.F = F
        o.predict(u=u["T_mot_Nm"][k])
        np.testing.assert_allclose(s.x, o.x, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(s.P, o.P, rtol=1e-6, atol=1e-12)


def test_ekf_tracks_the_shaft_torque_and_survives_bad_inputs():
    p = params()
    s = ekf.initial_ekf_state(p)
    u = recorded_inputs()
    tgh = np.array([ekf.step(p, s, u["w1_rad_s"][k], u["w2_meas_rad_s"][k], u["w2_valid"][k], u["T_mot_Nm"][k])
                    for k in range(1500)])
    err = tgh[600:] - u["T_gear_Nm"][600:]
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.sqrt(np.mean(u["T_gear_Nm"][600:] ** 2))
    x0 = s.x.copy()
    for bad in (np.nan, np.inf):
        ekf.step(p, s, bad, bad, 1.0, bad)
    np.testing.assert_array_equal(s.x, x0)  # nothing non-finite got in
    assert np.all(np.isfinite(s.P))
