"""The seed's drive with and without a damping controller: backlash crossings and KPIs."""

import numpy as np

from controller.params import DampingController, ObserverParams, ParameterSet
from ocm import bench
from ocm.paper import paper_drive, with_and_without
from sim.analysis import oscillation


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
    Td = off["T_driver_Nm"]
    zc = np.flatnonzero(np.sign(Td[1:]) != np.sign(Td[:-1]))
    # crossings of a tip-in or tip-out through zero (not the pedal's jitter around zero)
    zc = [i for i in zc if abs(Td[min(i + 60, Td.size - 1)] - Td[max(i - 60, 0)]) > 20.0]
    assert len(zc) >= 5
    for i in zc:
        a_off = np.abs(oscillation(off["T_gear_Nm"], 0.001, 7.0))[i : i + 400].max()
        a_on = np.abs(oscillation(on["T_gear_Nm"], 0.001, 7.0))[i : i + 400].max()
        assert a_on <= a_off, (i, a_on, a_off)
    assert k["peak_reduction_db"] > 15.0
    assert k["stationary_torque_change"] < 0.01
    from ocm.paper import damping_report

    rep = damping_report(plant, sensors, timing, ps)
    assert rep["settling_time_uncontrolled_s"] > 1.0  # the undamped mode rings for seconds
    assert np.isfinite(rep["settling_time_s"])
    # (this controller never settles below 5 % either: its lightly damped 27 Hz loop mode and
    # the w2 quantisation keep T_gear moving; a real design must)
