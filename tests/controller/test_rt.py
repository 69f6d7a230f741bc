"""The real-time layer: structure (G_c(1) = 0), envelope, non-finite safety, swaps, per-tick API."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from numba import njit

from controller import rt


@njit
def _gc(n0, n1, n2, a1, a2, a3, prev, z1, z2, z3, u):
    return rt.gc_step(n0, n1, n2, a1, a2, a3, prev, z1, z2, z3, u)
from controller.params import DampingController, Envelope, ObserverParams, ParameterSet, controller_from_zpk, controller_tf

L_SPEC = ((0.32, -0.03), (0.013, 0.016), (-0.036, 0.01))


def pset(id="a", L=L_SPEC, num=(-8.0, 11.2, -3.6), den=(1.0, -2.3, 1.74, -0.432), N=10, **env):
    return ParameterSet(
        id=id,
        sample_time_s=0.001,
        observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=150.0, backlash_half_width_rad=0.02,
                                delay_samples=N, L=L),
        controller=DampingController(num=num, den=den),
        envelope=Envelope(**env),
    )


OPEN = dict(T_ctrl_max_Nm=1e4, rate_limit_Nm_per_s=1e9, fade_time_s=0.0, require_w2_valid=False)


def run(r, s, U):
    return np.array([rt.step(r, s, u).copy() for u in U])


def test_zero_at_one_by_structure_constant_input_gives_exactly_zero():
    ps = pset()
    b, a = controller_tf(ps.controller)
    assert abs(np.sum(b)) < 1e-12  # G_c(1) = 0
    rng = np.random.default_rng(3)
    u = np.r_[rng.normal(0, 50, 200), np.full(12000, 37.5)]
    y = np.empty_like(u)
    z = (0.0, 0.0, 0.0)
    prev = 0.0
    for k, uk in enumerate(u):
        y[k], *z = _gc(*ps.controller.num, *ps.controller.den[1:], prev, *z, uk)
        prev = uk
    np.testing.assert_allclose(y, lfilter(b, a, u), rtol=1e-9, atol=1e-9)  # DF2T of (1 - z^-1) num / den
    # stationary response zero: the differenced input is exactly 0, and the states decay
    # (slowest pole 0.9) down to the underflow range
    assert np.max(np.abs(y[-100:])) < 1e-300
    # the multiplied-out coefficients in one DF2T leave a rounding residue that does not decay
    res = lfilter(b, a, np.full(12000, 37.5))
    assert np.min(np.abs(res[-2000:])) > 1e-15


def test_controller_from_zpk_keeps_the_zero_at_one():
    c = controller_from_zpk([0.5, 0.2], [0.6, 0.7 + 0.1j, 0.7 - 0.1j], -3.0)
    b, a = controller_tf(c)
    z = np.roots(b)
    assert np.min(np.abs(z - 1.0)) < 1e-12
    assert np.allclose(sorted(np.abs(np.roots(a))), sorted(np.abs([0.6, 0.7 + 0.1j, 0.7 - 0.1j])))
    with pytest.raises(ValueError, match="inside the unit circle"):
        controller_from_zpk([0.5, 0.2], [1.1, 0.5, 0.4], 1.0)


def drive_inputs(n, seed=0, nan_every=0):
    rng = np.random.default_rng(seed)
    w1 = 50 + np.cumsum(rng.normal(0, 0.3, n))
    U = np.column_stack([w1, w1 + rng.normal(0, 0.5, n), np.ones(n), np.ones(n), 40 * np.sin(np.arange(n) * 0.05),
                         np.full(n, 30.0), np.full(n, np.nan)])  # fmt: skip  (the frames' age not known)
    if nan_every:
        U[::nan_every, 0] = np.nan
        U[3::nan_every, 4] = np.inf
    return U


def test_envelope_saturation_and_rate_limit():
    env = dict(T_ctrl_max_Nm=2.0, rate_limit_Nm_per_s=500.0, fade_time_s=0.0, require_w2_valid=False)
    r = rt.make_realtime(pset(**env))
    s = rt.initial_rt_state(r)
    Y = run(r, s, drive_inputs(3000))
    assert np.max(np.abs(Y[:, 1])) <= 2.0
    assert np.max(np.abs(np.diff(np.r_[0.0, Y[:, 1]]))) <= 500.0 * 0.001 + 1e-12
    c = rt.counters(s)
    assert c["n_saturated"] > 0 and c["n_rate_limited"] > 0
    np.testing.assert_allclose(Y[:, 0], 30.0 + Y[:, 1])  # T_ref = T_driver + T_ctrl


def test_fade_out_when_w2_invalid_and_with_speed():
    r = rt.make_realtime(pset(T_ctrl_max_Nm=1e3, rate_limit_Nm_per_s=1e9, fade_time_s=0.02, require_w2_valid=True))
    s = rt.initial_rt_state(r)
    U = drive_inputs(2000)
    U[1000:, 2] = 0.0  # w2 lost
    Y = run(r, s, U)
    assert np.all(Y[1020:, 1] == 0.0)  # faded out within fade_time
    assert np.any(Y[900:1000, 1] != 0.0)
    r2 = rt.make_realtime(pset(speed_fade_rad_s=(60.0, 80.0), fade_time_s=0.0, require_w2_valid=False,
                               T_ctrl_max_Nm=1e3, rate_limit_Nm_per_s=1e9))
    s2 = rt.initial_rt_state(r2)
    U2 = drive_inputs(1000)
    U2[:, 0] = 40.0  # below the band: no damping at all
    assert np.all(run(r2, s2, U2)[:, 1] == 0.0)
    assert rt.counters(s2)["n_faded"] == 1000


def test_non_finite_inputs_never_reach_the_output_or_the_state():
    r = rt.make_realtime(pset(T_ctrl_max_Nm=5.0, fade_time_s=0.01))
    s = rt.initial_rt_state(r)
    U = drive_inputs(3000, nan_every=7)
    U[100, 1] = np.nan
    U[200:210, :] = np.nan
    Y = run(r, s, U)
    assert np.all(np.isfinite(Y[:, 1])) and np.all(np.abs(Y[:, 1]) <= 5.0)
    assert np.all(np.isfinite(s.S)) and np.all(np.isfinite(s.R))
    assert rt.counters(s)["n_bad_input"] > 0


def test_same_inputs_same_bits_and_inputs_not_mutated():
    r = rt.make_realtime(pset())
    U = drive_inputs(500)
    U0 = U.copy()
    P0 = r.P.copy()
    a = run(r, rt.initial_rt_state(r), U)
    b = run(r, rt.initial_rt_state(r), U)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(U, U0)
    np.testing.assert_array_equal(r.P, P0)
    assert not r.P.flags.writeable
    with pytest.raises(Exception):
        r.n_delay = 3  # frozen


def test_crossfade_is_bumpless_and_switches_the_active_set():
    a = pset("a", T_ctrl_max_Nm=20.0, rate_limit_Nm_per_s=2e4, fade_time_s=0.0)
    b = pset("b", num=(-4.0, 5.6, -1.8), T_ctrl_max_Nm=20.0, rate_limit_Nm_per_s=2e4, fade_time_s=0.0)
    r = rt.make_realtime(a)
    s = rt.initial_rt_state(r)
    U = drive_inputs(3000)
    Y1 = run(r, s, U[:1000])
    r2, s2 = rt.swap(r, s, b, crossfade_s=0.2)
    assert rt.active_id(r2, s2) == "a"
    Y2 = run(r2, s2, U[1000:])
    assert rt.active_id(r2, s2) == "b" and rt.counters(s2)["n_swaps"] == 1
    T = np.r_[Y1[:, 1], Y2[:, 1]]
    assert np.max(np.abs(np.diff(T))) <= 2e4 * 0.001 + 1e-9
    # an atomic swap keeps the observer state: the estimate does not jump
    r3, s3 = rt.swap(r2, s2, a)
    y_before = run(r2, s2.copy(), U[:1])[0, 2]
    y_after = run(r3, s3, U[:1])[0, 2]
    assert y_before == y_after  # T_gear_hat is the observer's, the same in both sets
    with pytest.raises(ValueError, match="delay"):
        rt.swap(r, s, pset(N=3))


finite = st.floats(-1e3, 1e3, allow_nan=False)
anyf = st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.floats(-1e9, 1e9))
inputs = st.tuples(anyf, anyf, st.sampled_from([0.0, 1.0]), st.sampled_from([0.0, 1.0]), anyf, finite,
                   st.one_of(anyf, st.integers(-3, 30).map(float)))  # (any frame age, in and beyond the ring)
gains = st.tuples(*[st.tuples(st.floats(-2, 2), st.floats(-2, 2))] * 3)
sets = st.builds(
    lambda i, L, k, tmax, rate, fade: pset(
        f"s{i}", L=L, num=(k, -0.8 * k, 0.1 * k), T_ctrl_max_Nm=tmax, rate_limit_Nm_per_s=rate, fade_time_s=fade
    ),
    st.integers(0, 99), gains, st.floats(-50, 50), st.floats(0.1, 100), st.floats(1.0, 1e6), st.floats(0.0, 0.1),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(first=sets, ops=st.lists(st.one_of(st.tuples(st.just("tick"), inputs),
                                          st.tuples(st.just("swap"), sets, st.floats(0.0, 0.05))), max_size=120))
def test_property_output_finite_inside_envelope_state_finite(first, ops):
    r = rt.make_realtime(first, w2_jitter_samples=4)
    s = rt.initial_rt_state(r)
    tmax = first.envelope.T_ctrl_max_Nm
    for op in ops:
        if op[0] == "swap":
            if s.S[2 * rt.NRS + 2] > 0.0:  # a cross-fade is running: a new one must be refused
                with pytest.raises(ValueError):
                    rt.swap(r, s, op[1], crossfade_s=max(op[2], 0.002))
                continue
            r, s = rt.swap(r, s, op[1], crossfade_s=op[2])
            tmax = max(tmax, op[1].envelope.T_ctrl_max_Nm)
            continue
        y = rt.step(r, s, np.array(op[1], dtype=float))
        assert np.isfinite(y[1]) and abs(y[1]) <= tmax + 1e-9
        assert np.isfinite(y[2])
        assert np.all(np.isfinite(s.S)) and np.all(np.isfinite(s.R))


def test_load_estimate_removes_the_bias_and_zero_gains_are_the_seeds_observer():
    """A drive train at constant speed under a constant load: the seed's observer (no load in its
    model) carries a T_gear_hat bias of observer_load_bias per Nm; with a load estimate the bias
    goes to zero. Zero load gains give the seed's observer bit for bit."""
    from cognitive import design as ds
    from cognitive import linear as lin

    p = ds.NominalPlant(0.1, 0.35, 150.0, 0.0, 0.0)
    L3, _ = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0)
    L4, rho4 = ds.kalman_observer_gains(p, 0.001, 10, torque_noise_Nm=3.0, load_walk_Nm=0.05)
    assert L4.shape == (4, 2) and rho4 < 1.0
    T = 40.0  # motor torque = load = gear torque, constant speed
    w = 100.0
    U = np.tile([w, w, 1.0, 1.0, T, 0.0, np.nan], (6000, 1))
    out = {}
    for name, L in (("seed", L3), ("load", L4)):
        ps = ds.with_parts(ds.template_set(p, 0.001, 10), L=L).model_copy(update={"envelope": Envelope(**OPEN)})
        r = rt.make_realtime(ps)
        s = rt.initial_rt_state(r)
        out[name] = run(r, s, U)[:, 2]
        if name == "seed":
            bias = lin.observer_load_bias(ps)
            assert bias > 0.05
            assert abs(out[name][-1] - T) == pytest.approx(bias * T, rel=1e-3)
    assert abs(out["load"][-1] - T) < 1e-3 * T
    # zero load gains: exactly the observer without a load estimate
    ps0 = ds.with_parts(ds.template_set(p, 0.001, 10), L=np.vstack([L3, [0.0, 0.0]]))
    r0, r3 = rt.make_realtime(ps0), rt.make_realtime(ds.with_parts(ds.template_set(p, 0.001, 10), L=L3))
    np.testing.assert_array_equal(run(r0, rt.initial_rt_state(r0), U[:500]), run(r3, rt.initial_rt_state(r3), U[:500]))


def test_a_crossfade_does_not_count_the_active_slots_interventions_twice():
    a = pset("a", T_ctrl_max_Nm=0.5)  # saturates on every tick of a transient
    r = rt.make_realtime(a)
    s = rt.initial_rt_state(r)
    U = np.tile([50.0, 50.0, 1.0, 1.0, 20.0, 30.0, np.nan], (200, 1))
    U[:, 4] += 40.0 * np.sin(np.arange(200) * 0.3)
    run(r, s, U)
    before = rt.counters(s)
    assert before["n_saturated"] > 10
    r2, s2 = rt.swap(r, s, pset("b", T_ctrl_max_Nm=0.5), crossfade_s=0.05)
    assert rt.counters(s2) == before  # placing the new set changes no count


def test_a_set_for_frames_corrects_only_at_arrivals_a_set_for_every_tick_ignores_the_flag():
    """Observer ``w2_frame_period_samples > 1``: the w2 value between arrivals (``w2_new = 0``)
    changes nothing; at arrivals it does. A set for frames every tick corrects on every tick,
    whatever ``w2_new`` says (the seed's observer, bit for bit)."""
    U = drive_inputs(1500)
    arrivals = np.arange(1500) % 10 == 3
    U[:, 3] = arrivals
    other = U.copy()
    other[~arrivals, 1] += np.random.default_rng(5).normal(0.0, 3.0, (~arrivals).sum())  # held values: no news
    framed = pset(**OPEN).model_copy(update={"observer": pset().observer.model_copy(update={"w2_frame_period_samples": 10})})
    r = rt.make_realtime(framed)
    a, b = run(r, rt.initial_rt_state(r), U), run(r, rt.initial_rt_state(r), other)
    np.testing.assert_array_equal(a, b)
    news = U.copy()
    news[arrivals, 1] += 3.0
    assert np.max(np.abs(run(r, rt.initial_rt_state(r), news)[:, 2] - a[:, 2])) > 1e-3
    every = rt.make_realtime(pset(**OPEN))
    flagless = U.copy()
    flagless[:, 3] = 1.0
    np.testing.assert_array_equal(run(every, rt.initial_rt_state(every), U), run(every, rt.initial_rt_state(every), flagless))
    assert np.max(np.abs(run(every, rt.initial_rt_state(every), other)[:, 2] - run(every, rt.initial_rt_state(every), U)[:, 2])) > 1e-3
    with pytest.raises(ValueError, match="7 inputs"):
        rt.step(every, rt.initial_rt_state(every), U[0, :6])


def test_the_w2_deadband_takes_a_quantum_error_at_its_depth_and_is_off_at_zero():
    """Observer ``w2_deadband_rad_s`` b and ``w2_deadband_depth`` beta: ``e2 -= beta clip(e2,
    -b, b)``. Depth 0 or b = 0: the linear observer bit for bit (a set without them keeps the id
    it had before they existed: benchmarks/design_ids.py --check);
    depth 1 with a deadband wider than every error: no w2 correction at all, bit for bit the
    set whose w2 gains are 0; an offset of w2 within the deadband moves the estimate by
    (1 - beta) of what it moves the linear observer, its effect being linear in e2."""
    from cognitive.design.records import parameter_set_id

    U = drive_inputs(1500)
    base = pset(**OPEN)

    def with_obs(**upd):
        return base.model_copy(update={"observer": base.observer.model_copy(update=upd)})

    def out(ps, inputs=U):
        r = rt.make_realtime(ps)
        return run(r, rt.initial_rt_state(r), inputs)

    lin = out(base)
    for upd in ({"w2_deadband_rad_s": 0.25}, {"w2_deadband_depth": 1.0}):
        np.testing.assert_array_equal(out(with_obs(**upd)), lin)
    assert parameter_set_id(with_obs(w2_deadband_rad_s=0.25, w2_deadband_depth=0.5)) != parameter_set_id(base)
    deaf = with_obs(w2_deadband_rad_s=1.0e3, w2_deadband_depth=1.0)
    no_w2 = with_obs(L=tuple((a, 0.0) for a, _ in base.observer.L), L_load=(base.observer.L_load[0], 0.0))
    np.testing.assert_array_equal(out(deaf), out(no_w2))
    assert np.max(np.abs(out(deaf)[:, 2] - lin[:, 2])) > 1e-3  # and w2 does matter to the linear one
    # a step of w2 inside a wide deadband: the estimate's response scales with (1 - beta)
    nudged = U.copy()
    nudged[700:, 1] += 0.01
    for beta in (0.5, 0.75):
        wide = with_obs(w2_deadband_rad_s=1.0e3, w2_deadband_depth=beta)
        d_lin = out(base, nudged)[:, 2] - lin[:, 2]
        d_db = out(wide, nudged)[:, 2] - out(wide)[:, 2]
        k = slice(700, 712)  # until the estimate's own change comes back through the CAN delay (10 ticks)
        np.testing.assert_allclose(d_db[k], (1.0 - beta) * d_lin[k], rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("frames", [1, 10])
def test_a_late_frame_is_compared_with_the_estimate_of_the_tick_it_was_sampled_at(frames):
    """Exact delays under CAN latency jitter. A first run without w2 (w2_valid 0: no w2
    correction) gives the estimates w2_hat(k); a second run gets at each arrival (every
    ``frames`` ticks, 0 - 4 ticks late) the first run's estimate of the frame's sampling tick
    as its wheel speed, and its age: every w2 error is then exactly 0, and the observer's
    estimates are the first run's bit for bit. Told no age, the layer compares the late frames
    with the estimates N ticks back and drifts off (the timing the age corrects)."""
    n, N, J = 1200, 10, 4
    obs = pset().observer.model_copy(update={"w2_frame_period_samples": frames, "w2_deadband_rad_s": 0.25,
                                             "w2_deadband_depth": 0.5})  # fmt: skip
    ps = pset(**OPEN).model_copy(update={"observer": obs})
    layer = rt.make_realtime(ps, w2_jitter_samples=J)
    U = drive_inputs(n)
    U[:, 2] = 0.0
    s = rt.initial_rt_state(layer)
    w2h = np.empty(n)
    ref = np.empty((n, 3))
    for k in range(n):
        w2h[k] = s.S[rt.RT_SLOT_STATE.index("w2h")]
        ref[k] = rt.step(layer, s, U[k])
    rng = np.random.default_rng(3)
    late = U.copy()
    late[:, 2], late[:, 3], late[:, 6] = 1.0, 0.0, np.nan
    for k in range(N + J, n):
        if k % frames == 0:
            age = N + int(rng.integers(0, J + 1))
            late[k, 1], late[k, 3], late[k, 6] = w2h[k - age], 1.0, age
    late[:N + J, 2] = 0.0  # no frame before the ring is full
    got = run(layer, rt.initial_rt_state(layer), late)
    np.testing.assert_array_equal(got[:, 2], ref[:, 2])  # T_gear_hat: the same estimates
    told_nothing = late.copy()
    told_nothing[:, 6] = np.nan
    assert np.max(np.abs(run(layer, rt.initial_rt_state(layer), told_nothing)[:, 2] - ref[:, 2])) > 1e-6
    # the ring is as long as the delay and the jitter; an age beyond it is read at its end
    assert layer.n_ring == N + J and rt.initial_rt_state(layer).R.size == 2 * (N + J)
    with pytest.raises(ValueError, match="w2_jitter_samples"):
        rt.make_realtime(ps, w2_jitter_samples=-1)
