"""The supervisor: a state machine that validates, shadow-tests and switches parameter sets,
monitors the objectives and falls back (the Simplex rule: only what passed the gate acts).

Functional: :meth:`Supervisor.handle` maps (state, event) to (new state, actions); the state is
a frozen record, every transition is logged (tick, from, to, reason, active and candidate ids).
Timers count ticks. The composing layer (``ocm``) turns actions into swaps of the real-time
layer's parameter slots at tick boundaries and feeds observations back every M ticks.

Modes and what moves between them:

- OFF: no damping (the off set, zero controller, is active). ``Enable`` -> NOMINAL.
- NOMINAL: the active set damps. A ``Propose`` -> CANDIDATE_VALIDATION; a monitor verdict
  ``degraded`` for ``degraded_ticks`` -> DEGRADED (and a re-identification request); a fault ->
  FALLBACK.
- DEGRADED: as NOMINAL, with a re-identification requested; back to NOMINAL after the monitor
  has been fine for ``recover_ticks``.
- Model drift (the monitor's innovation check) for ``drift_ticks`` in NOMINAL or DEGRADED:
  a re-identification request, at most one per ``reidentify_interval_ticks``; the mode stays
  (the damping may still be fine: the model no longer is).
- CANDIDATE_VALIDATION: the gate's static and dynamic checks, decided ``validation_ticks``
  after the proposal (the decision latency); pass -> SHADOW, fail -> back (the candidate is
  recorded as rejected and can never become active).
- SHADOW: the candidate's observer runs beside the active one on live signals for
  ``limits.shadow_ticks`` (and at least until one period has compared them, at most
  ``max_switch_wait_ticks`` more); its innovation against the active set's decides: pass -> waits for a
  good moment to switch (low driver torque, the shaft outside the backlash gap; at most
  ``max_switch_wait_ticks``), then CROSSFADE; fail -> back, rejected.
- CROSSFADE: a bumpless swap over ``crossfade_ticks``; then NOMINAL with the candidate active,
  the previous set kept as last known good. If within ``rollback_window_ticks`` the oscillation
  gain (oscillation per excitation, :mod:`reflective.monitor`) exceeds ``rollback_factor`` times
  the level of the previous set (the larger of its settled baseline and its gain over the
  last seconds, the monitor's ``recent_gain``), looked at from ``rollback_settle_ticks`` after
  the switch on (before, the smoothed gain still holds the previous set's oscillation): rollback to the
  previous set (bumpless), the candidate marked rejected; logged as a transition of the mode
  to itself (the mode does not change).
- FALLBACK: on a fault (w2 lost or stale, a stuck or non-finite sensor, observer divergence,
  the set unstable on the drive train) from any mode but OFF: the off set (damping faded out
  over ``fallback_fade_ticks``), or the last known good set for faults that do not concern the
  sensors (``fallback_to_last_good``) if that is not the set that failed (else off: the same
  set again would change nothing); back to NOMINAL with the last known good set once no fault
  was seen for ``recover_ticks``. A switch in progress is abandoned. A fault that blames the
  set (``set_unstable``, ``oscillation_growth``: :data:`reflective.faults.SET_FAULTS`) also rejects the failing set,
  makes the fallback's set the one to return to (off, when the failing set was the only one:
  NOMINAL with damping off, open for a new candidate) and asks for a re-identification. So
  does a set's own failure (a ``last_good`` fault: its observer diverging) within
  ``rollback_window_ticks`` of its return from the fallback the same failure caused: once may
  be a sensor glitch, twice running is the set (a sign-flipped G_c diverged, fell back to off
  and came back eight times in 9 s before).

Hysteresis and dwell: after a switch, no new candidate is taken for ``min_dwell_ticks``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace

import numpy as np

from controller.params import DampingController, ParameterSet
from reflective.faults import SET_FAULTS, blames_set, fallback_of
from reflective.gate import Analysis, Candidate, GateLimits, GateResult, shadow_check, validate_dynamic, validate_static

__all__ = [
    "Mode",
    "ALLOWED",
    "SupervisorConfig",
    "SupervisorState",
    "Transition",
    "Observation",
    "Enable",
    "Disable",
    "Propose",
    "Observe",
    "Swap",
    "RequestReidentification",
    "Supervisor",
    "off_set",
]


class Mode(str, enum.Enum):
    OFF = "OFF"
    NOMINAL = "NOMINAL"
    DEGRADED = "DEGRADED"
    CANDIDATE_VALIDATION = "CANDIDATE_VALIDATION"
    SHADOW = "SHADOW"
    CROSSFADE = "CROSSFADE"
    FALLBACK = "FALLBACK"


#: every transition the machine may make
ALLOWED: dict[Mode, frozenset[Mode]] = {
    Mode.OFF: frozenset({Mode.NOMINAL}),
    Mode.NOMINAL: frozenset({Mode.NOMINAL, Mode.OFF, Mode.DEGRADED, Mode.CANDIDATE_VALIDATION, Mode.FALLBACK}),
    Mode.DEGRADED: frozenset({Mode.DEGRADED, Mode.OFF, Mode.NOMINAL, Mode.CANDIDATE_VALIDATION, Mode.FALLBACK}),
    Mode.CANDIDATE_VALIDATION: frozenset({Mode.OFF, Mode.NOMINAL, Mode.DEGRADED, Mode.SHADOW, Mode.FALLBACK}),
    Mode.SHADOW: frozenset({Mode.OFF, Mode.NOMINAL, Mode.DEGRADED, Mode.CROSSFADE, Mode.FALLBACK}),
    Mode.CROSSFADE: frozenset({Mode.OFF, Mode.NOMINAL, Mode.FALLBACK}),
    Mode.FALLBACK: frozenset({Mode.OFF, Mode.NOMINAL}),
}


def off_set(template: ParameterSet) -> ParameterSet:
    """The set that does not damp: ``template``'s observer and envelope, G_c = 0."""
    return template.model_copy(update={
        "id": "off", "provenance": "reflective.supervisor.off_set: damping off",
        "controller": DampingController(num=(0.0, 0.0, 0.0), den=(1.0, 0.0, 0.0, 0.0)),
    })  # fmt: skip


@dataclass(frozen=True)
class SupervisorConfig:
    limits: GateLimits
    validation_ticks: int = 10
    crossfade_ticks: int = 200
    fallback_fade_ticks: int = 20
    max_switch_wait_ticks: int = 2000
    min_dwell_ticks: int = 2000
    degraded_ticks: int = 500
    recover_ticks: int = 500
    rollback_window_ticks: int = 2000
    rollback_factor: float = 2.0
    rollback_settle_ticks: int = 0  # the monitor's gain reflects the new set only after its smoothing time
    fallback_to_last_good: bool = True  # for faults that are not sensor faults
    drift_ticks: int = 1000  # a model drift seen this long asks for a re-identification
    reidentify_interval_ticks: int = 20000  # at most one request per interval


@dataclass(frozen=True)
class Transition:
    tick: int
    src: str
    dst: str
    reason: str
    active_id: str
    candidate_id: str


@dataclass(frozen=True)
class Observation:
    """What the monitor saw over the last period (see :mod:`reflective.monitor`)."""

    faults: frozenset[str] = frozenset()
    degraded: bool = False
    oscillation_gain: float = float("nan")  # w1 oscillation per driver excitation (NaN: too little excitation)
    switch_ok: bool = True  # low driver torque and the shaft outside the backlash gap
    innovation_active: float = float("nan")  # shadow: RMS innovation of the active observer
    innovation_candidate: float = float("nan")  # shadow: RMS innovation of the candidate's
    reference_gain: float = float("nan")  # the gain the active set settled at (the monitor's baseline)
    drifted: bool = False  # the observer's model no longer fits (innovation per excitation up)
    model_error_gain: float = float("nan")
    recent_gain: float = float("nan")  # the oscillation gain over the last seconds (slowly smoothed)


@dataclass(frozen=True)
class Enable:
    tick: int


@dataclass(frozen=True)
class Disable:
    tick: int


@dataclass(frozen=True)
class Propose:
    tick: int
    candidate: Candidate


@dataclass(frozen=True)
class Observe:
    tick: int
    obs: Observation


@dataclass(frozen=True)
class Swap:
    """Action: put ``ps`` into the real-time layer at the next tick boundary, cross-faded over
    ``crossfade_ticks`` (0: atomic)."""

    ps: ParameterSet
    crossfade_ticks: int
    reason: str


@dataclass(frozen=True)
class RequestReidentification:
    """Action: ask the cognitive layer for a re-identification. ``restart``: the loop changed
    (the set in it failed and went off): a window being recorded is started again, so that it
    holds the drive train as it runs now and not the failing set's loop."""

    reason: str
    restart: bool = False


@dataclass(frozen=True)
class SupervisorState:
    mode: Mode
    active: ParameterSet
    good: ParameterSet  # the set to return to (last known good)
    off: ParameterSet
    candidate: ParameterSet | None = None
    candidate_raw: Candidate | None = None
    since: int = 0  # tick the mode was entered
    last_switch: int = -(10**12)
    bad_since: int | None = None  # first tick of the current run of degraded / faulty periods
    clear_since: int | None = None  # first tick of the current run of fine periods
    baseline_gain: float = float("inf")
    rollback_until: int = -1
    shadow_sum: tuple[float, float, int] = (0.0, 0.0, 0)
    gate: GateResult | None = None
    validated: frozenset[str] = frozenset()
    rejected: frozenset[str] = frozenset()
    log: tuple[Transition, ...] = field(default_factory=tuple)
    #: proposals not taken, with the reason (busy, rejected before, within the dwell time)
    ignored: tuple[tuple[int, str, str], ...] = field(default_factory=tuple)
    drift_since: int | None = None  # first tick of the current run of drifted periods
    last_request: int = -(10**12)  # tick of the last re-identification request
    fallen_from: str = ""  # the set whose own failure (a last_good fault) caused the fallback in progress
    probation: tuple[str, int] = ("", -1)  # a set back from its own failure, and the tick its watch ends


class Supervisor:
    """The machine with its configuration and the loop analysis it validates with."""

    def __init__(self, config: SupervisorConfig, analysis: Analysis | None = None, dynamic: bool = True):
        self.cfg, self.analysis, self.dynamic = config, analysis, dynamic and analysis is not None

    def initial(self, ps: ParameterSet, enabled: bool = True, tick: int = 0) -> SupervisorState:
        """The start: ``ps`` (designed and validated offline) active, or OFF."""
        off = off_set(ps)
        st = SupervisorState(Mode.NOMINAL if enabled else Mode.OFF, ps if enabled else off, ps, off, since=tick,
                             validated=frozenset({ps.id}))  # fmt: skip
        return st

    # ------------------------------------------------------------------------------------------
    def _go(self, st: SupervisorState, tick: int, dst: Mode, reason: str, **upd) -> SupervisorState:
        if dst not in ALLOWED[st.mode]:  # pragma: no cover - a programming error, tests check it
            raise RuntimeError(f"transition {st.mode.value} -> {dst.value} is not allowed ({reason})")
        st = replace(st, **upd)
        cand = st.candidate_raw.id if st.candidate_raw is not None else ""
        tr = Transition(tick, st.mode.value, dst.value, reason, st.active.id, cand)
        return replace(st, mode=dst, since=tick, log=st.log + (tr,))

    def _drop_candidate(self, st: SupervisorState, reject: bool) -> SupervisorState:
        rej = st.rejected | {st.candidate_raw.id} if reject and st.candidate_raw is not None else st.rejected
        return replace(st, candidate=None, candidate_raw=None, gate=None, shadow_sum=(0.0, 0.0, 0), rejected=rej)

    def handle(self, st: SupervisorState, ev) -> tuple[SupervisorState, list]:
        """One event; returns the new state and the actions for the composing layer."""
        if isinstance(ev, Enable):
            if st.mode == Mode.OFF:
                st = self._go(st, ev.tick, Mode.NOMINAL, "enabled", active=st.good)
                return st, [Swap(st.good, self.cfg.crossfade_ticks, "enabled")]
            return st, []
        if isinstance(ev, Disable):
            if st.mode == Mode.OFF:
                return st, []
            st = self._drop_candidate(st, reject=False)
            st = self._go(st, ev.tick, Mode.OFF, "disabled", active=st.off)
            return st, [Swap(st.off, self.cfg.fallback_fade_ticks, "disabled")]
        if isinstance(ev, Propose):
            return self._propose(st, ev)
        if isinstance(ev, Observe):
            return self._observe(st, ev.tick, ev.obs)
        raise TypeError(f"unknown event {ev!r}")

    def quiet_run(self, st: SupervisorState, ticks: np.ndarray, faulty: np.ndarray, degraded: np.ndarray,
                  drifted: np.ndarray) -> int:  # fmt: skip
        """How many of a run of observations, from the first on, :meth:`handle` would take
        without deciding anything: for each, ``Observe(ticks[j], obs)`` with ``obs.faults``
        non-empty where ``faulty[j]``, ``obs.degraded = degraded[j]``, ``obs.drifted =
        drifted[j]`` (whatever its gains) gives back a state of the same fields as ``st`` and no
        actions, so the state stays ``st`` through them. It reads :meth:`_observe` for NOMINAL
        without a rollback watch: no fault; the degraded verdict neither starting nor ending its
        run nor lasting ``degraded_ticks``; a drift neither starting nor ending its run nor asking
        for a re-identification. 0 in any other mode (and at the first observation that may
        decide): there :meth:`handle` itself runs. The composing layer runs a quiet chunk's
        periods through it (:func:`ocm.layers.runner.run_layers`); tested against
        :meth:`handle` (tests/reflective/test_supervisor.py)."""
        if st.mode != Mode.NOMINAL or st.rollback_until >= 0 or not len(ticks):
            return 0
        cfg = self.cfg
        ticks = np.asarray(ticks, dtype=np.int64)
        degraded, drifted = np.asarray(degraded, dtype=bool), np.asarray(drifted, dtype=bool)
        ok = ~np.asarray(faulty, dtype=bool)
        if st.bad_since is None and st.clear_since is not None:  # a run of fine periods goes on
            ok &= ~degraded
        elif st.bad_since is not None and st.clear_since is None:  # a run of degraded ones, not yet long enough
            ok &= degraded & (ticks - st.bad_since < cfg.degraded_ticks)
        else:
            return 0
        if st.drift_since is None:
            ok &= ~drifted
        else:  # a drift goes on without asking (too short, or asked within the interval)
            ok &= drifted & ~((ticks - st.drift_since >= cfg.drift_ticks) &
                              (ticks - st.last_request >= cfg.reidentify_interval_ticks))  # fmt: skip
        return int(ok.size if ok.all() else np.argmin(ok))

    def _propose(self, st: SupervisorState, ev: Propose):
        c = ev.candidate
        why = None
        if st.mode not in (Mode.NOMINAL, Mode.DEGRADED):
            why = f"not taken in {st.mode.value}"  # busy, off or in fallback: the caller may retry
        elif c.id in st.rejected:
            why = "rejected before"
        elif ev.tick - st.last_switch < self.cfg.min_dwell_ticks:
            why = f"within the dwell time of {self.cfg.min_dwell_ticks} ticks after a switch"
        if why is not None:
            return replace(st, ignored=st.ignored + ((ev.tick, c.id, why),)), []
        st = replace(st, candidate_raw=c, candidate=None, gate=None)
        return self._go(st, ev.tick, Mode.CANDIDATE_VALIDATION, f"candidate {c.id} proposed"), []

    def _back(self, st: SupervisorState, tick: int, reason: str, reject: bool):
        st = self._drop_candidate(st, reject)
        return self._go(st, tick, Mode.NOMINAL, reason)

    def _observe(self, st: SupervisorState, tick: int, obs: Observation):
        cfg = self.cfg
        actions: list = []
        # faults first, from every mode but OFF
        if obs.faults and st.mode != Mode.OFF:
            st = replace(st, clear_since=None)
            if st.mode != Mode.FALLBACK:
                # a wrong observer input: no set can damp, off; else the last good set if it is
                # not the one that failed (the table of fault kinds, reflective.faults, says which
                # is which); a fault that blames the set rejects it for good: the set to return
                # to is then the fallback's, and the cognitive layer is asked for a new one
                set_failed = fallback_of(obs.faults) == "last_good"
                # the set itself failing again soon after it came back from its own failure
                again = set_failed and st.probation[0] == st.active.id and tick <= st.probation[1]
                blamed = blames_set(obs.faults) or again
                if blamed and st.mode == Mode.CROSSFADE:
                    # the incoming set is fading in: it is the newcomer to blame, the active set
                    # ran before it (a rollback)
                    failing, back = st.candidate, st.active
                else:
                    failing = st.active
                    back = st.good if st.good.id != failing.id else st.off
                to_off = not set_failed or not cfg.fallback_to_last_good
                target = st.off if to_off else back
                st = self._drop_candidate(st, reject=False)
                blamed = blamed and failing.id != st.off.id
                if blamed:
                    st = replace(st, rejected=st.rejected | {failing.id}, good=back, rollback_until=-1)
                why = f"fault: {sorted(obs.faults)}" + (f" again within {cfg.rollback_window_ticks} ticks of its return"
                                                        if again else "")  # fmt: skip
                fallen = failing.id if set_failed and not blamed and failing.id != st.off.id else ""
                st = self._go(st, tick, Mode.FALLBACK, why, active=target, fallen_from=fallen, probation=("", -1))
                actions.append(Swap(target, cfg.fallback_fade_ticks, f"fallback: {sorted(obs.faults)}"))
                if blamed:
                    st = replace(st, last_request=tick)
                    seen = sorted(set(obs.faults) & set(SET_FAULTS)) or sorted(obs.faults)
                    actions.append(RequestReidentification(f"the set {failing.id} does not suit the drive train: {seen}"
                                                           + (" (failed again)" if again else ""), restart=True))  # fmt: skip
            return st, actions
        if st.mode == Mode.FALLBACK:
            clear = tick if st.clear_since is None else st.clear_since
            st = replace(st, clear_since=clear)
            if tick - clear >= cfg.recover_ticks:
                watch = (st.good.id, tick + cfg.rollback_window_ticks) if st.fallen_from == st.good.id else ("", -1)
                st = self._go(st, tick, Mode.NOMINAL, "faults cleared", active=st.good, clear_since=None, bad_since=None,
                              fallen_from="", probation=watch)  # fmt: skip
                actions.append(Swap(st.good, cfg.crossfade_ticks, "recovered"))
            return st, actions
        if st.mode == Mode.OFF:
            return st, actions
        # rollback watch after a switch
        if st.mode in (Mode.NOMINAL, Mode.DEGRADED) and tick <= st.rollback_until and st.active.id != st.good.id and \
                tick - st.last_switch >= cfg.rollback_settle_ticks:  # fmt: skip
            if obs.oscillation_gain > cfg.rollback_factor * st.baseline_gain:  # False for NaN
                bad = st.active
                reason = (f"rollback: oscillation gain {obs.oscillation_gain:.3g} > {cfg.rollback_factor} x "
                          f"{st.baseline_gain:.3g} after switching to {bad.id}")  # fmt: skip
                st = replace(st, rejected=st.rejected | {bad.id}, active=st.good, rollback_until=-1, last_switch=tick)
                st = replace(st, log=st.log + (Transition(tick, st.mode.value, st.mode.value, reason, st.active.id, bad.id),))
                actions.append(Swap(st.good, cfg.crossfade_ticks, f"rollback from {bad.id}"))
                return st, actions
        if st.mode in (Mode.NOMINAL, Mode.DEGRADED) and tick > st.rollback_until >= 0 and st.active.id != st.good.id:
            st = replace(st, good=st.active, rollback_until=-1)  # the new set proved itself
        # monitor verdicts: NOMINAL <-> DEGRADED with hysteresis
        if obs.degraded:
            bad_since = tick if st.bad_since is None else st.bad_since
            st = replace(st, bad_since=bad_since, clear_since=None)
            if st.mode == Mode.NOMINAL and tick - bad_since >= cfg.degraded_ticks:
                st = self._go(st, tick, Mode.DEGRADED, "objectives degraded", last_request=tick)
                actions.append(RequestReidentification("objectives degraded"))
        else:
            clear = tick if st.clear_since is None else st.clear_since
            if st.clear_since != clear or st.bad_since is not None:  # (a copy of the state only when it changes)
                st = replace(st, clear_since=clear, bad_since=None)
            if st.mode == Mode.DEGRADED and tick - clear >= cfg.recover_ticks:
                st = self._go(st, tick, Mode.NOMINAL, "objectives recovered")
        # model drift: ask the cognitive layer, at most once per interval (the mode stays)
        if obs.drifted:
            since = tick if st.drift_since is None else st.drift_since
            st = replace(st, drift_since=since)
            if st.mode in (Mode.NOMINAL, Mode.DEGRADED) and tick - since >= cfg.drift_ticks and \
                    tick - st.last_request >= cfg.reidentify_interval_ticks:  # fmt: skip
                st = replace(st, last_request=tick)
                actions.append(RequestReidentification(f"model drift (innovation gain {obs.model_error_gain:.3g})"))
        elif st.drift_since is not None:
            st = replace(st, drift_since=None)
        if st.mode == Mode.CANDIDATE_VALIDATION and tick - st.since >= cfg.validation_ticks:
            res = validate_static(st.candidate_raw, cfg.limits, self.analysis)
            if res.passed and self.dynamic:
                dyn = validate_dynamic(res.parameter_set, cfg.limits, self.analysis)
                res = GateResult(res.candidate_id, all(c.passed for c in dyn), res.checks + dyn,
                                 res.parameter_set if all(c.passed for c in dyn) else None)  # fmt: skip
            if res.passed:
                st = replace(st, candidate=res.parameter_set, gate=res)
                st = self._go(st, tick, Mode.SHADOW, f"gate passed ({len(res.checks)} checks)")
            else:
                st = self._back(st, tick, f"gate failed: {res.reason}", reject=True)
            return st, actions
        if st.mode == Mode.SHADOW:
            a, c, n = st.shadow_sum
            if obs.innovation_active == obs.innovation_active and obs.innovation_candidate == obs.innovation_candidate:
                a, c, n = a + obs.innovation_active**2, c + obs.innovation_candidate**2, n + 1
            elif obs.innovation_candidate != obs.innovation_candidate and obs.innovation_active == obs.innovation_active:
                a, c, n = a + obs.innovation_active**2, float("inf"), n + 1  # the candidate diverged
            st = replace(st, shadow_sum=(a, c, n))
            if tick - st.since < cfg.limits.shadow_ticks:
                return st, actions
            if n == 0 and tick - st.since < cfg.limits.shadow_ticks + cfg.max_switch_wait_ticks:
                # no comparison yet: the shadow run starts at the first period's boundary and
                # compares from the next (with supervisor periods longer than the shadow time a
                # candidate was rejected on no data: "innovation RMS nan")
                return st, actions
            chk = shadow_check((c / max(n, 1)) ** 0.5 if n else float("nan"), (a / max(n, 1)) ** 0.5 if n else 0.0,
                               cfg.limits)  # fmt: skip
            if not chk.passed:
                return self._back(st, tick, f"shadow failed: {chk.message}", reject=True), actions
            waited = tick - st.since - cfg.limits.shadow_ticks
            if not obs.switch_ok and waited < cfg.max_switch_wait_ticks:
                return st, actions  # wait for low torque, outside the gap
            gate = replace(st.gate, checks=st.gate.checks + (chk,))
            # the level to hold: what the previous set settled at, or what it reaches now if that is
            # more (after a drift the old level is out of reach for any set); none learnt: no rollback
            seen = [g for g in (obs.reference_gain, obs.recent_gain) if g == g]
            ref = max(seen) if seen else float("inf")
            st = replace(st, gate=gate, validated=st.validated | {st.candidate.id}, baseline_gain=ref)
            st = self._go(st, tick, Mode.CROSSFADE, f"shadow passed; switching ({'good moment' if obs.switch_ok else 'waited too long'})")
            actions.append(Swap(st.candidate, cfg.crossfade_ticks, f"switch to {st.candidate.id}"))
            return st, actions
        if st.mode == Mode.CROSSFADE and tick - st.since >= cfg.crossfade_ticks:
            new = st.candidate
            st = replace(st, good=st.active, active=new, last_switch=tick, rollback_until=tick + cfg.rollback_settle_ticks + cfg.rollback_window_ticks)
            st = self._drop_candidate(st, reject=False)
            st = self._go(st, tick, Mode.NOMINAL, f"switched to {new.id}")
        return st, actions
