"""The seed's observer (eq. 2 with the errata) and DF2T controller as compiled lane kernels."""

import numpy as np
import pytest
from scipy.signal import lfilter

from numba import njit

from controller.kernels import CTRL_FIELDS, initial_controller_state, seed_record
from controller.kernels import seed_step_kernel


@njit
def seed_step(P, pb, S, sb, R, rb, W, i, oslot, n_delay, w1, w2m, w2_valid, Tmot, Tdrv):
    """The compiled kernel, called through a compiled harness (it has no Python wrapper)."""
    return seed_step_kernel(P, pb, S, sb, R, rb, W, i, oslot, n_delay, w1, w2m, w2_valid, Tmot, Tdrv)

L = np.array([[0.32, -0.03], [0.013, 0.016], [-0.036, 0.01]])
B = np.array([-8.0, 19.2, -14.8, 3.6])
A = np.array([1.0, -2.3, 1.74, -0.432])


def record(tmax=1e9, **kw):
    args = dict(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=150.0, backlash_half_width_rad=0.02, L=L, b=B, a=A,
                sample_time_s=0.001, T_ctrl_max_Nm=tmax)
    args.update(kw)
    return seed_record(**args)


def run_ticks(P, inputs, N):
    """Per-tick calls of the kernel from Python (W = 1, base 0)."""
    S = initial_controller_state()
    R = np.zeros(max(N, 1))
    out, states = [], []
    for k, (w1, w2m, valid, tm, td) in enumerate(inputs):
        out.append(seed_step(P, 0, S, 0, R, 0, 1, 0, k % max(N, 1), N, w1, w2m, valid, tm, td))
        states.append(S.copy())
    return np.array(out), np.array(states)


def reference(P, inputs, N, ts=0.001, J1=0.1, J2=0.35, C=150.0, phiB=0.02):
    """Seed eq. (2) written out directly, with ts/J2 in the w2 update (erratum)."""
    w1h = w2h = dph = 0.0
    hist = [0.0] * N
    Tgh_list, states = [], []
    for w1, w2m, valid, tm, _ in inputs:
        delayed = hist[0] if N else w2h
        e1 = w1 - w1h
        e2 = (w2m - delayed) if valid else 0.0
        if N:
            hist = hist[1:] + [w2h]
        Tgh = C * (dph - min(max(dph, -phiB), phiB))
        w1n = w1h + ts / J1 * (tm - Tgh) + L[0, 0] * e1 + L[0, 1] * e2
        w2n = w2h + ts / J2 * Tgh + L[1, 0] * e1 + L[1, 1] * e2
        dph = dph + ts / 2 * (w1n - w2n + w1h - w2h) + L[2, 0] * e1 + L[2, 1] * e2
        w1h, w2h = w1n, w2n
        Tgh_list.append(Tgh)
        states.append((w1h, w2h, dph))
    return np.array(Tgh_list), np.array(states)


@pytest.fixture
def inputs():
    rng = np.random.default_rng(1)
    n = 400
    w1 = np.cumsum(rng.normal(0, 0.5, n))
    w2 = w1 + rng.normal(0, 0.3, n)
    valid = (rng.random(n) > 0.2).astype(float)
    return np.column_stack([w1, w2, valid, rng.normal(20, 10, n), np.full(n, 50.0)])


@pytest.mark.parametrize("N", [0, 1, 10])
def test_observer_matches_seed_equations_with_errata(inputs, N):
    P = record()
    out, states = run_ticks(P, inputs, N)
    Tgh_ref, st_ref = reference(P, inputs, N)
    np.testing.assert_allclose(out[:, 2], Tgh_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(states[:, :3], st_ref, rtol=1e-12, atol=1e-12)


def test_controller_is_df2t_of_b_a_and_saturates(inputs):
    P = record()
    out, _ = run_ticks(P, inputs, 10)
    u = out[:, 2]
    np.testing.assert_allclose(out[:, 1], lfilter(B, A, u), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out[:, 0], inputs[:, 4] + out[:, 1])  # T_ref = T_driver + T_ctrl
    sat, _ = run_ticks(record(tmax=5.0), inputs, 10)
    assert np.max(np.abs(sat[:, 1])) <= 5.0
    # the filter runs on the unsaturated output: its states are the same as without the limit
    np.testing.assert_allclose(sat[:, 2], u)


def test_invalid_w2_switches_the_w2_correction_off(inputs):
    P = record()
    x = inputs.copy()
    x[:, 2] = 0.0
    x2 = x.copy()
    x2[:, 1] += 1000.0  # w2 garbage while invalid changes nothing
    a, sa = run_ticks(P, x, 10)
    b, sb = run_ticks(P, x2, 10)
    np.testing.assert_array_equal(sa, sb)


def test_record_validation():
    with pytest.raises(ValueError, match="shape"):
        record(L=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        record(b=[np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="J1_kgm2"):
        record(J1_kgm2=-1.0)
    r = record(b=2 * B, a=2 * A)  # normalised by a[0]
    np.testing.assert_allclose(r[CTRL_FIELDS.index("b0") : CTRL_FIELDS.index("b3") + 1], B)
    assert not r.flags.writeable
