"""The three layers on one clock (:func:`run_layers`).

- controller: the real-time layer in the compiled loop, every tick;
- reflective: the monitor and the supervisor every ``period_ticks``; their actions become
  parameter swaps at the tick boundary;
- cognitive: asynchronous jobs. When the supervisor asks for a re-identification, the
  cognitive layer records a window of the signals a vehicle has (from the request on), then
  identifies and re-designs on it (:mod:`ocm.layers.cognitive`).

One supervisor period is: the drive train's changes and the faults due now, the proposals due
now, the compiled loop over the period, the cognitive job's window, the monitor (and the
shadow run), the supervisor and its actions, the monitor's band. Each is a step of
:class:`_Drive`, the working state of one drive (nothing of it outlives the call but the
:class:`ocm.layers.records.LayersState` it ends with).

Quiet periods in one call (:meth:`_Drive.quiet_periods`): while the supervisor is NOMINAL with
nothing pending (no job, no shadow, no band to re-centre, no rollback watch, no event due) and
the real-time layer's counters do not move, a period changes nothing but the monitor's state.
Then up to :data:`QUIET_CHUNK_PERIODS` periods run in one compiled call, the monitor runs over
their recording in another (:func:`reflective.monitor.monitor_periods`: its kernel period by
period, the same bits as :func:`reflective.monitor.monitor_step`), and the supervisor takes
them (the same values a period-by-period run records: the loop's chunked run is bit for bit its
per-period run): the leading periods it would take without deciding at once, from the
monitor's flags (:meth:`reflective.supervisor.Supervisor.quiet_run`), the rest one by one
through :meth:`~reflective.supervisor.Supervisor.handle`; at the first period in
which the supervisor would act or change its state, the loop is run again from the chunk's
start to that period's start, and the period-by-period path takes over there. The per-period
path is the specification: ``quiet_chunks=False`` runs it alone (the tests compare both).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from controller import rt
from controller.params import ParameterSet
from ocm import loop as lp
from ocm.layers.cognitive import CognitiveLayer
from ocm.layers.records import FAULTS, Job, LayersState, Proposal, Recentre, SupervisedRun
from ocm.layers.shadow import Shadow, shadow_step, start_shadow
from ocm.store.columns import OCM_RECORD, WINDOW_SIGNALS
from reflective.monitor import (MonitorConfig, drift_baseline_learnt, monitor_init, monitor_periods, monitor_restart,
                                monitor_retune, monitor_step, observation, observation_flags, reset_baseline)
from reflective.supervisor import Mode, Observe, Propose, RequestReidentification, Supervisor, SupervisorState, Swap
from sim.config import DriveConfig, PlantConfig, SensorConfig, TimingConfig

__all__ = ["run_layers", "QUIET_CHUNK_PERIODS"]

_SUPERVISOR_FIELDS = tuple(f.name for f in dataclasses.fields(SupervisorState))

#: the most supervisor periods run in one compiled call while nothing happens
QUIET_CHUNK_PERIODS = 32

#: the signal a stuck sensor holds, per sensor of reflective.faults
_STUCK_SIGNAL = {"w1": "w1_meas_rad_s", "w2": "w2_meas_rad_s", "T_mot": "T_mot_est_Nm"}


def _last_levels(sig: dict | None) -> tuple[float, float]:
    """(w1, T_driver) at the end of a period: the levels a retuned monitor's filters start at."""
    if sig is None:
        return 0.0, 0.0
    return float(np.nan_to_num(sig["w1_meas_rad_s"][-1])), float(np.nan_to_num(sig["T_driver_Nm"][-1]))


def _same_counters(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[c], b[c]) for c in a)


def _same_fields(a, b) -> bool:
    """Two supervisor states hold the same objects in every field (``replace`` with values that
    did not change makes a new state of the same fields: nothing was decided)."""
    return a is b or all(getattr(a, f) is getattr(b, f) for f in _SUPERVISOR_FIELDS)


class _Drive:
    """The working state of one drive of :func:`run_layers` and its steps (mutated in place)."""

    def __init__(self, plant, sensors, timing, drive, initial, supervisor, monitor, injections, period_ticks, seed,
                 enabled, plant_changes, cognitive, progress, start, quiet_chunks=True):  # fmt: skip
        self.timing, self.ts, self.period_ticks = timing, timing.sample_time_s, period_ticks
        self.quiet_chunks, self.n_quiet, self.chunk = quiet_chunks, 0, 2
        self.cognitive, self.progress = cognitive, progress
        ts = self.ts
        if start is None:
            self.supervisor = supervisor
            self.supervisor_state = supervisor.initial(initial, enabled)
            self.tick0, self.monitor, self.monitor_now = 0, monitor, monitor
            self.monitor_state = monitor_init(monitor)
            self.f0_of = {initial.id: monitor.f0_hz}
            self.job, self.widened, self.recentre, pending = None, False, None, []
            self.cognitive_state = cognitive.initial_state() if cognitive is not None else None
        else:
            self.supervisor, self.supervisor_state, self.tick0 = start.supervisor, start.supervisor_state, start.tick
            self.monitor, self.monitor_now = start.monitor, start.monitor_now
            self.monitor_state = monitor_restart(start.monitor_state, 0.0, 0.0)  # a drive starts at rest, like a fresh monitor
            self.f0_of, self.job, self.widened, self.recentre = dict(start.f0_of), start.job, start.widened, start.recentre
            pending = list(start.pending)
            self.cognitive_state = start.cognitive
            if self.cognitive_state is None and cognitive is not None:
                self.cognitive_state = cognitive.initial_state()
            sup = self.supervisor_state
            if cognitive is not None and self.job is None and not pending and sup.mode in (Mode.NOMINAL, Mode.DEGRADED) \
                    and sup.active.id != "off" and not drift_baseline_learnt(self.monitor_state):  # fmt: skip
                # the last drive ended before the drift check had learnt the active set's
                # baseline (a set switched in near its end): learnt now, it would take whatever
                # drive train the vehicle comes back with (a life ages it between drives; a
                # damper that tore meanwhile would be learnt as the set's own and never seen),
                # so the model is checked first, with a job from the drive's start
                self.job = Job("the drift check's baseline was not learnt before the last drive ended", self.tick0, self.tick0)
        self.n_log = len(self.supervisor_state.log)  # this drive's transitions are the log's from here
        first = initial
        if start is not None:  # the set in the loop: the active one, or the one a cross-fade was fading in
            sup = self.supervisor_state  # (a cross-fade is complete when the drive starts)
            first = sup.candidate if sup.mode == Mode.CROSSFADE and sup.candidate is not None else sup.active
        self.loop = lp.make_closed_loop(plant, sensors, timing, drive, first, seed=seed,
                                        observer_delay_samples=initial.observer.delay_samples)  # fmt: skip
        self.state = lp.initial_state(self.loop)
        if start is None and not enabled:
            self.loop, self.state = lp.swap_parameters(self.loop, self.state, self.supervisor_state.active)
        self.dynamic = self.supervisor.dynamic if self.supervisor.analysis is not None else True  # for the jobs' analyses
        # proposals on the supervisor's clock: injections at the drive's times, jobs' results
        injected = [Proposal(self.tick0 + int(round(j.time_s / ts)), i, j.candidate) for i, j in enumerate(injections)
                    if j.candidate is not None]  # fmt: skip
        self.props = sorted(injected + pending, key=lambda p: (p.tick, p.order))
        self.n_injections = len(injections)
        self.faults = sorted((int(round(j.time_s / ts)), int(round((j.time_s + j.duration_s) / ts)), j.fault, j.value)
                             for j in injections if j.fault is not None)  # fmt: skip
        self.changes = sorted(((int(round(t / ts)), i, p) for i, (t, p) in enumerate(plant_changes)), key=lambda x: x[:2])
        self.faults_on: dict[str, tuple[int, int]] = {}
        self.parts: dict[str, list] = {k: [] for k in OCM_RECORD}
        self.active_ids, self.reid, self.jobs = [], [], []
        # the window of a job recording it (a job carried over records again from the drive's start)
        self.window: dict[str, list] = {n: [] for n in WINDOW_SIGNALS} if self.job is not None else {}
        self.shadow: Shadow | None = None
        self.last_sig = None

    # --- before the period ----------------------------------------------------------------

    def apply_plant_changes(self, k: int) -> None:
        """The simulated truth from the first period boundary at or after a change's time."""
        while self.changes and self.changes[0][0] <= k:
            self.loop = lp.set_plant(self.loop, self.changes.pop(0)[2], self.timing)

    def apply_faults(self, k: int) -> None:
        """Faults start and end at the period boundary; a stuck sensor holds its last value."""
        for a, b, name, value in self.faults:
            sensor, kind = FAULTS[name]
            if a <= k < b and name not in self.faults_on:
                v = value
                if kind == "stuck" and self.last_sig is not None:
                    v = float(self.last_sig[_STUCK_SIGNAL[sensor]][-1])
                    v = v if math.isfinite(v) else 0.0
                self.loop = lp.inject_sensor_fault(self.loop, sensor, kind, v)
                self.faults_on[name] = (a, b)
            elif name in self.faults_on and k >= b and self.faults_on[name] == (a, b):
                self.loop = lp.inject_sensor_fault(self.loop, sensor, None)
                del self.faults_on[name]

    def take_proposals(self, k: int) -> None:
        """The proposals due now go to the supervisor; a candidate for a moved mode widens the
        monitor's band to hold both modes."""
        while self.props and self.props[0].tick <= self.tick0 + k:
            p = self.props.pop(0)
            cand, jr = p.candidate, p.result
            if jr is not None and jr.analysis is not None:  # validate with the model the job identified
                self.supervisor = Supervisor(self.supervisor.cfg, jr.analysis, self.dynamic)
                self.f0_of[cand.id] = jr.f0_hz
            self.supervisor_state, _ = self.supervisor.handle(self.supervisor_state, Propose(self.tick0 + k, cand))
            f_c = self.f0_of.get(cand.id, math.nan)
            sup = self.supervisor_state
            if sup.mode == Mode.CANDIDATE_VALIDATION and sup.candidate_raw.id == cand.id and f_c == f_c and \
                    abs(f_c / self.monitor_now.f0_hz - 1.0) > 0.05:  # fmt: skip
                # the candidate is for a moved mode: watch a band holding both, from now on, so
                # that the rollback compares the sets' oscillation in the same band
                lo, hi = min(f_c, self.monitor_now.f0_hz), max(f_c, self.monitor_now.f0_hz)
                self.monitor_now = dataclasses.replace(self.monitor_now, f0_hz=math.sqrt(lo * hi),
                                                band_ratio=self.monitor.band_ratio * math.sqrt(hi / lo))  # fmt: skip
                self.monitor_state = monitor_retune(self.monitor_now, self.monitor_state, *_last_levels(self.last_sig))
                self.widened = True

    # --- the period -----------------------------------------------------------------------

    def advance(self, m: int) -> dict[str, np.ndarray]:
        """The compiled loop over ``m`` ticks; the period's signals of the vehicle."""
        self.state, rec = lp.advance(self.loop, self.state, m, record=OCM_RECORD)
        sig = {name: rec[name][:, 0] for name in OCM_RECORD}  # fresh arrays of this call, one vehicle
        for name in OCM_RECORD:
            self.parts[name].append(sig[name])
        self.last_sig = sig
        if self.progress is not None:
            self.progress(m)
        return sig

    # --- after the period -----------------------------------------------------------------

    def cognitive_step(self, sig: dict[str, np.ndarray], g: int) -> None:
        """A job recording its window: add the period; when complete, run the job and schedule
        its proposal ``latency_ticks`` later."""
        job, cog = self.job, self.cognitive
        if job is None or job.done >= 0:
            return
        for name in WINDOW_SIGNALS:
            self.window[name].append(sig[name])
        if sum(a.size for a in self.window["w1_meas_rad_s"]) < cog.window_ticks:
            return
        window = {n: np.concatenate(v) for n, v in self.window.items()}
        self.cognitive_state, jr = cog.job(self.cognitive_state, g, window, self.supervisor_state.active)
        job = dataclasses.replace(job, done=g, info=jr.info)
        if jr.candidate is not None:
            at = g + cog.latency_ticks
            self.props.append(Proposal(at, self.n_injections + len(self.jobs), jr.candidate, jr))
            self.props.sort(key=lambda p: (p.tick, p.order))
            job = dataclasses.replace(job, proposed=at, candidate_id=jr.candidate.id)
        self.jobs.append(job)
        self.job = None
        if jr.accept_model:
            self.monitor_state = reset_baseline(self.monitor_state)

    def observe(self, sig: dict[str, np.ndarray]):
        """The monitor's observation of the period; in SHADOW with both observers' w1
        innovations over the band of the monitor's drift check (f0/2 .. 2 f0: the load
        estimate's slow error and the encoder noise left out)."""
        cnt = {name: float(v[0]) for name, v in lp.rt_counters(self.loop, self.state).items()}
        self.monitor_state, obs = monitor_step(self.monitor_now, self.monitor_state, sig, cnt)
        if self.supervisor_state.mode == Mode.SHADOW and self.supervisor_state.candidate is not None:
            if self.shadow is None:
                # the candidate's observer, started from the live one's state at this tick
                # boundary: it replays the periods from here on (this period's signals came
                # before the state it starts from; replaying them set a slow observer off by a
                # period, and a candidate equal to the active set failed its shadow 1.5-fold)
                self.shadow = start_shadow(self.loop, self.state, self.supervisor_state.candidate, self.monitor_state.sos_wide)
            else:
                self.shadow, rms_a, rms_c = shadow_step(self.shadow, self.monitor_state.sos_wide, sig)
                obs = dataclasses.replace(obs, innovation_active=rms_a, innovation_candidate=rms_c)
        else:
            self.shadow = None
        return obs

    def swap(self, act: Swap, g: int) -> None:
        """A swap at this tick boundary (a running cross-fade stopped first); the incoming set of
        a cross-fade starts where its shadow run is; after a switch, rollback or recovery the
        monitor learns its baselines again."""
        ts = self.ts
        if lp.crossfade_running(self.loop, self.state)[0]:
            self.state = lp.abort_crossfade(self.loop, self.state)
        self.loop, self.state = lp.swap_parameters(self.loop, self.state, act.ps, crossfade_s=act.crossfade_ticks * ts)
        if self.shadow is not None and act.crossfade_ticks > 0 and self.shadow.set_id == act.ps.id:
            # the incoming set starts where its shadow run is: its observer has followed the
            # live signals with its own model (the outgoing set's state would start it off)
            rst = self.shadow.state
            n = int(self.loop.ints[lp.I_NRING])
            self.state = lp.start_fading_slot(self.loop, self.state, rst.S[: rt.NRS], rst.R[:n])
        if act.reason.startswith(("switch", "rollback", "recovered")):
            self.monitor_state = reset_baseline(self.monitor_state)
            # the monitor moves to the new set's mode once the set has proved itself
            # (the rollback check compares gains in the band the previous set was judged in)
            f0 = self.f0_of.get(act.ps.id, self.monitor_now.f0_hz)
            c = self.supervisor.cfg
            due = g + c.crossfade_ticks + c.rollback_settle_ticks + c.rollback_window_ticks
            self.recentre = Recentre(act.ps.id, f0, due) if act.reason.startswith("switch") and self.widened else None

    def supervise(self, obs, g: int) -> None:
        """The supervisor's verdict on the period and its actions."""
        self.supervisor_state, actions = self.supervisor.handle(self.supervisor_state, Observe(g, obs))
        for act in actions:
            if isinstance(act, Swap):
                self.swap(act, g)
            elif isinstance(act, RequestReidentification):
                self.reid.append(g)
                # a job still recording starts again where the loop changed under it (its set failed)
                recording = self.job is not None and self.job.done < 0
                if self.cognitive is not None and (self.job is None or (act.restart and recording)) and \
                        not any(p.result is not None for p in self.props):  # fmt: skip
                    if recording:  # (kept in the record of jobs, with why it stopped)
                        self.jobs.append(dataclasses.replace(self.job, info={"outcome": f"window abandoned: {act.reason}"}))
                    self.job = Job(act.reason, g, g)
                    self.window = {n: [] for n in WINDOW_SIGNALS}

    def retune_monitor(self, sig: dict[str, np.ndarray], g: int) -> None:
        """Re-centre the monitor on a new set's mode once it has proved itself; back to the
        active set's band when the candidate is gone (rejected, rolled back, a fault)."""
        base = self.monitor.band_ratio
        if self.recentre is not None and g > self.recentre.tick:
            if self.supervisor_state.active.id == self.recentre.set_id and self.supervisor_state.mode == Mode.NOMINAL:
                self.monitor_now = dataclasses.replace(self.monitor_now, f0_hz=self.recentre.f0_hz, band_ratio=base)
                self.monitor_state = monitor_retune(self.monitor_now, self.monitor_state, *_last_levels(sig))
            self.recentre = None
            self.widened = False
        sup = self.supervisor_state
        if self.widened and self.recentre is None and sup.mode in (Mode.NOMINAL, Mode.DEGRADED, Mode.FALLBACK):
            f0 = self.f0_of.get(sup.active.id, self.monitor.f0_hz)
            self.monitor_now = dataclasses.replace(self.monitor_now, f0_hz=f0, band_ratio=base)
            self.monitor_state = monitor_retune(self.monitor_now, self.monitor_state, *_last_levels(sig))
            self.widened = False

    # --- the drive ------------------------------------------------------------------------

    def next_event(self, k: int) -> int:
        """The first tick after ``k`` (on the drive's clock) at which a drive-train change, a
        fault's start or end, or a proposal is due."""
        ticks = [c[0] for c in self.changes] + [p.tick - self.tick0 for p in self.props]
        ticks += [t for a, b, _, _ in self.faults for t in (a, b)]
        return min((t for t in ticks if t > k), default=math.inf)

    def quiet_periods(self, n_total: int) -> int:
        """Run the quiet periods from here (see the module docstring); the number run (0: this
        period is not known to be quiet, the per-period path runs it)."""
        k, p, sup = self.state.k, self.period_ticks, self.supervisor_state
        if not self.quiet_chunks or sup.mode != Mode.NOMINAL or self.job is not None or self.shadow is not None or \
                self.recentre is not None or self.widened or self.faults_on or self.loop.fmu is not None:  # fmt: skip
            return 0  # (an FMU's state lives in its instance: its loop cannot be run again from a state)
        if sup.rollback_until >= 0:
            return 0
        # whole periods only, and no event at the boundaries inside the chunk; the chunk grows
        # while the periods stay quiet and starts small again after one that was not (what a
        # chunk ran past its first decision is run again)
        K = min(self.chunk, (n_total - k) // p)
        ev = self.next_event(k)
        if ev != math.inf:
            K = min(K, (int(ev) - k - 1) // p + 1)
        if K < 2:
            return 0
        cnt0 = lp.rt_counters(self.loop, self.state)
        end, rec = lp.advance(self.loop, self.state, K * p, record=OCM_RECORD)
        n_ok, at_ok = K, end
        if not _same_counters(cnt0, lp.rt_counters(self.loop, end)):
            # an envelope intervention in the chunk: the monitor must see the counters of the
            # periods from it on; the periods before it (found by bisection, each step run on
            # from the last state known to have the start's counters) have the start's
            lo, hi, at_ok = 0, K, self.state
            while hi - lo > 1:
                mid = (lo + hi) // 2
                s_mid = lp.advance(self.loop, at_ok, (mid - lo) * p)[0]
                if _same_counters(cnt0, lp.rt_counters(self.loop, s_mid)):
                    lo, at_ok = mid, s_mid
                else:
                    hi = mid
            n_ok = lo
        cnt = {name: float(v[0]) for name, v in cnt0.items()}
        cols = {name: rec[name][:, 0] for name in OCM_RECORD}
        done = 0
        # the monitor over the chunk's periods in one compiled call (the same bits as monitor_step
        # period by period)
        outs, Xs, Zs = monitor_periods(self.monitor_now, self.monitor_state, cols, cnt, p, n_ok) if n_ok else (None,) * 3
        active = self.supervisor_state.active.id
        # the periods the supervisor takes without deciding (its own reading of its rules), then
        # the rest one by one until the first decision
        if n_ok:
            ticks = self.tick0 + k + (np.arange(n_ok, dtype=np.int64) + 1) * p
            done = self.supervisor.quiet_run(self.supervisor_state, ticks, *observation_flags(outs[:n_ok]))
            self.active_ids.extend([active] * done)
            if self.progress is not None:
                for _ in range(done):
                    self.progress(p)
        for j in range(done, n_ok):
            g = self.tick0 + k + (j + 1) * p
            new, actions = self.supervisor.handle(self.supervisor_state, Observe(g, observation(outs[j])))
            if actions or not _same_fields(new, self.supervisor_state):
                break  # the supervisor decides something here: the per-period path runs this period
            self.active_ids.append(active)
            done += 1
            if self.progress is not None:
                self.progress(p)
        if done:
            self.monitor_state = dataclasses.replace(self.monitor_state, x=Xs[done - 1].copy(), z=Zs[done - 1].copy())
            self.last_sig = {name: v[(done - 1) * p : done * p] for name, v in cols.items()}
        self.chunk = min(2 * self.chunk, QUIET_CHUNK_PERIODS) if done == K else 2
        if done == 0:
            return 0
        for name, v in cols.items():
            self.parts[name].append(v[: done * p].copy())
        self.state = at_ok if done == n_ok else lp.advance(self.loop, self.state, done * p)[0]
        self.n_quiet += done
        return done

    def run(self) -> SupervisedRun:
        n_total = self.loop.n_ticks
        while self.state.k < n_total:
            k = self.state.k
            self.apply_plant_changes(k)
            self.apply_faults(k)
            self.take_proposals(k)
            if self.quiet_periods(n_total):
                continue
            sig = self.advance(min(self.period_ticks, n_total - k))
            g = self.tick0 + self.state.k  # the supervisor's clock
            self.cognitive_step(sig, g)
            obs = self.observe(sig)
            self.supervise(obs, g)
            self.retune_monitor(sig, g)
            self.active_ids.append(self.supervisor_state.active.id)
        return self.result()

    def result(self) -> SupervisedRun:
        signals = {name: np.concatenate(v) for name, v in self.parts.items()}
        t = np.arange(signals["T_ref_Nm"].size) * self.ts
        cnt = {name: float(v[0]) for name, v in lp.rt_counters(self.loop, self.state).items()}
        sup = self.supervisor_state
        end = LayersState(self.supervisor, sup, self.monitor, self.monitor_now, self.monitor_state, self.f0_of,
                          tuple(self.props), self.job, self.widened, self.recentre, self.tick0 + self.state.k,
                          self.cognitive_state)  # fmt: skip
        jobs = tuple(self.jobs) + ((self.job,) if self.job is not None else ())
        return SupervisedRun(sup.log[self.n_log :], signals, t, sup.mode, tuple(self.active_ids), self.period_ticks, cnt,
                             sup.rejected, sup.validated, tuple(self.reid), tuple((f[2], f[0], f[1]) for f in self.faults),
                             sup.ignored, jobs, end, self.n_quiet)  # fmt: skip


def run_layers(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    initial: ParameterSet,
    supervisor: Supervisor,
    monitor: MonitorConfig,
    injections=(),
    *,
    period_ticks: int = 10,
    seed: int = 0,
    enabled: bool = True,
    plant_changes=(),
    cognitive: CognitiveLayer | None = None,
    progress=None,
    start: LayersState | None = None,
    quiet_chunks: bool = True,
) -> SupervisedRun:
    """The three layers on one clock over ``drive``.

    The compiled loop runs ``period_ticks`` at a time; then the monitor and the supervisor see
    the period, and the supervisor's actions become swaps at the tick boundary (a running
    cross-fade is stopped first for a fallback). In SHADOW the candidate's observer is replayed
    per tick on the period's live signals, from the live observer's state, and its innovation
    compared with the active one's.

    Parameters
    ----------
    plant, sensors, timing, drive
        The simulated truth, its sensors, the clock and the drive.
    initial
        The set the drive starts with (designed and validated offline).
    supervisor, monitor
        The supervisor (its configuration and gate analysis) and the monitor's configuration.
    injections
        :class:`ocm.layers.records.Injection`: faults and candidates at given times.
    period_ticks
        The supervisor's period.
    seed
        The sensors' noise seed.
    enabled
        False: the supervisor starts OFF (damping off).
    plant_changes
        (time_s, PlantConfig) pairs: the simulated truth from the first period boundary at or
        after then (a drift; the controller is not told).
    cognitive
        A :class:`ocm.layers.cognitive.CognitiveLayer` that answers re-identification requests
        with candidates (None: none, the ``fixed`` mode).
    progress
        A callable taking the number of ticks advanced (a tqdm bar's ``update``).
    start
        The layers as the vehicle's last drive left them (the ``end`` of its run): the drive
        starts at rest with the active set of then (``initial``, ``supervisor`` and ``monitor``
        are not used), and the supervisor's ticks continue from ``start.tick`` (the run's
        transitions and jobs are on that clock).
    quiet_chunks
        Run quiet periods several in one compiled call (see the module docstring); False: every
        period on its own (the specification; the same result).

    Returns
    -------
    SupervisedRun
    """
    if period_ticks < 1:
        raise ValueError(f"period_ticks must be >= 1, got {period_ticks}")
    return _Drive(plant, sensors, timing, drive, initial, supervisor, monitor, injections, period_ticks, seed, enabled,
                  plant_changes, cognitive, progress, start, quiet_chunks).run()  # fmt: skip
