"""Design helpers: observer gains for the structure actually run, G_c with its zero at z = 1."""

import math

import numpy as np
import pytest

from cognitive import design as ds
from cognitive import linear as lin
from sim.config import MotorConfig
from tests.conftest import two_mass


def plant(f0, J1=0.1, J2=0.35):
    C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
    return ds.NominalPlant(J1, J2, C, 0.05, 0.02, 40.0, 0.7, 0.5)


def test_kalman_gains_with_delay_and_the_check_of_the_gains_used():
    L, rho = ds.kalman_observer_gains(plant(7.0), 0.001, 10)
    assert L.shape == (3, 2) and np.all(np.isfinite(L))
    # the check is of the gains actually used (delay-line rows dropped): recomputed independently
    ps = ds.with_parts(ds.template_set(plant(7.0), 0.001, 10), L=L)
    assert rho == pytest.approx(lin.observer_spectral_radius(ps))
    # and dropping those rows can indeed destabilise a Kalman design (larger process noise)
    _, rho_big = ds.kalman_observer_gains(plant(7.0), 0.001, 10, torque_noise_Nm=50.0)
    assert rho_big > 1.0


def test_kalman_gains_for_frames_the_periodic_filter():
    """Frames every P ticks: the periodic recursion with P = 1 is the stationary filter (scipy's
    Riccati solution); for P = 10 the gains are stable as run (the period's error map), the w2
    gains larger than for a fresh value every tick (the estimate's uncertainty grows between
    frames), and the load bias is that of a simulation of the periodic error dynamics."""
    from scipy.linalg import solve_discrete_are

    from cognitive.design.observer import _periodic_kalman

    rng = np.random.default_rng(2)
    F = np.eye(4) + 0.01 * rng.normal(size=(4, 4))
    F[0, 0] = 0.95
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    Q, R = np.diag([1.0, 0.5, 0.2, 0.1]), np.diag([0.3, 0.7])
    Pc = solve_discrete_are(F.T, H.T, Q, R)
    K = F @ Pc @ H.T @ np.linalg.inv(H @ Pc @ H.T + R)
    np.testing.assert_allclose(_periodic_kalman(F, H, Q, R, 1), K, rtol=1e-7, atol=1e-10)
    p = plant(7.0)
    L1, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0)
    L10, rho = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0, frame_period_samples=10)
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, frames=10), L=L10)
    assert ps.observer.w2_frame_period_samples == 10 and rho == pytest.approx(lin.observer_spectral_radius(ps)) and rho < 1.0
    assert np.all(np.abs(L10[:, 1]) > np.abs(L1[:, 1]))
    A, A0 = lin.observer_error_matrix(ps), lin.observer_error_matrix(ps, 0.0)
    b = np.zeros(A.shape[0])
    b[1] = -0.001 / p.J2_kgm2
    b[2] = 0.0005 * 0.001 / p.J2_kgm2
    e, tail = np.zeros(A.shape[0]), []
    for k in range(40000):
        e = (A if k % 10 == 0 else A0) @ e + b * 10.0  # a load of 10 Nm
        if k >= 40000 - 10:
            tail.append(e[2])
    assert abs(p.stiffness_Nm_per_rad * np.mean(tail)) / 10.0 == pytest.approx(lin.observer_load_bias(ps), rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("f0, N", [(2.0, 10), (7.0, 10), (20.0, 5)])
def test_designed_observer_is_stable_and_beats_kalman(f0, N):
    L, rho = ds.design_observer_gains(plant(f0), 0.001, N)
    _, rho_k = ds.kalman_observer_gains(plant(f0), 0.001, N)
    assert rho < 0.95 and rho <= rho_k + 1e-9


@pytest.mark.slow
def test_designed_controller_is_stable_keeps_the_zero_and_the_margin():
    p = plant(7.0)
    L, _ = ds.design_observer_gains(p, 0.001, 10)
    c = ds.design_controller(p, 0.001, L, 10, maxiter=15, seed=1).controller
    b = np.convolve([1.0, -1.0], c.num)
    assert abs(np.sum(b)) < 1e-9  # G_c(1) = 0
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, L=L), controller=c)
    rep = ds.design_report(ps, {"nominal": p})
    assert rep.max_abs_pole[0] < 1.0
    assert rep.modulus_margin[0] >= 0.45
    open_zeta = lin.damping_ratio(lin.drive_train_mode(p.linear(0.001), ds.template_set(p, 0.001, 10, L=L)), 0.001)
    assert rep.drive_train_damping[0] > 10 * open_zeta  # the mode is damped


@pytest.mark.slow
def test_literal_root_locus_structure_and_its_tradeoff():
    p = plant(7.0)
    L, _ = ds.design_observer_gains(p, 0.001, 10)
    c, scan = ds.design_root_locus(p, 0.001, L, 10)
    b = np.convolve([1.0, -1.0], c.num)
    assert abs(np.sum(b)) < 1e-9
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, L=L), controller=c)
    model = lin.loop_model(p.linear(0.001), ps)
    assert np.max(np.abs(lin.closed_loop_poles(model))) < 1.0
    assert lin.modulus_margin(model) >= 0.5
    # along the locus, more gain of either sign costs margin: the seed's trade-off
    pos = sorted((g, m) for g, z, m in scan if g > 0)
    assert pos[0][1] > pos[-1][1]
    # the reshaped fixed-order design damps far better at the same margin
    c2 = ds.design_controller(p, 0.001, L, 10, maxiter=15, seed=1).controller
    rep_lit = ds.design_report(ps, {"n": p})
    rep_new = ds.design_report(ds.with_parts(ps, controller=c2), {"n": p})
    assert rep_new.drive_train_damping[0] > 3 * rep_lit.drive_train_damping[0]
    assert rep_new.modulus_margin[0] >= 0.45


@pytest.mark.slow
def test_noise_weight_gives_less_noise_and_the_lyapunov_figure_is_right():
    p = plant(7.0)
    L0, rho0 = ds.design_observer_gains(p, 0.001, 10)
    L1, rho1 = ds.design_observer_gains(p, 0.001, 10, noise_weight_per_Nm=0.05)
    n0 = ds.observer_noise_Nm(ds.with_parts(ds.template_set(p, 0.001, 10), L=L0), 0.5 / math.sqrt(12))
    n1 = ds.observer_noise_Nm(ds.with_parts(ds.template_set(p, 0.001, 10), L=L1), 0.5 / math.sqrt(12))
    assert n1 < 0.75 * n0 and rho1 < 1.0  # (the radius need not get worse: the search is global)
    # the Lyapunov noise figure agrees with a simulation of the error dynamics driven by noise
    ps = ds.with_parts(ds.template_set(p, 0.001, 10), L=L0)
    A = lin.observer_error_matrix(ps)
    B = np.zeros(A.shape[0])
    B[:3] = -np.asarray(ps.observer.L)[:, 1]
    rng = np.random.default_rng(0)
    e = np.zeros(A.shape[0])
    out = []
    for v in rng.normal(0, 0.5 / math.sqrt(12), 60000):
        e = A @ e + B * v
        out.append(e[2])
    assert np.std(out[1000:]) * ps.observer.stiffness_Nm_per_rad == pytest.approx(n0, rel=0.05)


def test_fast_closed_loop_assembly_equals_the_tick_map():
    p = plant(7.0)
    L, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0)
    c = ds.controller_from_vector([-30.0, 0.5, -0.3, 0.4, -0.6, 0.3])
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, L=L), controller=c)
    pl = p.linear(0.001)
    ol = lin.open_loop(pl, ps)
    np.testing.assert_allclose(lin.closed_loop_matrix(ol, c), lin.loop_model(pl, ps).A, atol=1e-12)
    # G_c's state space written out equals its tick map applied to unit vectors
    Ac, Bc, Cc, Dc = lin.controller_state_space(c, 0.7)
    for j in range(4):
        e = np.eye(4)[j]
        y, s = lin._gc_tick(c, 0.0, e, 0.7)
        np.testing.assert_allclose(s, Ac @ e, atol=1e-12)
        assert y == pytest.approx(Cc @ e)
    y, s = lin._gc_tick(c, 1.0, np.zeros(4), 0.7)
    np.testing.assert_allclose(s, Bc, atol=1e-12)
    assert y == pytest.approx(Dc)
    w = np.linspace(1e-3, math.pi / 0.001, 50)
    H, _ = lin.frequency_responses(ol, w)
    np.testing.assert_allclose(H, lin.open_loop_response(lin.loop_model(pl, ps, gain=0.0), w), atol=1e-10)
    # every stable second-order factor is reachable: the reflection-coefficient box is stable
    for k1 in (-0.94, 0.0, 0.94):
        for k2 in (-0.94, 0.0, 0.94):
            den = ds.controller_from_vector([1.0, 0.0, 0.0, 0.9, k1, k2]).den
            assert np.max(np.abs(np.roots(den))) < 1.0


def test_load_bias_of_the_observer_is_what_a_simulation_of_its_error_shows():
    p = plant(7.0)
    L, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0)
    ps = ds.with_parts(ds.template_set(p, 0.001, 10), L=L)
    A = lin.observer_error_matrix(ps)
    b = np.zeros(A.shape[0])
    b[1] = -0.001 / p.J2_kgm2
    b[2] = 0.0005 * 0.001 / p.J2_kgm2
    e = np.zeros(A.shape[0])
    for _ in range(20000):
        e = A @ e + b * 10.0  # a load of 10 Nm
    assert abs(p.stiffness_Nm_per_rad * e[2]) / 10.0 == pytest.approx(lin.observer_load_bias(ps), rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("f0, J1, J2, N, zeta_min", [(7.0, 0.1, 0.35, 10, 0.5), (15.0, 0.3, 0.2, 5, 0.4)])
def test_evolution_robust_design_meets_its_linear_targets(f0, J1, J2, N, zeta_min):
    """The differential-evolution design (method ``evolution``, reported beside the default):
    the real-time issue's nominal and corner targets on the paper's plant (7 Hz, a 40 Hz torque
    loop, 10 ticks of CAN delay); on a stiffer plant with another inertia ratio and delay the
    margins hold and the mode is well damped (a 15 Hz mode behind a 40 Hz torque loop cannot
    reach 0.5 at a margin of 0.5). (The default method's plants from 2 to 20 Hz are
    tests/cognitive/test_convex.py's.)"""
    p = plant(f0, J1, J2)
    found = ds.design_parameter_set(p, 0.001, N, maxiter=30)
    ps, rep = found.parameter_set, found.report
    assert rep.plants == ("nominal", "corner0", "corner1", "corner2", "corner3")
    assert abs(rep.Gc_at_1) < 1e-12 and rep.observer_spectral_radius < 1.0
    assert rep.drive_train_damping[0] >= zeta_min and rep.min_damping_1_40_hz[0] >= 0.4
    assert rep.modulus_margin[0] >= 0.5
    assert min(rep.drive_train_damping[1:]) >= zeta_min - 0.05 and min(rep.modulus_margin[1:]) >= 0.45
    # the T_ctrl noise of the w2 quantisation is held within DesignTargets.max_effort (2) units
    # of J1 w0 Q/sqrt(12) (the penalty may overshoot it by a hair)
    sigma_ref = p.J1_kgm2 * 2 * math.pi * p.f0_hz * 0.5 / math.sqrt(12.0)
    assert 0.0 < rep.T_ctrl_noise_Nm[0] <= 2.02 * sigma_ref
    # no new oscillation outside the band: |S| <= 3 dB there on the nominal plant
    pl = p.linear(0.001)
    w = 2 * math.pi * np.linspace(1.0, 40.0, 400)
    lo, hi = p.f0_hz / math.sqrt(2), p.f0_hz * math.sqrt(2)
    w = w[(w / (2 * math.pi) < lo) | (w / (2 * math.pi) > hi)]
    S = 1.0 / np.abs(1.0 - lin.loop_transfer(lin.loop_model(pl, ps), w))
    assert 20 * np.log10(S.max()) <= 3.0


def _linear_paper_loop():
    """The paper setup made linear (no backlash, no w2 quantisation), its two-mass model, and a
    fixed parameter set on it (Kalman gains, a G_c that damps, the envelope wide open):
    (plant, sensors, timing, nominal, set)."""
    from ocm.evaluate.paper import paper_setup
    from sim.plant import effective_J2

    plant, sensors, timing = paper_setup()
    plant = plant.model_copy(update={"backlash_half_width_rad": 0.0})
    sensors = sensors.model_copy(update={"w2_quantisation_rad_s": 0.0})
    p = ds.NominalPlant(plant.J1_kgm2, effective_J2(plant), plant.stiffness_Nm_per_rad, 0.05, 0.0, 40.0, 0.7)
    L, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0, load_walk_Nm=0.02)
    c = ds.controller_from_vector([-20.0, 1.3, -0.65, 0.2, -0.25, 0.2])
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, L=L), controller=c)
    return plant, sensors, timing, p, ps.model_copy(update={"envelope": ps.envelope.model_copy(update={"T_ctrl_max_Nm": 1e4})})


@pytest.mark.slow
def test_settling_probe_equals_the_kpi_on_a_simulation_of_the_linear_loop():
    """The design's frequency-domain settling time is the KPI's on the simulated loop (no
    backlash, no quantisation: the linear case it models)."""
    from ocm.evaluate.paper import tip_in_drive, with_and_without

    plant, sensors, timing, p, ps = _linear_paper_loop()
    probe = ds.SettlingProbe(p, 0.001, 0.04)
    ol = lin.open_loop(p.linear(0.001), ps)
    H = lin.resolvent(ol.A, ol.B, ol.C, probe.z)
    G = lin.controller_response(ps, np.angle(probe.z) / 0.001)
    st = probe.settling_s(1.0 / (1.0 - G * H))
    _, _, k = with_and_without(plant, sensors, timing, tip_in_drive(), ps)
    assert 0.05 < st < 1.0
    assert st == pytest.approx(k["settling_time_s"], abs=0.003)


@pytest.mark.slow
def test_control_noise_rms_equals_the_simulated_loop_with_white_w2_noise():
    """The design's T_ctrl noise (the w2 quantisation as white noise, Parseval over the
    frequency grid) is what the compiled loop gives with white w2 noise of that std: no
    backlash, no quantisation, the envelope wide open, steady driving far above any speed
    threshold."""
    from ocm import loop as lp
    from sim.config import ConstantProfile, DriveConfig
    from sim.plant import initial_plant_state

    plant, sensors, timing, p, ps = _linear_paper_loop()
    sd = 0.5 / math.sqrt(12.0)
    sensors = sensors.model_copy(update={"w2_noise_rad_s": sd})
    predicted = ds.control_noise_rms(lin.open_loop(p.linear(0.001), ps), ps.controller, sd)
    drive = DriveConfig(duration_s=20.0, driver=ConstantProfile(torque_Nm=30.0))
    loop = lp.make_closed_loop(plant, sensors, timing, drive, ps, seed=3)
    res = lp.simulate(loop, lp.initial_state(loop, initial_plant_state(plant, 200.0)), record=("T_ctrl_Nm",))
    T = res.signals["T_ctrl_Nm"][2000:, 0]
    assert predicted > 0.05
    assert np.std(T) == pytest.approx(predicted, rel=0.03)  # 18 000 ticks: 1 % of sampling error


@pytest.mark.slow
def test_design_is_deterministic_and_its_id_names_its_content():
    """The default method twice in one process (the designer reused: a design does not depend on
    the ones before it), and the evolution method's short search (its property here is that the
    same inputs give the same set, not its quality); other processes and CPUs:
    tests/ocm/test_determinism.py."""
    p = plant(7.0)
    for design in (lambda: ds.design_convex(p, 0.001, 10),
                   lambda: ds.design_parameter_set(p, 0.001, 10, maxiter=2, robust=False)):  # fmt: skip
        found = design()
        a, ra = found.parameter_set, found.report
        ds.clear_design_memo()  # designed again, not the kept design
        found = design()
        b, rb = found.parameter_set, found.report
        assert a == b and ra == rb and a.id.startswith("ps-")
    # the id is a hash of the content: another content, another id
    other = a.model_copy(update={"envelope": a.envelope.model_copy(update={"T_ctrl_max_Nm": 12.0})})
    assert ds.parameter_set_id(other) != a.id == ds.parameter_set_id(a)


def test_shaft_noise_is_the_closed_loops_response_from_w2_noise_to_the_shaft_torque():
    """ShaftNoise (G_c Nv / (1 - G_c H) through the plant's T_ref -> T_gear) equals the closed
    loop's state-space response from the noise on the delayed w2 to T_gear, on its whole grid,
    and its peak is the report's shaft_noise."""
    from cognitive.design.frequency import DESIGN_GRID, ShaftNoise, gear_torque_row

    p = plant(7.0)
    L, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0)
    c = ds.controller_from_vector([-20.0, 1.3, -0.65, 0.2, -0.25, 0.2])
    ps = ds.with_parts(ds.template_set(p, 0.001, 10, L=L), controller=c)
    ol = lin.open_loop(p.linear(0.001), ps)
    sn = ShaftNoise(ol, p)
    M = lin.closed_loop_matrix(ol, c)
    E = np.r_[ol.E, np.zeros(M.shape[0] - ol.E.size)]
    row = np.r_[gear_torque_row(p), np.zeros(M.shape[0] - 5)]
    w = np.linspace(1e-3, math.pi / 0.001, DESIGN_GRID)
    direct = np.abs(lin.resolvent(M, E, row, np.exp(1j * w * 0.001))) / sn.unit
    via_loop = np.abs(sn.Pg * ds.noise_to_ctrl(lin.gc_at(c, sn.q), sn.H, sn.Nv)) / sn.unit
    np.testing.assert_allclose(via_loop[1:], direct[1:], rtol=1e-6)
    assert sn(c) == pytest.approx(float(via_loop.max()))
    rep = ds.design_report(ps, {"nominal": p})
    assert rep.shaft_noise[0] == pytest.approx(sn(c)) and sn(c) > 0.0


@pytest.mark.parametrize("designed", [False, True])
def test_the_sensitivity_integral_is_zero_the_band_paid_for_outside_it(designed):
    """Bode's sensitivity integral for a discrete loop: with L = G_c H strictly proper (the CAN
    and the tick delay) and no open-loop pole outside the unit circle (the plant's free-rolling
    pole sits on it), the integral of ln|S| over (0, pi) is zero for a stable closed loop: the
    band's attenuation is paid for by an amplification elsewhere of the same area. On the
    hand-made paper loop and on the default design of the paper plant (where it goes: mostly
    above 40 Hz, what the out-of-band bound over 1 - 40 Hz leaves)."""
    if designed:
        from ocm.evaluate.paper import paper_setup

        p = ds.NominalPlant.from_plant(paper_setup()[0])
        ps = ds.design_convex(p, 0.001, 10).parameter_set
    else:
        *_, p, ps = _linear_paper_loop()
    lm = lin.loop_model(p.linear(0.001), ps)
    assert max(abs(np.linalg.eigvals(lm.A))) < 1.0 and max(abs(np.linalg.eigvals(lm.Ao))) <= 1.0 + 1e-9
    n = 20000  # the midpoint rule on a smooth periodic integrand: exact to rounding long before
    theta = (np.arange(n) + 0.5) * math.pi / n
    lnS = -np.log(np.abs(1.0 - lin.loop_transfer(lm, theta / 0.001)))
    f = theta / (2 * math.pi * 0.001)
    band = (f >= p.f0_hz / math.sqrt(2)) & (f <= p.f0_hz * math.sqrt(2))
    dth = math.pi / n
    assert lnS[band].sum() * dth < -0.01  # damped: attenuated in the band
    assert abs(lnS.sum() * dth) < 1e-6 * np.abs(lnS).sum() * dth
    if designed:
        assert lnS[f > 40.0].sum() > 0.5 * -lnS[band].sum()


def test_the_default_observer_is_stable_as_run_where_the_grids_middle_is_not():
    """A heavy motor on a light wheel side (J1/J2 = 5, 30 Hz, a 100 Hz torque loop, 5 ticks of
    delay): the Kalman gains of the grid's middle are unstable once the kernel drops the delay
    line's rows (before, every design of this drive stopped with that ValueError); the default
    gains are then the nearest stable point of the grid, and the default design damps the drive.
    On the paper's plant they stay the middle's."""
    p = ds.NominalPlant.from_plant(two_mass(30.0, 0.5, 0.1, backlash_half_width_rad=0.01,
                                            motor=MotorConfig(bandwidth_hz=100.0)))  # fmt: skip
    scale = p.J1_kgm2 * 2 * math.pi * p.f0_hz * 0.05
    w2 = 0.5 / math.sqrt(12.0)
    _, rho_mid = ds.kalman_observer_gains(p, 0.001, 5, scale * math.sqrt(10.0), 0.05, w2, scale * math.sqrt(10.0))
    assert rho_mid >= 1.0
    L = ds.default_kalman_gains(p, 0.001, 5)
    assert lin.observer_spectral_radius(ds.with_parts(ds.template_set(p, 0.001, 5), L=L)) < 1.0
    found = ds.design_convex(p, 0.001, 5)
    assert found.report.dead_zone["met"] and found.report.drive_train_damping[0] >= 0.1
    paper = plant(7.0)
    tn = paper.J1_kgm2 * 2 * math.pi * paper.f0_hz * 0.05 * math.sqrt(10.0)
    assert np.array_equal(ds.default_kalman_gains(paper, 0.001, 10), ds.kalman_observer_gains(paper, 0.001, 10, tn, 0.05, w2, tn)[0])
