"""python-control interoperability: the loop exported as discrete python-control systems agrees
with the project's own analysis (frequency responses, poles, margins), and a G_c given as a
control.TransferFunction becomes a DampingController (with its zero at z = 1 checked)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.design.frequency import gear_torque_row, loop_margins
from ocm.evaluate.paper import paper_setup

# the module on one xdist worker: its module fixtures (designs, runs) are built once, not on each worker
pytestmark = pytest.mark.xdist_group("pycontrol")


@pytest.fixture(scope="module", params=[(7.0, 10), (20.0, 5)])
def designed(request):
    f0, N = request.param
    plant, _, timing = paper_setup()
    p = ds.NominalPlant.from_plant(plant)
    p = p.scaled(C=(f0 / p.f0_hz) ** 2)
    r = ds.design_convex(p, timing.sample_time_s, N)
    return p, r, lin.control_systems(r.parameter_set, p.linear(timing.sample_time_s), gear_torque_row(p))


def test_frequency_responses_and_poles_agree(designed):
    p, r, sy = designed
    ps = r.parameter_set
    ol = lin.open_loop(p.linear(ps.sample_time_s), ps)
    w = lin.margin_grid(ps.sample_time_s)
    L = lin.open_loop_transfer(ol, ps, w)
    np.testing.assert_allclose(control.frequency_response(sy.loop, w).complex.ravel(), -L, rtol=1e-9, atol=1e-12)
    H = lin.loop_response(ol, w)
    np.testing.assert_allclose(control.frequency_response(sy.H, w).complex.ravel(), H, rtol=1e-9, atol=1e-12)
    Gc = lin.gc_at(ps.controller, np.exp(-1j * w * ps.sample_time_s))
    np.testing.assert_allclose(control.frequency_response(sy.Gc, w).complex.ravel(), Gc, rtol=1e-9, atol=1e-12)
    # the closed loop's poles: those of the project's closed-loop matrix (the delay lines' poles
    # at z = 0 form defective blocks whose computed eigenvalues scatter by eps^(1/N); left out)
    big = lambda z: np.sort_complex(z[np.abs(z) > 0.05])  # noqa: E731
    mine = big(np.linalg.eigvals(lin.closed_loop_matrix(ol, ps.controller)))
    theirs = big(control.poles(sy.closed))
    assert mine.size == theirs.size > 10
    np.testing.assert_allclose(theirs, mine, rtol=0, atol=1e-9)
    # the observer and the plant: the composed loop is the same system
    assert control.poles(sy.observer).size + control.poles(sy.plant).size == ol.A.shape[0]
    assert sy.plant.input_labels == ["T_ref"] and sy.observer.output_labels == ["T_gear_hat"]
    assert sy.closed.output_labels == ["T_gear", "T_gear_hat", "T_ctrl"]


def test_margins_agree(designed):
    """python-control's stability margins of the exported loop (negative-feedback convention)
    are the project's margin definitions evaluated at python-control's frequencies, to 1e-9;
    the project's values on its grid of 2000 frequencies are within that grid's resolution."""
    p, r, sy = designed
    ps = r.parameter_set
    ts = ps.sample_time_s
    ol = lin.open_loop(p.linear(ts), ps)
    w = lin.margin_grid(ts)
    frd = control.frd(control.frequency_response(sy.loop, w).complex.ravel(), w, dt=ts)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(frd)
    L = lambda x: lin.open_loop_transfer(ol, ps, np.array([x]))[0]  # noqa: E731
    assert abs(1.0 - L(wms)) == pytest.approx(sm, rel=1e-9)
    if math.isfinite(gm):
        assert 1.0 / abs(L(wpc)) == pytest.approx(gm, rel=1e-9)
    assert abs(abs(L(wgc)) - 1.0) < 1e-6
    assert 180.0 - math.degrees(abs(np.angle(-L(wgc)))) == pytest.approx(pm, abs=1e-6)
    mm, g, ph = loop_margins(lin.open_loop_transfer(ol, ps))
    assert mm == pytest.approx(sm, abs=1e-5) and mm >= sm - 1e-9
    assert mm == r.report.modulus_margin[0]
    if math.isfinite(gm):
        assert g == pytest.approx(gm, rel=1e-4)
    assert ph == pytest.approx(pm, abs=1.0)


def test_controller_from_a_transfer_function(designed):
    p, r, sy = designed
    c = lin.controller_from_tf(sy.Gc, r.parameter_set.sample_time_s)
    np.testing.assert_allclose(c.num, r.parameter_set.controller.num, rtol=1e-12)
    np.testing.assert_allclose(c.den, r.parameter_set.controller.den, rtol=1e-15)
    # scaled numerator and denominator: the same controller
    tf2 = control.tf(np.asarray(sy.Gc.num[0][0]) * 3.0, np.asarray(sy.Gc.den[0][0]) * 3.0, 0.001)
    np.testing.assert_allclose(lin.controller_from_tf(tf2, 0.001).num, c.num, rtol=1e-12)
    with pytest.raises(ValueError, match="zero at z = 1"):
        lin.controller_from_tf(control.tf([1.0, 0.5], [1.0, -0.5, 0.0, 0.0], 0.001), 0.001)
    with pytest.raises(ValueError, match="dt = 0.001"):
        lin.controller_from_tf(control.tf([1.0, -1.0], [1.0, -0.5], 0.002), 0.001)
    with pytest.raises(ValueError, match="degree 3 at most"):
        lin.controller_from_tf(control.tf([1.0, -1.0], [1.0, 0.1, 0.1, 0.1, 0.1], 0.001), 0.001)
    with pytest.raises(ValueError, match="TransferFunction"):
        lin.controller_from_tf(sy.H, 0.001)


@pytest.mark.parametrize("num, den", [([1.0, -1.0], [1.0, -0.5]),  # (z - 1)/(z - 0.5)
                                      ([2.0, -1.8, -0.2], [1.0, -0.5, 0.1]),  # degree 2
                                      ([-4.0, 4.0], [1.0, -1.2, 0.4]),  # a numerator of lower degree: a tick of delay
                                      ([0.5, 0.0, -0.5], [2.0, -0.2, 0.0, 0.0])])  # fmt: skip
def test_a_lower_order_transfer_function_keeps_its_frequency_response(num, den):
    """G_c of degree 1 or 2 (or with zeros at z = 0 given): the set's third-order G_c in q = 1/z
    has G_c's frequency response (before, a denominator of degree d < 3 was padded in z^-1 and
    the numerator in z, which delayed G_c by 3 - d ticks)."""
    tf = control.tf(num, den, 0.001)
    c = lin.controller_from_tf(tf, 0.001)
    z = np.exp(1j * lin.margin_grid(0.001, 200) * 0.001)
    np.testing.assert_allclose(lin.gc_at(c, 1.0 / z), tf(z), rtol=1e-12, atol=1e-14)


def test_a_framed_set_gives_its_loop_over_a_frame_period_with_the_gates_poles():
    """Frames every 10 ticks: the LTI systems are the loop averaged over a period, and
    ``period`` (dt = 10 ts) is the loop over one period exactly: its poles are the 10th powers
    of the per-tick poles lifted_poles gives (the gate's and the dead-zone check's), which the
    averaged loop's are not."""
    p = ds.NominalPlant.from_plant(paper_setup()[0])
    ts, N, P = 0.001, 10, 10
    L, _ = ds.kalman_observer_gains(p, ts, N, torque_noise_Nm=3.0, frame_period_samples=P)
    ps = ds.with_parts(ds.template_set(p, ts, N, L=L, frames=P), controller=ds.controller_from_vector([-20.0, 1.3, -0.65, 0.2, -0.25, 0.2]))
    sy = lin.control_systems(ps, p.linear(ts), gear_torque_row(p))
    assert sy.frames == P and sy.period.dt == pytest.approx(P * ts)
    assert lin.control_systems(ds.with_parts(ps, L=ds.kalman_observer_gains(p, ts, N)[0]).model_copy(
        update={"observer": ps.observer.model_copy(update={"w2_frame_period_samples": 1})}), p.linear(ts), gear_torque_row(p)).period is None  # fmt: skip
    lm = lin.loop_model(p.linear(ts), ps)
    lifted = lin.lifted_poles(*lm.A_frames, P) ** P

    def main(z):  # without the delay lines' poles at 0 (defective blocks: their eigenvalues scatter)
        return np.sort_complex(z[np.abs(z) > 1e-3])

    got = main(control.poles(sy.period))
    np.testing.assert_allclose(got, main(lifted), atol=1e-9)
    # the slowest decaying mode after the free-rolling pole at z = 1: the averaged loop's is near
    # the exact one (what the design shapes is what runs) but not it (0.95305 against 0.95299)
    exact = np.sort(np.abs(got))[-2]
    averaged = np.sort(np.abs(control.poles(sy.closed)))[-2] ** P
    assert 1e-6 < abs(averaged - exact) < 1e-3
    # the period's response to a held T_driver is the tick-by-tick loop's, sampled at the arrivals
    x, ys = np.zeros(lm.A.shape[0]), []
    for k in range(5 * P):
        x = (lm.A_frames[0] if k % P == P - 1 else lm.A_frames[1]) @ x + lm.B
        if k % P == P - 1:
            ys.append(sy.period.C @ x)
    resp = control.forced_response(sy.period, U=np.ones(6)).outputs[:, 1:]
    np.testing.assert_allclose(resp.T, np.array(ys), rtol=1e-9, atol=1e-12)
