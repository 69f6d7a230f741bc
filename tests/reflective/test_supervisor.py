"""The supervisor state machine: hypothesis stateful test over random event sequences (a
candidate that failed validation never becomes active, every transition is an allowed one, the
machine never reaches an undefined state), and scripted scenarios."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from controller.params import DampingController, Envelope, ObserverParams, ParameterSet
from reflective import faults
from reflective.gate import Candidate, GateLimits, LoopAnalysis, ManoeuvreResult
from reflective.supervisor import (
    ALLOWED, Disable, Enable, Mode, Observation, Observe, Propose, RequestReidentification, Supervisor,
    SupervisorConfig, Swap,
)  # fmt: skip

TS, N = 0.001, 10
BASE = ParameterSet(
    id="base", sample_time_s=TS,
    observer=ObserverParams(J1_kgm2=0.1, J2_kgm2=1.7, stiffness_Nm_per_rad=180.0, backlash_half_width_rad=0.02,
                            delay_samples=N, L=((0.3, -0.03), (0.01, 0.02), (-0.03, 0.01))),
    controller=DampingController(num=(-8.0, 11.2, -3.6), den=(1.0, -2.3, 1.74, -0.432)),
    envelope=Envelope(T_ctrl_max_Nm=50.0),
)  # fmt: skip


class FakeAnalysis:
    """The loop and manoeuvre numbers from the candidate's id: ``bad-loop`` unstable,
    ``bad-margin`` a small margin, ``bad-observer`` a diverging observer, ``bad-dyn`` a
    manoeuvre with a large overshoot; anything else fine."""

    def loop(self, ps):
        rad = 1.2 if "bad-loop" in ps.id else 0.95
        mm = 0.1 if "bad-margin" in ps.id else 0.6
        return LoopAnalysis(1.01 if "bad-observer" in ps.id else 0.9, {"nominal": (rad, mm), "corner": (rad, mm)})

    def manoeuvres(self, ps):
        peak = 2.0 if "bad-dyn" in ps.id else 0.8
        return {"tip_in": ManoeuvreResult(True, peak, 10.0)}


def candidate(kind: str, i: int) -> Candidate:
    c = dataclasses.replace(Candidate.from_parameter_set(BASE), id=f"{kind}-{i}")
    if kind == "bad-nan":
        return dataclasses.replace(c, b=(math.nan,) + c.b[1:])
    if kind == "bad-gc1":
        return dataclasses.replace(c, b=c.b[:3] + (c.b[3] + 0.1,))
    if kind == "bad-pole":
        return dataclasses.replace(c, a=(1.0, -1.2, 0.0, 0.0))
    if kind == "bad-envelope":
        return dataclasses.replace(c, envelope=c.envelope | {"T_ctrl_max_Nm": 1e4})
    return c


BAD_KINDS = ("bad-nan", "bad-gc1", "bad-pole", "bad-envelope", "bad-loop", "bad-margin", "bad-observer", "bad-dyn")
CFG = SupervisorConfig(limits=GateLimits(sample_time_s=TS, delay_samples=N, shadow_ticks=100), validation_ticks=10,
                       crossfade_ticks=50, min_dwell_ticks=100, degraded_ticks=50, recover_ticks=50,
                       rollback_window_ticks=200, max_switch_wait_ticks=200)  # fmt: skip


class SupervisorMachine(RuleBasedStateMachine):
    @initialize(enabled=st.booleans())
    def start(self, enabled):
        self.sup = Supervisor(CFG, FakeAnalysis())
        self.st = self.sup.initial(BASE, enabled=enabled)
        self.tick = 0
        self.n_log = 0
        self.proposed_bad: set[str] = set()

    def _apply(self, ev):
        prev = self.st
        self.st, actions = self.sup.handle(self.st, ev)
        for a in actions:
            assert isinstance(a, (Swap, RequestReidentification))
            if isinstance(a, Swap):
                assert a.ps.id == self.st.active.id or a.ps.id == getattr(self.st.candidate, "id", None) or \
                    a.ps.id in (self.st.good.id, "off")  # fmt: skip
        assert prev.log == self.st.log[: len(prev.log)]  # the log only grows

    @rule(i=st.integers(0, 5))
    def propose_good(self, i):
        before = (len(self.st.log), len(self.st.ignored))
        self._apply(Propose(self.tick, candidate("good", i)))
        # a proposal is taken (a transition) or recorded as ignored: never lost
        assert (len(self.st.log), len(self.st.ignored)) != before

    @rule(kind=st.sampled_from(BAD_KINDS), i=st.integers(0, 5))
    def propose_bad(self, kind, i):
        self.proposed_bad.add(f"{kind}-{i}")
        self._apply(Propose(self.tick, candidate(kind, i)))

    @rule(dt=st.integers(1, 400), faults=st.sets(st.sampled_from(["w2_lost", "w1_stuck", "observer_divergence", "set_unstable"]), max_size=2),
          degraded=st.booleans(), switch_ok=st.booleans(), gain=st.one_of(st.just(math.nan), st.floats(0.0, 10.0)),
          shadow_ratio=st.sampled_from([0.5, 1.0, 3.0, math.nan]))  # fmt: skip
    def observe(self, dt, faults, degraded, switch_ok, gain, shadow_ratio):
        self.tick += dt
        obs = Observation(frozenset(faults), degraded, gain, switch_ok, 0.1, 0.1 * shadow_ratio, 1.0)
        self._apply(Observe(self.tick, obs))

    @rule(dt=st.integers(1, 400))
    def quiet(self, dt):
        self.tick += dt
        self._apply(Observe(self.tick, Observation(oscillation_gain=1.0, reference_gain=1.0)))

    @rule()
    def enable(self):
        self._apply(Enable(self.tick))

    @rule()
    def disable(self):
        self._apply(Disable(self.tick))

    @invariant()
    def defined_state(self):
        assert isinstance(self.st.mode, Mode)
        assert self.st.active.id in self.st.validated | {"off"}
        assert not self.st.active.id.startswith("bad-")
        assert self.st.active.id not in self.st.rejected and self.st.good.id not in self.st.rejected
        assert (self.st.candidate_raw is not None) == (self.st.mode in (Mode.CANDIDATE_VALIDATION, Mode.SHADOW, Mode.CROSSFADE))
        if self.st.mode in (Mode.SHADOW, Mode.CROSSFADE):
            assert self.st.candidate is not None and self.st.gate is not None and self.st.gate.passed
        assert not (self.proposed_bad & self.st.validated)
        log = self.st.log
        for j in range(self.n_log, len(log)):
            tr = log[j]
            assert Mode(tr.dst) in ALLOWED[Mode(tr.src)], tr
            if j:
                assert tr.src == log[j - 1].dst
            assert tr.tick >= (log[j - 1].tick if j else 0)
        self.n_log = len(log)


SupervisorMachine.TestCase.settings = settings(
    max_examples=2_000, stateful_step_count=15, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)  # fmt: skip
TestSupervisorStateful = pytest.mark.slow(SupervisorMachine.TestCase)


def _run(events):
    sup = Supervisor(CFG, FakeAnalysis())
    s = sup.initial(BASE)
    out = []
    for ev in events:
        s, acts = sup.handle(s, ev)
        out.extend(acts)
    return s, out


def test_a_good_candidate_goes_through_validation_shadow_and_crossfade():
    ok = Observation(oscillation_gain=1.0, reference_gain=1.0, innovation_active=0.1, innovation_candidate=0.11)
    evs = [Propose(1000, candidate("good", 1))] + [Observe(1000 + 10 * j, ok) for j in range(1, 60)]
    s, acts = _run(evs)
    path = [(t.src, t.dst) for t in s.log]
    assert path == [("NOMINAL", "CANDIDATE_VALIDATION"), ("CANDIDATE_VALIDATION", "SHADOW"), ("SHADOW", "CROSSFADE"),
                    ("CROSSFADE", "NOMINAL")]  # fmt: skip
    # switched at tick 1160; after the rollback window (200 ticks) the new set is the one to return to
    assert s.active.id == "good-1" and s.good.id == "good-1"
    assert [a.ps.id for a in acts if isinstance(a, Swap)] == ["good-1"]
    assert acts[0].crossfade_ticks == CFG.crossfade_ticks


def test_rollback_when_the_new_set_oscillates_more():
    ok = Observation(oscillation_gain=1.0, reference_gain=1.0, innovation_active=0.1, innovation_candidate=0.11)
    evs = [Propose(1000, candidate("good", 1))] + [Observe(1000 + 10 * j, ok) for j in range(1, 25)]
    evs += [Observe(1300, Observation(oscillation_gain=5.0, reference_gain=1.0))]  # inside the window
    s, acts = _run(evs)
    assert s.active.id == "base" and "good-1" in s.rejected
    assert "rollback" in s.log[-1].reason and [a.ps.id for a in acts if isinstance(a, Swap)] == ["good-1", "base"]


def test_fault_falls_back_to_off_and_recovers():
    evs = [Observe(100, Observation(faults=frozenset({"w2_lost"})))]
    evs += [Observe(110 + 10 * j, Observation()) for j in range(60)]
    s, acts = _run(evs)
    assert [(t.src, t.dst) for t in s.log] == [("NOMINAL", "FALLBACK"), ("FALLBACK", "NOMINAL")]
    swaps = [a for a in acts if isinstance(a, Swap)]
    assert swaps[0].ps.id == "off" and swaps[0].crossfade_ticks == CFG.fallback_fade_ticks
    assert swaps[1].ps.id == "base" and s.log[1].tick - s.log[0].tick >= CFG.recover_ticks


def _switched(extra=()):
    """``good-1`` switched in after ``base`` (within its rollback window), then ``extra``."""
    ok = Observation(oscillation_gain=1.0, reference_gain=1.0, innovation_active=0.1, innovation_candidate=0.11)
    evs = [Propose(1000, candidate("good", 1))] + [Observe(1000 + 10 * j, ok) for j in range(1, 18)]
    return _run(evs + list(extra))


@pytest.mark.parametrize("fault", faults.DETECTED, ids=lambda f: f.name)
def test_every_detected_fault_falls_back_to_the_set_its_table_row_names(fault):
    """A wrong observer input (w1, w2, T_mot) goes to off; a failing set to the last good one
    when there is another (a switch before), to off when the failing set is the only one (the
    same set again would change nothing)."""
    s, acts = _switched([Observe(1300, Observation(faults=frozenset({fault.name})))])
    assert s.log[-2].dst == "NOMINAL" and s.log[-2].active_id == "good-1"  # switched, then the fault
    assert s.mode == Mode.FALLBACK and fault.name in s.log[-1].reason
    assert [a.ps.id for a in acts if isinstance(a, Swap)][-1] == ("off" if fault.fallback == "off" else "base")
    s, acts = _run([Observe(100, Observation(faults=frozenset({fault.name})))])  # the first set failing
    assert s.mode == Mode.FALLBACK and [a.ps.id for a in acts if isinstance(a, Swap)] == ["off"]
    # several at once: the strictest wins
    s, acts = _switched([Observe(1300, Observation(faults=frozenset({fault.name, "observer_divergence", "T_mot_stuck"})))])
    assert [a.ps.id for a in acts if isinstance(a, Swap)][-1] == "off"


def test_a_set_that_does_not_suit_the_drive_train_is_rejected_and_not_returned_to():
    """set_unstable blames the set: the only set goes off and stays off (NOMINAL with damping
    off, open for a new candidate) with a re-identification asked for; a glitch's observer
    divergence falls back to off too but returns to the set once cleared."""
    clear = [Observe(200 + 10 * j, Observation()) for j in range(60)]
    s, acts = _run([Observe(100, Observation(faults=frozenset({"set_unstable"})))] + clear)
    assert [(t.src, t.dst) for t in s.log] == [("NOMINAL", "FALLBACK"), ("FALLBACK", "NOMINAL")]
    assert s.active.id == "off" and s.good.id == "off" and "base" in s.rejected
    assert [a.ps.id for a in acts if isinstance(a, Swap)] == ["off", "off"]
    req = [a for a in acts if isinstance(a, RequestReidentification)]
    assert len(req) == 1 and "base" in req[0].reason and "set_unstable" in req[0].reason
    s2, _ = Supervisor(CFG, FakeAnalysis()).handle(s, Propose(5000, candidate("good", 2)))
    assert s2.mode == Mode.CANDIDATE_VALIDATION  # a new set may come
    s, acts = _run([Observe(100, Observation(faults=frozenset({"observer_divergence"})))] + clear)
    assert s.active.id == "base" and "base" not in s.rejected and [a.ps.id for a in acts if isinstance(a, Swap)] == ["off", "base"]
    # after a switch: back to the previous set, the new one rejected
    s, acts = _switched([Observe(1300, Observation(faults=frozenset({"set_unstable"})))] + [Observe(1400 + 10 * j, Observation()) for j in range(60)])
    assert s.active.id == "base" and s.good.id == "base" and "good-1" in s.rejected and s.mode == Mode.NOMINAL


def test_the_fault_table_names_each_fault_once_and_a_stuck_T_mot_goes_to_off():
    assert faults.detected("T_mot_stuck").fallback == "off"  # no set damps on a wrong T_mot estimate
    assert faults.fallback_of(set()) == "last_good" and faults.fallback_of({"observer_divergence"}) == "last_good"
    # each sensor-side one can be injected; a set's fault is made by a set (tests/ocm/test_runner.py)
    assert {f.detected_as for f in faults.INJECTABLE} == set(faults.FAULT_NAMES) - set(faults.SET_FAULTS)
    assert faults.SET_FAULTS == ("set_unstable", "oscillation_growth") and faults.blames_set({"w2_lost", "set_unstable"})
    with pytest.raises(ValueError, match="unknown fault 'w2_stale'"):
        faults.fallback_of({"w2_stale"})


def test_degraded_objectives_request_reidentification_with_hysteresis():
    bad = Observation(degraded=True)
    s, acts = _run([Observe(10 * j, bad) for j in range(1, 4)])
    assert s.mode == Mode.NOMINAL and not acts  # shorter than degraded_ticks
    s, acts = _run([Observe(10 * j, bad) for j in range(1, 10)])
    assert s.mode == Mode.DEGRADED and any(isinstance(a, RequestReidentification) for a in acts)


def _unchanged(new, old) -> bool:
    return all(getattr(new, f.name) is getattr(old, f.name) for f in dataclasses.fields(old))


_TICK = st.integers(-3000, 60_000)


@settings(max_examples=1500, deadline=None, derandomize=True)
@given(mode=st.sampled_from([Mode.NOMINAL] * 6 + list(Mode)), bad_since=st.one_of(st.none(), _TICK),
       clear_since=st.one_of(st.none(), _TICK), drift_since=st.one_of(st.none(), _TICK), last_request=_TICK,
       rollback_until=st.sampled_from([-1, 20_000]), good_active=st.booleans(), start=st.integers(0, 40_000),
       baseline=st.sampled_from([math.inf, 0.5, 2.0]),
       obs=st.lists(st.tuples(st.integers(1, 400), st.sampled_from([False] * 5 + [True]), st.booleans(), st.booleans(),
                              st.sampled_from([math.nan, 0.5, 1.0, 5.0])), min_size=1, max_size=12))  # fmt: skip
def test_quiet_run_takes_only_observations_the_supervisor_decides_nothing_on(mode, bad_since, clear_since, drift_since,
                                                                            last_request, rollback_until, good_active, start,
                                                                            baseline, obs):  # fmt: skip
    """``Supervisor.quiet_run`` is a reading of ``handle``: every observation it counts leaves
    the state's fields as they are (the same objects) and asks for nothing; the runner's quiet
    chunks take those periods without calling ``handle`` (tests/ocm/test_quiet_chunks.py: the
    same bits and transitions as the per-period path)."""
    cfg = dataclasses.replace(CFG, drift_ticks=300, reidentify_interval_ticks=2000)
    sup = Supervisor(cfg, FakeAnalysis())
    s0 = sup.initial(BASE)
    other = BASE.model_copy(update={"id": "other"})
    s0 = dataclasses.replace(s0, mode=mode, bad_since=bad_since, clear_since=clear_since, drift_since=drift_since,
                             last_request=last_request, rollback_until=rollback_until, baseline_gain=baseline,
                             active=BASE if good_active else other, validated=frozenset({"base", "other"}))  # fmt: skip
    if mode in (Mode.CANDIDATE_VALIDATION, Mode.SHADOW, Mode.CROSSFADE):
        c = candidate("good", 0)
        s0 = dataclasses.replace(s0, candidate_raw=c, candidate=BASE, gate=None)
    ticks = start + np.cumsum([o[0] for o in obs])
    flags = [(o[1], o[2], o[3]) for o in obs]
    n = sup.quiet_run(s0, ticks, *(np.array(col) for col in zip(*flags)))
    assert 0 <= n <= len(obs)
    for j in range(n):
        faulty, degraded, drifted = flags[j]
        ob = Observation(frozenset({"w2_lost"}) if faulty else frozenset(), degraded, obs[j][4], True,
                         reference_gain=1.0, drifted=drifted, model_error_gain=2.0, recent_gain=obs[j][4])  # fmt: skip
        new, actions = sup.handle(s0, Observe(int(ticks[j]), ob))
        assert not actions and _unchanged(new, s0), (j, flags[j], int(ticks[j]))


def test_quiet_run_counts_up_to_the_first_decision():
    """In NOMINAL the periods before a decision are counted and the one that decides is not: a
    drift that goes on without asking until the request interval is up; a degraded run until
    it has lasted ``degraded_ticks``; a fault at once; any other mode: none."""
    cfg = dataclasses.replace(CFG, drift_ticks=300, reidentify_interval_ticks=2000)
    sup = Supervisor(cfg, FakeAnalysis())
    s0 = dataclasses.replace(sup.initial(BASE), clear_since=0)
    ticks = 100 * np.arange(1, 31)
    no, yes = np.zeros(30, bool), np.ones(30, bool)
    assert sup.quiet_run(s0, ticks, no, no, no) == 30
    # a drift seen since tick 50, the last request at 0: it asks at the first tick >= 2000
    drifting = dataclasses.replace(s0, drift_since=50, last_request=0)
    n = sup.quiet_run(drifting, ticks, no, no, yes)
    assert ticks[n] == 2000
    _, acts = sup.handle(drifting, Observe(int(ticks[n]), Observation(drifted=True)))
    assert any(isinstance(a, RequestReidentification) for a in acts)
    assert sup.quiet_run(drifting, ticks, no, no, no) == 0  # the drift ends: the state changes
    # degraded since tick 80 (degraded_ticks 50): tick 100 is within it, tick 200 goes DEGRADED
    bad = dataclasses.replace(s0, bad_since=80, clear_since=None)
    assert sup.quiet_run(bad, ticks, no, yes, no) == 1
    new, acts = sup.handle(bad, Observe(200, Observation(degraded=True)))
    assert new.mode == Mode.DEGRADED and any(isinstance(a, RequestReidentification) for a in acts)
    assert sup.quiet_run(bad, ticks, no, no, no) == 0  # fine again: a run of fine periods starts
    faulty = no.copy()
    faulty[4] = True
    assert sup.quiet_run(s0, ticks, faulty, no, no) == 4
    # after a switch, while the rollback watch runs (and when it ends: the set proved itself), the
    # supervisor decides
    other = BASE.model_copy(update={"id": "other"})
    watched = dataclasses.replace(s0, active=other, rollback_until=2500, baseline_gain=0.5)
    assert sup.quiet_run(watched, ticks, no, no, no) == 0
    new, _ = sup.handle(watched, Observe(2600, Observation()))
    assert new.good.id == "other" and new.rollback_until == -1
    for m in set(Mode) - {Mode.NOMINAL}:
        assert sup.quiet_run(dataclasses.replace(s0, mode=m), ticks, no, no, no) == 0


@pytest.mark.parametrize("gap", [100, 300])
def test_a_set_failing_again_within_its_watch_is_rejected(gap):
    """observer_divergence twice: the second within rollback_window_ticks (200) of the set's
    return blames it (off for good, a re-identification asked for); later it is a new glitch."""
    div = Observation(faults=frozenset({"observer_divergence"}))
    clear = [Observe(200 + 10 * j, Observation()) for j in range(6)]  # recovered at tick 250
    s, acts = _run([Observe(100, div)] + clear + [Observe(250 + gap, div)] + [Observe(260 + gap + 10 * j, Observation()) for j in range(6)])
    assert s.log[1].dst == "NOMINAL" and s.log[1].tick == 250 and s.log[2].dst == "FALLBACK"
    if gap <= CFG.rollback_window_ticks:
        assert "again within" in s.log[2].reason and "base" in s.rejected and s.active.id == "off"
        assert any(isinstance(a, RequestReidentification) for a in acts)
    else:
        assert "again" not in s.log[2].reason and not s.rejected and s.active.id == "base"


def test_the_shadow_waits_for_a_comparison_before_it_decides():
    """With supervisor periods longer than the shadow time the first observation in SHADOW has
    no innovations yet (the shadow run starts at its boundary): the verdict waits for one that
    has them (it was "shadow failed: innovation RMS nan", every candidate rejected); with none
    at all it fails once max_switch_wait_ticks more have passed."""
    none = Observation(oscillation_gain=1.0, reference_gain=1.0)
    ok = Observation(oscillation_gain=1.0, reference_gain=1.0, innovation_active=0.1, innovation_candidate=0.11)
    evs = [Propose(1000, candidate("good", 1)), Observe(1010, none), Observe(1200, none), Observe(1400, ok), Observe(1600, ok)]
    s, acts = _run(evs)
    assert [t.dst for t in s.log] == ["CANDIDATE_VALIDATION", "SHADOW", "CROSSFADE", "NOMINAL"], s.log
    assert s.log[2].tick == 1400 and "good-1" not in s.rejected and s.active.id == "good-1"
    s, _ = _run(evs[:3] + [Observe(1010 + CFG.limits.shadow_ticks + CFG.max_switch_wait_ticks, none)])
    assert s.log[-1].dst == "NOMINAL" and "shadow failed" in s.log[-1].reason and "good-1" in s.rejected
