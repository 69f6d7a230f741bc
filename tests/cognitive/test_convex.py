"""Convex fixed-order design (cvxpy, DPP): structure, stability, targets over first modes from
2 to 20 Hz, re-design with the built problem, margins of the design report."""

import math

import numpy as np
import pytest

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.convex import ConvexDesigner, ConvexTargets

TS, N = 0.001, 10


def plant(f0, J1=0.1, J2=1.717):
    C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
    return ds.NominalPlant(J1, J2, C, 0.05, 0.02, 40.0, 0.7)


@pytest.fixture(scope="module")
def designer():
    return ConvexDesigner(TS, 5)


@pytest.mark.slow
def test_problem_is_dpp_and_built_once(designer):
    assert designer.problem.is_dpp()
    prob = designer.problem
    ds.design_convex(plant(7.0), TS, N, designer=designer, zeta_ref=1.0)
    ds.design_convex(plant(12.0), TS, N, designer=designer, zeta_ref=1.0)
    assert designer.problem is prob and prob in designer.problems.values()  # re-designs re-solve the built problem


@pytest.mark.slow
def test_the_per_process_designer_gives_the_bits_of_a_fresh_one():
    """designer_for keeps one built problem per (ts, plants, grid) in the process: a design
    through it after other designs has the same bits as one with a designer built for it."""
    from cognitive.convex import designer_for

    shared = designer_for(TS, 5)
    ds.design_convex(plant(12.0), TS, N, designer=shared, zeta_ref=1.0)  # history: another plant first
    after = ds.design_convex(plant(7.0), TS, N, designer=shared, zeta_ref=1.0)
    fresh = ds.design_convex(plant(7.0), TS, N, designer=ConvexDesigner(TS, 5), zeta_ref=1.0)
    assert after.parameter_set == fresh.parameter_set and after.parameter_set.id == fresh.parameter_set.id
    assert designer_for(TS, 5) is shared and after.method == "convex"


@pytest.mark.slow
# designs started from threads other than the main one leave cvxpy's inaccurate-solution
# warning on (catch_warnings is process-wide); the two concurrent designs below are such
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")
def test_the_reference_dampings_on_threads_give_the_design_of_one_thread(monkeypatch):
    """design_convex runs its reference dampings on design_threads() threads, a designer each:
    the set and the report are those of the runs one after the other on one designer, and the
    designers' locks keep two designs from sharing one."""
    import threading

    from cognitive.design.methods import design_threads

    ZRS = (0.7, 1.0, 1.4)  # (of the default four: the same round robin, a quarter less work)
    monkeypatch.setenv("OCM_DESIGN_THREADS", "1")
    ds.clear_design_memo()  # every design below designed, none kept from another
    one = ds.design_convex(plant(7.0), TS, N, max_iter=4, zeta_ref=ZRS)
    monkeypatch.setenv("OCM_DESIGN_THREADS", "zwei")
    with pytest.raises(ValueError, match="OCM_DESIGN_THREADS must be a whole number >= 1, got 'zwei'"):
        design_threads()
    monkeypatch.setenv("OCM_DESIGN_THREADS", "2")
    assert design_threads() == 2  # three reference dampings on two threads: one thread runs two
    ds.clear_design_memo()
    many = ds.design_convex(plant(7.0), TS, N, max_iter=4, zeta_ref=ZRS)
    assert many.parameter_set == one.parameter_set and many.report == one.report
    # two designs at once from two threads (the per-process designers shared): the same sets
    out = [None, None]
    ds.clear_design_memo()

    def run(j):
        out[j] = ds.design_convex(plant(7.0), TS, N, max_iter=4, zeta_ref=ZRS).parameter_set

    th = [threading.Thread(target=run, args=(j,)) for j in (0, 1)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    assert out[0] == out[1] == one.parameter_set


@pytest.mark.slow
@pytest.mark.parametrize("f0, J1, J2", [(2.0, 0.1, 1.717), (7.0, 0.1, 1.717), (12.0, 0.05, 0.2), (20.0, 0.1, 1.717)])
def test_designs_from_2_to_20_hz_reach_damping_and_margin(designer, f0, J1, J2):
    p = plant(f0, J1, J2)
    found = ds.design_convex(p, TS, N, designer=designer)
    ps, rep, res = found.parameter_set, found.report, found.diagnostics["convex"]
    # the dead-zone condition first (stable and damped for every stiffness the backlash leaves);
    # at 20 Hz it costs drive-train damping: 0.40 where the design without it reached 0.65 (and
    # went unstable on the shaft softened below 0.3)
    assert rep.dead_zone["met"], rep.dead_zone
    assert rep.drive_train_damping[0] >= (0.5 if f0 < 20.0 else 0.35), (rep.drive_train_damping, res)
    assert rep.modulus_margin[0] >= 0.5 - 0.005
    assert min(rep.modulus_margin[1:]) >= 0.45 - 0.005  # the corners' bound
    assert max(rep.max_abs_pole) < 1.0
    # the structural zero at z = 1: G_c(1) = 0 whatever the coefficients
    assert abs(lin.gc_at(ps.controller, np.array([1.0]))[0]) == 0.0
    assert rep.gain_margin[0] > 1.0 and rep.phase_margin_deg[0] > 20.0


@pytest.mark.slow
def test_redesign_from_the_active_controller_keeps_the_bounds(designer):
    p = plant(7.0)
    found = ds.design_convex(p, TS, N, designer=designer)
    ps, rep, res = found.parameter_set, found.report, found.diagnostics["convex"]
    drifted = p.scaled(C=0.8, backlash=1.5)
    found = ds.design_convex(drifted, TS, N, designer=designer, L=ds.observer_gains(ps), start=ps.controller,
                             zeta_ref=res.zeta_ref)  # as the OCM re-designs: the active observer and controller
    ps2, rep2, res2 = found.parameter_set, found.report, found.diagnostics["convex"]
    assert rep2.modulus_margin[0] >= 0.5 - 0.005 and rep2.drive_train_damping[0] >= 0.5
    assert rep2.dead_zone["met"]  # held from the active controller, which holds it
    assert res2.solves <= res.solves  # warm: a few iterations


def test_an_undamped_model_is_designed_for(designer):
    """d = 0: the loop without control is marginally stable (no stabilising start for the
    iteration); the design plants get 0.5 % modal damping, the report is on the plant as given."""
    p = ds.NominalPlant(0.1, 0.4, 150.45, 0.0)
    found = ds.design_convex(p, TS, N, designer=designer, zeta_ref=1.0)
    ps, rep = found.parameter_set, found.report
    assert rep.drive_train_damping[0] >= 0.5 and rep.modulus_margin[0] >= 0.495
    assert max(rep.max_abs_pole) < 1.0


def test_bounds_are_held_on_the_fine_grid_not_only_the_problem_grid(designer):
    p = plant(4.0)
    t = ConvexTargets(min_modulus_margin=0.6, corner_modulus_margin=0.55)
    found = ds.design_convex(p, TS, N, designer=designer, targets=t, zeta_ref=1.0)
    ps, rep, res = found.parameter_set, found.report, found.diagnostics["convex"]
    assert rep.modulus_margin[0] >= 0.6 - 0.005 and min(rep.modulus_margin[1:]) >= 0.55 - 0.005


@pytest.mark.slow
def test_effort_bound_lowers_the_high_frequency_gain(designer):
    p = plant(7.0)
    w = 2 * np.pi * np.geomspace(14.0, 499.0, 400)
    free = ds.design_convex(p, TS, N, designer=designer, zeta_ref=1.0).parameter_set
    base = ds.with_parts(ds.template_set(p, TS, N), L=np.array(free.observer.L))
    H = lin.frequency_responses(lin.open_loop(p.linear(TS), base), w)[0]

    def ks(c):
        G = lin.gc_at(c, np.exp(-1j * w * TS))
        return float(np.max(np.abs(G / (1 - G * H))))

    k_free = ks(free.controller)
    found = ds.design_convex(p, TS, N, designer=designer, zeta_ref=1.0,
                                       targets=ConvexTargets(max_effort_gain=0.5 * k_free))  # fmt: skip
    bounded, rep = found.parameter_set, found.report
    assert ks(bounded.controller) <= 0.5 * k_free * 1.01
    assert rep.modulus_margin[0] >= 0.495


def test_bad_targets_and_shapes_are_refused(designer):
    with pytest.raises(ValueError, match="modulus margins"):
        ConvexTargets(min_modulus_margin=1.2)
    with pytest.raises(ValueError, match="max_out_of_band_sensitivity"):
        ConvexTargets(max_out_of_band_sensitivity=0.9)
    with pytest.raises(ValueError, match="n_plants"):
        ConvexDesigner(TS, 0)
    with pytest.raises(ValueError, match="built for"):
        ds.design_convex(plant(7.0), TS, N, designer=designer, robust=False)
    with pytest.raises(ValueError, match="shape"):
        designer.design(lambda f: np.ones((2, f.size)), lambda f: np.ones((2, f.size)), 7.0)


def test_loop_margins_of_known_loops():
    w = np.linspace(1e-3, np.pi / TS, 4000)
    # a gain of 1.5 behind 5 ticks: closest to the critical point 1 where the delay turns L
    # back onto the positive real axis (every 200 Hz), |1 - L| = 0.5 there, gain margin 1/1.5
    mm, gm, pm = ds.loop_margins(1.5 * np.exp(-5j * w * TS))
    assert mm == pytest.approx(0.5, abs=1e-3)
    assert gm == pytest.approx(1 / 1.5, rel=1e-3)
    assert pm == 180.0  # |L| never equals 1
    # |L| falls from 2 to 0 while its angle goes from 0 to -90 degrees: |L| = 1 at -45 degrees
    x = w / w[-1]
    mm, gm, pm = ds.loop_margins(2.0 * (1 - x) * np.exp(-0.5j * np.pi * x))
    assert pm == pytest.approx(45.0, abs=0.1)
    assert gm == math.inf  # it leaves the real axis at w = 0 and never comes back


@pytest.mark.slow
def test_loop_margins_agree_with_python_control_on_a_design(designer):
    """Against control.stability_margins on the frequency data of -L (its negative-feedback
    convention: 1 + (-L) = 1 - L)."""
    import control

    p = plant(7.0)
    found = ds.design_convex(p, TS, N, designer=designer, zeta_ref=1.4)
    ps, rep = found.parameter_set, found.report
    w = np.linspace(1e-3, np.pi / TS, 2000)
    H = lin.frequency_responses(lin.open_loop(p.linear(TS), ps), w)[0]
    L = lin.controller_response(ps, w) * H
    gm, pm, sm, *_ = control.stability_margins((np.abs(L), np.degrees(np.unwrap(np.angle(-L))), w))
    mm, gm_ours, pm_ours = ds.loop_margins(L)
    assert mm == pytest.approx(sm, rel=1e-3)
    assert gm_ours == pytest.approx(gm, rel=2e-2)
    assert pm_ours == pytest.approx(abs(pm), abs=1.0)


@pytest.mark.slow
def test_the_shaft_noise_bound_is_held_where_asked():
    """ConvexTargets.max_shaft_noise (off by default): on the paper-like 7 Hz drive the default
    design passes w2 noise into the shaft at 1.4 C/w0; bounded at 0.5 the screen starts from a
    quiet observer and damper and every candidate keeps within it, the dead-zone condition held."""
    from cognitive.convex import ConvexTargets

    p = plant(7.0)
    free = ds.design_convex(p, TS, N)
    bounded = ds.design_convex(p, TS, N, targets=ConvexTargets(max_shaft_noise=0.5))
    assert free.report.shaft_noise[0] > 1.0
    assert bounded.report.shaft_noise[0] <= 0.5 and bounded.report.dead_zone["met"]
    with pytest.raises(ValueError, match="max_shaft_noise must be > 0"):
        ConvexTargets(max_shaft_noise=0.0)


def test_a_long_can_delay_warns_before_the_design_works(monkeypatch):
    """A CAN delay of more than LONG_DELAY_TICKS ticks: both design methods warn first (the
    closed loops carry the delay line, the design's time grows about with its cube: a delay
    given in the wrong unit would otherwise look like a hang); up to it, no warning. The work
    after the warning is stopped here (its cost is the point)."""
    import warnings

    import cognitive.design.methods as m

    class Started(Exception):
        pass

    def started(*a, **k):
        raise Started

    monkeypatch.setattr(m, "with_min_damping", started)  # design_convex's first step after the check
    monkeypatch.setattr(m, "kalman_observer_candidates", started)  # design_parameter_set's
    n = m.LONG_DELAY_TICKS + 1
    for design in (ds.design_convex, ds.design_parameter_set):
        with pytest.warns(ds.LongDelayWarning, match=rf"CAN delay of {n} ticks \({n} ms at 0.001 s a tick"):
            with pytest.raises(Started):
                design(plant(7.0), TS, n)
        with warnings.catch_warnings():
            warnings.simplefilter("error", ds.LongDelayWarning)
            with pytest.raises(Started):
                design(plant(7.0), TS, m.LONG_DELAY_TICKS)
    # design_best runs both methods and says it once (before, once per method)
    from types import SimpleNamespace

    rep = SimpleNamespace(modulus_margin=(0.6,), drive_train_damping=(0.5,))

    def quick(*a, **k):  # each method as far as its warning
        m.warn_long_delay(a[2], a[1])
        return SimpleNamespace(parameter_set=None, report=rep, method="stub")

    monkeypatch.setattr(m, "design_parameter_set", quick)
    monkeypatch.setattr(m, "design_convex", quick)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        m.design_best(plant(7.0), TS, n)
    assert [type(w.message) for w in said] == [ds.LongDelayWarning]


def test_a_design_asked_again_is_the_kept_one_and_says_its_warning_again(monkeypatch):
    """design_convex keeps its designs per process by their arguments: the same arguments are
    designed once (equal gains given as another array too), any other argument is a new design,
    a caller's designer always designs, the oldest goes beyond DESIGN_MEMO_SIZE, and a kept
    design that does not hold the dead-zone condition warns on every call."""
    import warnings
    from types import SimpleNamespace

    import cognitive.design.methods as m

    calls = []

    def fake(nominal, ts, delay_samples, *, L=None, designer=None, zeta_ref=(0.7, 1.0), dead_zone=True):
        """What the memo sees of a design: its arguments and its result."""
        calls.append((nominal.f0_hz, designer))
        met = nominal.f0_hz < 40.0
        rep = SimpleNamespace(dead_zone={"met": met}, notes=("ok",) if met else ("no design holds the dead-zone condition",))
        return ds.DesignResult(None, rep, "convex", {"n": len(calls)})

    # design_convex is such a kept design (its wrapper's code is the memo's)
    assert ds.design_convex.__code__ is m._kept(fake).__code__ is not fake.__code__
    design = m._kept(fake)
    monkeypatch.setattr(m, "_DESIGN_MEMO", {})
    L = np.arange(6.0).reshape(3, 2)
    a = design(plant(7.0), TS, N, L=L)
    b = design(plant(7.0), TS, N, L=L.copy().tolist())
    assert len(calls) == 1 and a.diagnostics == b.diagnostics and a.diagnostics is not b.diagnostics
    design(plant(7.0), TS, N, L=L, zeta_ref=1.0)
    design(plant(7.1), TS, N, L=L)
    design(plant(7.0), TS, N + 1, L=L)
    design(plant(7.0), TS, N, L=L.T.copy())  # other gains (the same numbers, another shape)
    assert len(calls) == 5
    design(plant(7.0), TS, delay_samples=N, L=L, zeta_ref=(0.7, 1.0))  # the defaults given: the same design
    assert len(calls) == 5
    design(plant(7.0), TS, N, L=L, designer="own")
    design(plant(7.0), TS, N, L=L, designer="own")
    assert calls[-2:] == [(7.0, "own"), (7.0, "own")]
    with pytest.warns(ds.DampingInfeasibleWarning, match="no design holds"):
        design(plant(50.0), TS, N)
    with pytest.warns(ds.DampingInfeasibleWarning, match="no design holds"):
        design(plant(50.0), TS, N)
    assert len(calls) == 8
    with warnings.catch_warnings():
        warnings.simplefilter("error", ds.DampingInfeasibleWarning)
        design(plant(7.0), TS, N, L=L)  # kept, holds the condition: no warning
    assert len(calls) == 8
    monkeypatch.setattr(m, "DESIGN_MEMO_SIZE", 2)
    ds.clear_design_memo()
    for f0 in (3.0, 4.0, 5.0):
        design(plant(f0), TS, N)
    design(plant(5.0), TS, N)
    design(plant(3.0), TS, N)  # the oldest, gone
    assert [round(c[0], 6) for c in calls[8:]] == [3.0, 4.0, 5.0, 3.0]
