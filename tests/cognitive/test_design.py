"""Design helpers: observer gains for the structure actually run, G_c with its zero at z = 1."""

import math

import numpy as np
import pytest

from cognitive import design as ds
from cognitive import linear as lin


def plant(f0, J1=0.1, J2=0.35):
    C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
    return ds.NominalPlant(J1, J2, C, 0.05, 0.02, 40.0, 0.7, 0.5)


def test_kalman_gains_with_delay_and_the_check_of_the_gains_used():
    L, rho = ds.kalman_observer_gains(plant(7.0), 0.001, 10)
    assert L.shape == (3, 2) and np.all(np.isfinite(L))
    # the check is of the gains actually used (delay-line rows dropped): recomputed independently
    ps = ds._with(ds._dummy_set(plant(7.0), 0.001, 10), L=L)
    assert rho == pytest.approx(lin.observer_spectral_radius(ps))
    # and dropping those rows can indeed destabilise a Kalman design (larger process noise)
    _, rho_big = ds.kalman_observer_gains(plant(7.0), 0.001, 10, torque_noise_Nm=50.0)
    assert rho_big > 1.0


@pytest.mark.parametrize("f0, N", [(2.0, 10), (7.0, 10), (20.0, 5)])
def test_designed_observer_is_stable_and_beats_kalman(f0, N):
    L, rho = ds.design_observer_gains(plant(f0), 0.001, N)
    _, rho_k = ds.kalman_observer_gains(plant(f0), 0.001, N)
    assert rho < 0.95 and rho <= rho_k + 1e-9


def test_designed_controller_is_stable_keeps_the_zero_and_the_margin():
    p = plant(7.0)
    L, _ = ds.design_observer_gains(p, 0.001, 10)
    c, _ = ds.design_controller(p, 0.001, L, 10, maxiter=15, seed=1)
    b = np.convolve([1.0, -1.0], c.num)
    assert abs(np.sum(b)) < 1e-9  # G_c(1) = 0
    ps = ds._with(ds._dummy_set(p, 0.001, 10, L=L), controller=c)
    rep = ds.design_report(ps, {"nominal": p})
    assert rep.max_abs_pole[0] < 1.0
    assert rep.modulus_margin[0] >= 0.45
    open_zeta = lin.damping_ratio(lin.drive_train_mode(p.linear(0.001), ds._dummy_set(p, 0.001, 10, L=L)), 0.001)
    assert rep.drive_train_damping[0] > 10 * open_zeta  # the mode is damped


def test_literal_root_locus_structure_and_its_tradeoff():
    p = plant(7.0)
    L, _ = ds.design_observer_gains(p, 0.001, 10)
    c, scan = ds.design_root_locus(p, 0.001, L, 10)
    b = np.convolve([1.0, -1.0], c.num)
    assert abs(np.sum(b)) < 1e-9
    ps = ds._with(ds._dummy_set(p, 0.001, 10, L=L), controller=c)
    model = lin.loop_model(p.linear(0.001), ps)
    assert np.max(np.abs(lin.closed_loop_poles(model))) < 1.0
    assert lin.modulus_margin(model) >= 0.5
    # along the locus, more gain of either sign costs margin: the seed's trade-off
    pos = sorted((g, m) for g, z, m in scan if g > 0)
    assert pos[0][1] > pos[-1][1]
    # the reshaped fixed-order design damps far better at the same margin
    c2, _ = ds.design_controller(p, 0.001, L, 10, maxiter=15, seed=1)
    rep_lit = ds.design_report(ps, {"n": p})
    rep_new = ds.design_report(ds._with(ps, controller=c2), {"n": p})
    assert rep_new.drive_train_damping[0] > 3 * rep_lit.drive_train_damping[0]
    assert rep_new.modulus_margin[0] >= 0.45


def test_noise_weight_gives_less_noise_and_the_lyapunov_figure_is_right():
    p = plant(7.0)
    L0, rho0 = ds.design_observer_gains(p, 0.001, 10)
    L1, rho1 = ds.design_observer_gains(p, 0.001, 10, noise_weight_per_Nm=0.05)
    n0 = ds.observer_noise_Nm(ds._with(ds._dummy_set(p, 0.001, 10), L=L0), 0.5 / math.sqrt(12))
    n1 = ds.observer_noise_Nm(ds._with(ds._dummy_set(p, 0.001, 10), L=L1), 0.5 / math.sqrt(12))
    assert n1 < 0.75 * n0 and rho1 < 1.0  # (the radius need not get worse: the search is global)
    # the Lyapunov noise figure agrees with a simulation of the error dynamics driven by noise
    ps = ds._with(ds._dummy_set(p, 0.001, 10), L=L0)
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
