"""The linear analysis agrees with the compiled loop and with the facts the SPEC states."""

import math

import numpy as np
import pytest

from cognitive import linear as lin
from controller.params import DampingController, ObserverParams, ParameterSet
from ocm import loop as lp
from sim.config import CoefficientLoadConfig, DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig

C_SPEC = 150.45663598105114


def spec_set(num=(-8.0, 11.2, -3.6)):
    return ParameterSet(
        id="spec", sample_time_s=0.001,
        observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=C_SPEC, backlash_half_width_rad=0.0,
                                delay_samples=10, L=((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))),
        controller=DampingController(num=num, den=(1.0, -2.3, 1.74, -0.432)),
    )  # fmt: skip


def spec_plant(d=0.05, c1=0.5):
    return lin.plant_linear(0.1, 0.35, C_SPEC, d, 40.0, 0.7, c1, 0.001)


@pytest.mark.parametrize("f0", [2.0, 7.0, 25.0, 40.0])
def test_discrete_plant_has_the_in_contact_mode(f0):
    J1, J2 = 0.1, 0.35
    C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
    pl = lin.plant_linear(J1, J2, C, 0.0, 40.0, 0.7, 0.0, 0.001)
    z = np.linalg.eigvals(pl.A)
    f = lin.mode_frequency_hz(z[z.imag > 0], 0.001)
    assert np.min(np.abs(f - f0)) < 1e-9 * f0 + 1e-9
    assert pl.f0_hz == pytest.approx(f0)


def test_spec_facts_observer_radius_margin_and_27hz_mode():
    ps = spec_set()
    assert lin.observer_spectral_radius(ps) == pytest.approx(0.870, abs=0.001)  # SPEC: 0.870 in contact
    model = lin.loop_model(spec_plant(), ps)
    assert lin.modulus_margin(model) == pytest.approx(0.04, abs=0.006)  # SPEC: about 0.04
    z = lin.closed_loop_poles(model)
    z = z[z.imag > 0]
    f, zeta = lin.mode_frequency_hz(z, 0.001), lin.damping_ratio(z, 0.001)
    light = (f > 25) & (f < 29)
    assert np.any(light) and np.min(zeta[light]) < 0.05  # SPEC: a lightly damped 27 Hz loop mode
    assert np.max(np.abs(lin.closed_loop_poles(model))) < 1.0


def test_no_controller_means_margin_one_and_the_open_plant_mode():
    ps = spec_set(num=(0.0, 0.0, 0.0))
    pl = spec_plant()
    model = lin.loop_model(pl, ps)
    assert lin.modulus_margin(model) == pytest.approx(1.0)
    z = lin.drive_train_mode(pl, ps)
    assert lin.mode_frequency_hz(z, 0.001) == pytest.approx(7.0, rel=2e-3)
    assert lin.damping_ratio(z, 0.001) < 0.02


@pytest.mark.slow
@pytest.mark.parametrize("frames", [1, 10])
def test_linear_loop_equals_the_compiled_loop_in_contact(frames):
    """Backlash closed, no quantisation, no load offset: the compiled nonlinear loop is linear,
    and its T_gear_hat follows the matrices (RK4 with 8 substeps versus the exact ZOH). With the
    wheel speed in frames every 10 ticks and an observer designed for them: the tick map with
    an arrival at the frames' ticks (N, N + 10, ..), the one without in between."""
    ps = spec_set()
    ps = ps.model_copy(update={"observer": ps.observer.model_copy(update={"w2_frame_period_samples": frames})})
    plant = PlantConfig(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=C_SPEC, damping_Nms_per_rad=0.05,
                        backlash_half_width_rad=0.0, load=CoefficientLoadConfig(linear_Nms_per_rad=0.5))
    drive = DriveConfig(duration_s=1.0, driver=StepsProfile(points=[(0.0, 0.0), (0.1, 30.0), (0.5, -10.0)], ramp_s=0.02))
    sens = SensorConfig(w2_delay_samples=10, w2_quantisation_rad_s=0.0, w2_frame_period_samples=frames)
    env = ps.envelope.model_copy(update=dict(T_ctrl_max_Nm=1e4, rate_limit_Nm_per_s=1e9, fade_time_s=0.0,
                                             require_w2_valid=False))
    ps = ps.model_copy(update={"envelope": env})
    # RK4 with substeps, so that its truncation error on the 40 Hz motor loop is negligible
    loop = lp.make_closed_loop(plant, sens, TimingConfig(rk4_substeps=8), drive, ps)
    res = lp.simulate(loop, record=("T_driver_Nm", "T_gear_hat_Nm", "T_ctrl_Nm", "w1_rad_s"))
    model = lin.loop_model(spec_plant(), ps)
    xi = np.zeros(model.A.shape[0])
    tgh = []
    Td = res.signals["T_driver_Nm"][:, 0]
    for k in range(Td.size):
        # outputs of tick k are functions of the state at k (T_gear_hat = C*dphi_hat)
        tgh.append(C_SPEC * xi[5 + 10 + 2])
        if frames == 1:
            A = model.A
        else:
            A = model.A_frames[0] if k >= 10 and (k - 10) % frames == 0 else model.A_frames[1]
        xi = A @ xi + model.B * Td[k]
    tgh = np.array(tgh)
    scale = np.max(np.abs(tgh))
    assert np.max(np.abs(tgh - res.signals["T_gear_hat_Nm"][:, 0])) < 1e-5 * scale


def test_the_free_rolling_mode_is_not_counted_as_instability():
    from cognitive import linear as lin

    z = np.array([1.0 + 1e-12, 0.5 + 0.3j, 0.5 - 0.3j])
    assert lin.stability_radius(z) == pytest.approx(abs(0.5 + 0.3j))
    assert lin.stability_radius(np.array([1.001, 0.2])) == pytest.approx(1.001)


def test_lifted_poles_are_the_decay_of_the_periodic_loop():
    """For frames every P ticks the poles per tick are the P-th roots of a period's map: P = 1
    gives the tick matrix's eigenvalues; for P = 10 the state of the loop run tick by tick
    (arrival map, then P - 1 maps without) decays at the rate of the largest lifted pole, and
    loop_poles of the open loop equals closed_loop_poles of the loop model."""
    ps = spec_set()
    pl = spec_plant()
    ol = lin.open_loop(pl, ps)
    np.testing.assert_allclose(np.sort_complex(lin.loop_poles(ol, ps.controller)),
                               np.sort_complex(np.linalg.eigvals(lin.closed_loop_matrix(ol, ps.controller))))
    framed = ps.model_copy(update={"observer": ps.observer.model_copy(update={"w2_frame_period_samples": 10})})
    olf = lin.open_loop(pl, framed)
    assert olf.frames == 10 and olf.A_frames is not None
    z = lin.loop_poles(olf, framed.controller)
    # (the many poles near 0 of the delay lines are roots of rounding noise: compared above 0.5)
    big = np.sort(np.abs(z))[np.sort(np.abs(z)) > 0.5]
    other = np.sort(np.abs(lin.closed_loop_poles(lin.loop_model(pl, framed))))
    np.testing.assert_allclose(big, other[other > 0.5], rtol=1e-8)
    r = lin.stability_radius(z)
    Ma, Mb = (lin.closed_loop_matrix(olf, framed.controller, A=A) for A in olf.A_frames)
    x = np.random.default_rng(0).normal(size=Ma.shape[0])
    norms = []
    for k in range(4000):
        x = (Ma if k % 10 == 0 else Mb) @ x
        if k % 10 == 9:
            norms.append(np.linalg.norm(x))
    rate = (norms[-1] / norms[-101]) ** (1.0 / 1000.0)
    assert rate == pytest.approx(r, abs=2e-4)


def test_resolvent_keeps_results_without_sharing_them():
    """The kept resolvents: the same values as the solve itself, a copy per call (a caller that
    writes into its result changes no other's), and inputs of the same bytes but another shape
    (B as a column or a vector) or another z never mistaken for each other."""
    rng = np.random.default_rng(1)
    A = 0.5 * rng.normal(size=(6, 6)) / 6
    B = rng.normal(size=6)
    C = rng.normal(size=6)
    z = np.exp(1j * np.linspace(0.01, 3.0, 40))
    lin._RESOLVENTS.clear()
    direct = lin._resolvent(A, B, C, z)
    first = lin.resolvent(A, B, C, z)
    assert np.array_equal(first, direct)
    first[:] = 0.0
    again = lin.resolvent(A, B, C, z)
    assert np.array_equal(again, direct) and again is not first
    column = lin.resolvent(A, B[:, None], C, z)
    assert column.shape == (40, 1) and np.array_equal(column[:, 0], direct)
    other = lin.resolvent(A, B, C, z * np.exp(1e-9j))
    assert not np.array_equal(other, direct)
    # direct = C (zI - A)^-1 B at one z, by a plain solve
    k = 7
    assert direct[k] == pytest.approx(C @ np.linalg.solve(z[k] * np.eye(6) - A, B), rel=1e-12)


@pytest.mark.parametrize("load, frames", [(False, 1), (True, 1), (False, 4)])
def test_observer_error_matrix_is_the_real_time_observers_own_map(load, frames):
    """Two runs of the real-time observer (controller.rt, backlash 0 in its model: its map is
    affine in its state) on the same inputs from estimates apart by d0 stay apart by
    A^k d0 of observer_error_matrix (A0 on ticks without a frame), its ring included in A."""
    from controller import rt
    from controller.rt import DPHIH, TLH, W1H, W2H

    ps = spec_set()
    o = ps.observer.model_copy(update={"backlash_half_width_rad": 0.0, "w2_frame_period_samples": frames,
                                       "L_load": (0.02, -0.3) if load else (0.0, 0.0)})  # fmt: skip
    ps = ps.model_copy(update={"observer": o})
    A, A0 = lin.observer_error_matrix(ps), lin.observer_error_matrix(ps, 0.0)
    r = rt.make_realtime(ps)
    a, b = rt.initial_rt_state(r), rt.initial_rt_state(r)
    d0 = np.array([0.3, -0.2, 0.004] + ([5.0] if load else []))
    for j, f in enumerate((W1H, W2H, DPHIH, TLH)[: d0.size]):
        b.S[f] = d0[j]
    rng = np.random.default_rng(4)
    n = 60
    U = np.column_stack([rng.normal(100.0, 1.0, n), rng.normal(100.0, 1.0, n), np.ones(n),
                         (np.arange(n) % frames == 0).astype(float), rng.normal(50.0, 10.0, n), np.zeros(n),
                         np.full(n, np.nan)])  # fmt: skip
    d = np.r_[-d0, np.zeros(A.shape[0] - d0.size)]  # the error of b relative to a: a's estimate minus b's
    worst = 0.0
    for k in range(n):
        rt.step(r, a, U[k])
        rt.step(r, b, U[k])
        d = (A if k % frames == 0 else A0) @ d
        got = np.array([a.S[f] - b.S[f] for f in (W1H, W2H, DPHIH, TLH)[: d0.size]])
        worst = max(worst, float(np.max(np.abs(got - d[: d0.size]) / np.abs(d0))))
    assert worst < 1e-9
    assert np.max(np.abs(d[: d0.size]) / np.abs(d0)) > 1e-3  # (the runs had not yet met: the map was tested)
