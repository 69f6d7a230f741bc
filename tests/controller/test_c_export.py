"""The exported C module against the Python real-time layer, back to back: the same recorded
input sequences (a drive with backlash crossings, w2 loss, non-finite inputs, low speed, tight
envelopes, atomic and bumpless parameter swaps, no CAN delay, a state blow-up) through both.

Double: outputs equal within 1e-12 relative (in fact bit for bit) and the intervention
counters equal at every tick. Float: the outputs within the bounds stated in FLOAT_BOUND_NM.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import export_c as ex
from controller import rt
from controller.params import RT_FIELDS, DampingController, Envelope, ObserverParams, ParameterSet, rt_record

#: float build: |output_float - output_double| on every tick of every scenario, per output
#: (T_ref, T_ctrl, T_gear_hat). Measured on these scenarios: at most 1.3e-3 Nm on T_ctrl
#: (1.1e-2 Nm where the speed fade scales it) and 8.5e-4 Nm on T_gear_hat: float's 6e-8 relative
#: rounding of speeds near 100 rad/s, amplified by G_c's high-frequency gain. The bounds leave a
#: margin of about 5; they scale with that gain and with the speeds. (The blow-up scenario is left
#: out: float overflows, and so restarts, at other ticks than double, by design.)
FLOAT_BOUND_NM = (0.05, 0.05, 0.005)

L3 = ((0.36, 0.0022), (0.011, 0.0109), (-0.00085, -0.00045))
L_LOAD = (-0.22, -0.118)


def pset(id="a", N=10, L=L3, L_load=L_LOAD, phiB=0.0, num=(-30.0, -20.0, 22.0), den=(1.0, -0.5, 0.3, 0.05), w2_frames=1,
         deadband=(0.0, 0.0), **env):
    return ParameterSet(
        id=id, sample_time_s=0.001,
        observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=1.767, stiffness_Nm_per_rad=183.0, backlash_half_width_rad=phiB,
                                delay_samples=N, L=L, L_load=L_load, w2_frame_period_samples=w2_frames,
                                w2_deadband_rad_s=deadband[0], w2_deadband_depth=deadband[1]),
        controller=DampingController(num=num, den=den),
        envelope=Envelope(**({"T_ctrl_max_Nm": 100.0} | env)),
    )  # fmt: skip


class CLayer:
    """The exported module through ctypes."""

    def __init__(self, lib_path, real: str):
        self.lib = ctypes.CDLL(str(lib_path))
        self.ct = ctypes.c_double if real == "double" else ctypes.c_float
        lib = self.lib
        lib.ocm_rt_sizeof.restype = ctypes.c_uint32
        lib.ocm_rt_swap.restype = ctypes.c_int
        lib.ocm_rt_swap.argtypes = [ctypes.c_void_p, ctypes.c_void_p, self.ct]
        self.buf = (ctypes.c_double * (lib.ocm_rt_sizeof() // 8 + 1))()
        self.u = (self.ct * len(rt.RT_INPUTS))()
        self.y = (self.ct * 3)()
        self.c = (ctypes.c_uint32 * 6)()

    def params(self, ps: ParameterSet):
        p = (ctypes.c_double * len(RT_FIELDS))()
        rec = (ctypes.c_double * len(RT_FIELDS))(*rt_record(ps))
        self.lib.ocm_rt_params_load(p, rec)
        return p

    def init(self, ps):
        self._keep = self.params(ps)
        self.lib.ocm_rt_init(self.buf, self._keep)

    def swap(self, ps, crossfade_s):
        return self.lib.ocm_rt_swap(self.buf, self.params(ps), crossfade_s)

    def step(self, u):
        for j in range(len(rt.RT_INPUTS)):
            self.u[j] = u[j]
        self.lib.ocm_rt_step(self.buf, self.u, self.y)
        self.lib.ocm_rt_counters(self.buf, self.c)
        return list(self.y), list(self.c)


def run_python(first, U, events, jitter=0):
    r = rt.make_realtime(first, w2_jitter_samples=jitter)
    s = rt.initial_rt_state(r)
    Y, C, rejected = np.empty((len(U), 3)), np.empty((len(U), 6)), []
    for k, u in enumerate(U):
        for ps, cf in events.get(k, ()):
            try:
                r, s = rt.swap(r, s, ps, cf)
            except ValueError:
                rejected.append(k)
        Y[k] = rt.step(r, s, u)
        c = rt.counters(s)
        C[k] = [c[n] for n in rt.COUNTERS] + [c["n_swaps"]]
    return Y, C, rejected


def run_c(layer, first, U, events):
    layer.init(first)
    Y, C, rejected = np.empty((len(U), 3)), np.empty((len(U), 6)), []
    for k, u in enumerate(U):
        for ps, cf in events.get(k, ()):
            if layer.swap(ps, cf) != 0:
                rejected.append(k)
        Y[k], C[k] = layer.step(u)
    return Y, C, rejected


# --- recorded input sequences ----------------------------------------------------------------


RECORDED = ("w1_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_Nm", "T_driver_Nm", "w2_age_samples")


def drive_record(n=6000, frame=1, jitter=0):
    """w1, w2_meas, w2_valid, w2_new, T_mot, T_driver, the CAN value's age recorded from the
    paper scenario without control (uneven tip-ins through zero: backlash crossings; CAN delay
    and quantisation), the wheel speed in frames every ``frame`` ticks, up to ``jitter`` late."""
    from ocm import loop as lp
    from ocm.evaluate.paper import paper_drive, paper_setup

    plant, sensors, timing = paper_setup()
    sensors = sensors.model_copy(update={"w2_frame_period_samples": frame, "w2_jitter_samples": jitter})
    d = paper_drive(duration_s=n / 1000.0 + 0.001)
    res = lp.simulate(lp.make_closed_loop(plant, sensors, timing, d, None, observer_delay_samples=10), record=RECORDED)
    sig = res.signals
    return np.column_stack([sig[k][:n, 0] for k in RECORDED])


@pytest.fixture(scope="module")
def record():
    return drive_record()


def scenarios(rec):
    rng = np.random.default_rng(7)
    n = len(rec)
    out = {}
    out["drive"] = (pset(), rec, {})
    out["observer_backlash"] = (pset(L_load=(0.0, 0.0), phiB=0.02), rec, {})
    lost = rec.copy()
    for a in (800, 2500, 4100):
        lost[a : a + 300, 2] = 0.0  # w2 invalid (below minimum speed, timeout)
    lost[rng.random(n) < 0.05, 2] = 0.0  # frames lost
    out["w2_loss"] = (pset(fade_time_s=0.02), lost, {})
    bad = rec.copy()
    for col in (0, 1, 4):
        idx = rng.choice(n, 40, replace=False)
        bad[idx, col] = rng.choice([np.nan, np.inf, -np.inf], 40)
    bad[3000:3050, 0] = np.nan  # a burst
    out["non_finite"] = (pset(), bad, {})
    slow = rec.copy()
    slow[:, 0] = 30.0 * np.sin(np.arange(n) * 2e-3) + rec[:, 0] * 0.01  # through zero speed
    out["speed_fade"] = (pset(speed_fade_rad_s=(5.0, 20.0)), slow, {})
    out["tight_envelope"] = (pset(T_ctrl_max_Nm=5.0, rate_limit_Nm_per_s=2000.0), rec, {})
    other = pset("b", num=(-20.0, -10.0, 15.0), den=(1.0, -0.3, 0.2, 0.0), rate_limit_Nm_per_s=3.0e4)
    out["atomic_swap"] = (pset(), rec, {n // 2: [(other, 0.0)]})
    out["crossfade_swaps"] = (pset(), rec, {2000: [(other, 0.08)], 2030: [(pset("c"), 0.05)],  # rejected
                                            4000: [(pset("d", L_load=(0.0, 0.0)), 0.05)]})  # fmt: skip
    out["no_delay"] = (pset(N=0), rec, {3000: [(pset("e", N=0, num=(-10.0, 0.0, 0.0)), 0.02)]})
    wild = np.column_stack([rng.normal(0, 1e3, n), rng.normal(0, 1e3, n), rng.random(n) < 0.7, rng.random(n) < 0.3,
                            rng.normal(0, 1e4, n), rng.normal(0, 1e3, n), rng.integers(-3, 30, n)])  # fmt: skip
    blow = pset(L=((3.0, 2.0), (2.0, 3.0), (1.0, 1.0)), L_load=(5.0, 5.0))  # unstable: overflows, restarts
    out["wild_and_blow_up"] = (blow, wild, {n // 3: [(pset(), 0.0)], 2 * n // 3: [(blow, 0.1)]})
    out["w2_not_required"] = (pset(require_w2_valid=False), lost, {})
    framed = drive_record(n, frame=10)
    at_arrival = pset("f", w2_frames=10)
    out["frames_at_arrival"] = (at_arrival, framed, {n // 2: [(pset("g"), 0.05)]})  # and to a set for every tick
    # the deadband of the quantised wheel speed (0.5 rad/s here): half and full depth, swapped in
    out["w2_deadband"] = (pset("h", w2_frames=10, deadband=(0.25, 0.5)), framed,
                          {n // 2: [(pset("i", w2_frames=10, deadband=(0.25, 1.0)), 0.05)]})  # fmt: skip
    return out


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    """One exported and compiled module per CAN delay and real type (the delay is fixed at export)."""
    if ex.c_compiler() is None:
        pytest.fail("no C compiler: install one, or `pip install ziglang` (make install does when none is found)")
    libs = {}
    for N in (0, 10):
        for real in ("double", "float"):
            d = tmp_path_factory.mktemp(f"c_{N}_{real}")
            ex.export_c(pset(N=N), d, real)
            libs[N, real] = ex.build_shared(d, d / "libocm_rt.so")
    d = tmp_path_factory.mktemp("c_10_double_jitter_3")
    ex.export_c(pset(N=10), d, "double", w2_jitter_samples=3)
    libs["jitter 3"] = ex.build_shared(d, d / "libocm_rt.so")
    return libs


def test_frames_late_by_jitter_are_compared_at_their_age_in_c_as_in_python(compiled):
    """CAN frames every 10 ticks arriving 10 - 13 ticks after their sampling: the module
    exported for 3 ticks of jitter and the Python layer give the same bits, and both differ
    from the layer that takes every frame as N ticks old (the age is used)."""
    U = drive_record(3000, frame=10, jitter=3)
    ages = U[U[:, 3] != 0.0, 6]
    assert set(np.unique(ages)) == {10.0, 11.0, 12.0, 13.0}  # the frames' ages at their arrival
    first = pset("j", w2_frames=10)
    events = {1500: [(pset("k", w2_frames=10, deadband=(0.25, 0.5)), 0.05)]}
    Yp, Cp, _ = run_python(first, U, events, jitter=3)
    Yc, Cc, _ = run_c(CLayer(compiled["jitter 3"], "double"), first, U, events)
    np.testing.assert_array_equal(Yc, Yp)
    np.testing.assert_array_equal(Cc, Cp)
    unaware = U.copy()
    unaware[:, 6] = np.nan  # the age not known: every frame taken as N ticks old
    assert np.max(np.abs(run_python(first, unaware, events, jitter=3)[0][:, 2] - Yp[:, 2])) > 1e-3


@pytest.mark.slow
def test_double_equals_python_on_every_scenario(record, compiled):
    sc = scenarios(record)
    assert len(sc) >= 10
    for name, (first, U, events) in sc.items():
        layer = CLayer(compiled[first.observer.delay_samples, "double"], "double")
        Yp, Cp, rp = run_python(first, U, events)
        Yc, Cc, rc = run_c(layer, first, U, events)
        assert np.all(np.isfinite(Yc)), name
        scale = np.maximum(np.abs(Yp), 1.0)
        assert np.max(np.abs(Yc - Yp) / scale) <= 1e-12, name
        np.testing.assert_array_equal(Cc, Cp, err_msg=name)  # identical intervention traces
        assert rc == rp, name
    # and the scenarios do exercise what they are named after
    _, C, rej = run_python(*sc["crossfade_swaps"])
    assert rej == [2030] and C[-1, 5] == 2
    assert run_python(*sc["wild_and_blow_up"])[1][-1, 4] > 0  # restarts after a blow-up
    assert run_python(*sc["tight_envelope"])[1][-1, 0] > 0 and run_python(*sc["tight_envelope"])[1][-1, 1] > 0
    assert run_python(*sc["non_finite"])[1][-1, 3] > 0
    assert run_python(*sc["w2_loss"])[1][-1, 2] > 0


def test_bit_for_bit_on_the_drive(record, compiled):
    first, U, events = scenarios(record)["crossfade_swaps"]
    Yp, _, _ = run_python(first, U, events)
    Yc, _, _ = run_c(CLayer(compiled[10, "double"], "double"), first, U, events)
    np.testing.assert_array_equal(Yc, Yp)


def test_float_within_the_stated_bound(record, compiled):
    worst = 0.0
    for name, (first, U, events) in scenarios(record).items():
        if name == "wild_and_blow_up":
            continue  # overflow thresholds differ between float and double by design
        Yp, _, _ = run_python(first, U, events)
        Yf, _, _ = run_c(CLayer(compiled[first.observer.delay_samples, "float"], "float"), first, U, events)
        err = np.max(np.abs(Yf - Yp), axis=0)
        worst = max(worst, float(err.max()))
        assert np.all(err <= FLOAT_BOUND_NM), (name, err)
    assert worst > 0.0  # it is single precision


def test_export_report_and_the_compiled_in_set(tmp_path):
    ps = pset("exported-set")
    h, c = ex.export_c(ps, tmp_path)
    assert "exported-set" in h.read_text() and "malloc" not in c.read_text()
    rep = ex.report(tmp_path)
    assert rep["ns_per_tick"] > 0.0 and rep["arithmetic_per_slot"] > 40 and rep["source_bytes"] > 5000
    # the compiled-in default equals the record loaded from Python
    lib = ex.build_shared(tmp_path, tmp_path / "lib.so")
    a, b = CLayer(lib, "double"), CLayer(lib, "double")
    a.init(ps)
    b.lib.ocm_rt_init(b.buf, None)
    u = [100.0, 99.0, 1.0, 1.0, 30.0, 40.0, 10.0]
    for k in range(50):
        u[4] = 30.0 + 10.0 * math.sin(k * 0.3)
        assert a.step(u) == b.step(u)


def test_bad_real_type_is_refused(tmp_path):
    with pytest.raises(ValueError, match="real must be"):
        ex.export_c(pset(), tmp_path, "half")


def test_cli_export_c_writes_the_module_and_names_bad_input(tmp_path):
    import json

    from typer.testing import CliRunner

    from ocm.cli import app

    runner = CliRunner()
    f = tmp_path / "set.json"
    f.write_text(pset("cli-set").model_dump_json())
    r = runner.invoke(app, ["export-c", "--params", str(f), "--out", str(tmp_path / "c"), "--real", "float"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "c" / "export_report.json").read_text())
    assert rep["parameter_set"] == "cli-set" and rep["real"] == "float" and rep["ns_per_tick"] > 0
    assert "typedef float ocm_real;" in (tmp_path / "c" / "ocm_rt.h").read_text()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(json.loads(f.read_text()) | {"sample_time_s": -1.0}))
    for args, needle in (
        (["--params", str(tmp_path / "missing.json")], "no such parameter-set file"),
        (["--params", str(bad)], "sample_time_s"),
        (["--params", str(f), "--real", "half"], "--real must be"),
    ):
        r = runner.invoke(app, ["export-c", *args, "--out", str(tmp_path / "x")])
        assert r.exit_code == 2 and needle in r.output, (args, r.output)
    # a controller whose poles are outside the unit circle is refused with the reason
    unstable = json.loads(f.read_text())
    unstable["controller"]["den"] = [1.0, -2.5, 1.0, 0.0]
    bad.write_text(json.dumps(unstable))
    r = runner.invoke(app, ["export-c", "--params", str(bad), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unit circle" in r.output


@st.composite
def random_set(draw, N):
    g = st.floats(-2.0, 2.0)
    L = tuple((draw(g), draw(g) * 0.1) for _ in range(3))
    Ll = (draw(g) * 0.1, draw(g) * 0.1)
    r = draw(st.lists(st.floats(-0.9, 0.9), min_size=3, max_size=3))
    den = tuple(float(v) for v in np.poly(r))
    num = tuple(draw(st.floats(-50.0, 50.0)) for _ in range(3))
    env = dict(T_ctrl_max_Nm=draw(st.floats(1.0, 200.0)), rate_limit_Nm_per_s=draw(st.floats(1e2, 1e6)),
               fade_time_s=draw(st.sampled_from([0.0, 0.01, 0.1])), require_w2_valid=draw(st.booleans()),
               speed_fade_rad_s=draw(st.sampled_from([(0.0, 0.0), (5.0, 20.0), (10.0, 10.0)])))  # fmt: skip
    return pset(draw(st.text("abc", min_size=1, max_size=4)), N=N, L=L, L_load=Ll, phiB=draw(st.sampled_from([0.0, 0.02])),
                num=num, den=den, w2_frames=draw(st.sampled_from([1, 10])),
                deadband=draw(st.sampled_from([(0.0, 0.0), (0.25, 0.5), (0.25, 1.0), (2.0, 0.25)])), **env)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_property_random_sets_inputs_and_swaps_give_the_same_bits(compiled, data):
    N = data.draw(st.sampled_from([0, 10]))
    first = data.draw(random_set(N))
    n = 300
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    scale = data.draw(st.sampled_from([1.0, 100.0, 1e4]))
    U = np.column_stack([rng.normal(50.0, scale, n), rng.normal(50.0, scale, n), rng.random(n) < 0.8, rng.random(n) < 0.2,
                         rng.normal(0.0, 3.0 * scale, n), rng.normal(0.0, scale, n),
                         np.where(rng.random(n) < 0.1, math.nan, rng.integers(-2, 20, n))])  # fmt: skip
    p_bad = data.draw(st.sampled_from([0.0, 0.02, 0.2]))
    for col in (0, 1, 4):
        bad = rng.random(n) < p_bad
        U[bad, col] = rng.choice([math.nan, math.inf, -math.inf], bad.sum())
    events = {}
    for _ in range(data.draw(st.integers(0, 3))):
        k = data.draw(st.integers(0, n - 1))
        events.setdefault(k, []).append((data.draw(random_set(N)), data.draw(st.sampled_from([0.0, 0.005, 0.05]))))
    Yp, Cp, rp = run_python(first, U, events)
    Yc, Cc, rc = run_c(CLayer(compiled[N, "double"], "double"), first, U, events)
    np.testing.assert_array_equal(Yc, Yp)
    np.testing.assert_array_equal(Cc, Cp)
    assert rc == rp
    assert np.all(np.isfinite(Yc[:, 1])) and np.all(np.abs(Yc[:, 1]) <= 200.0)
