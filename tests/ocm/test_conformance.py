"""The compiled kernels and the same code interpreted (NUMBA_DISABLE_JIT=1) give the same bits."""

import os
import subprocess
import sys

import numpy as np
import pytest

CASE = r"""
import sys
import numpy as np
from ocm import loop as lp
from ocm.jobs import bench
from sim.config import DriveConfig, ExtendedConfig, PlantConfig, RoadLoadConfig, SensorConfig, StepsProfile, TimingConfig, UnevenPedal

def case(name):
    plant, sensors, timing, drive, ctrl = bench.spec_setup()
    if name == "spec":
        return lp.make_closed_loop(plant, sensors, timing, drive, ctrl), 2000
    noisy = SensorConfig(w2_delay_samples=6, w2_quantisation_rad_s=0.3, w2_noise_rad_s=0.2, w1_noise_rad_s=0.05,
                         w2_jitter_samples=3, w2_frame_period_samples=2, w2_frame_loss_probability=0.1,
                         w2_min_speed_rad_s=1.0, T_mot_lag_s=0.003)
    drv = DriveConfig(duration_s=1.0, driver=StepsProfile(points=[(0.0, 0.0), (0.1, 90.0), (0.5, -30.0)], ramp_s=0.02),
                      uneven=UnevenPedal(std_Nm=3.0), brake=StepsProfile(points=[(0.0, 0.0), (0.4, 200.0)], ramp_s=0.05))  # (within the 600 ticks run)
    if name == "noisy_batch":
        plants = bench.spec_batch_plants(plant, 3)
        return lp.make_closed_loop(plants, noisy, TimingConfig(rk4_substeps=2), drv, ctrl, seed=11), 600
    ext = PlantConfig(model="extended", J2_kgm2=0.05, load=RoadLoadConfig(),
                      extended=ExtendedConfig(progressive_stiffness_Nm_per_rad3=1e5, impact_damping_Nms_per_rad2=20.0,
                                              motor_coulomb_Nm=0.5, ripple_amplitude_Nm=1.0))
    return lp.make_closed_loop(ext, noisy, TimingConfig(rk4_substeps=2), drv, ctrl, seed=2), 600

loop, n = case(sys.argv[1])
res = lp.simulate(loop, n=n, chunk_ticks=257, record=("T_gear_Nm", "w2_meas_rad_s", "T_ctrl_Nm", "w1_meas_rad_s"))
np.save(sys.argv[2], np.stack([res.signals[k] for k in sorted(res.signals)]))
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["spec", "noisy_batch", "extended"])
def test_interpreted_equals_compiled(tmp_path, name):
    script = tmp_path / "case.py"
    script.write_text(CASE)
    out = {}
    for mode, env in (("jit", {}), ("py", {"NUMBA_DISABLE_JIT": "1"})):
        path = tmp_path / f"{mode}.npy"
        r = subprocess.run([sys.executable, str(script), name, str(path)], env=dict(os.environ, **env),
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = np.load(path)
    assert np.all(np.isfinite(out["jit"]))
    np.testing.assert_array_equal(out["jit"], out["py"])
