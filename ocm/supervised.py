"""The reflective layer in the loop: the supervisor and its monitor every M ticks of the
compiled closed loop, its actions applied as parameter swaps at tick boundaries, candidates
and faults injected at given times; and the analysis the validation gate asks for, from the
identified model (the linearised loop of :mod:`cognitive.linear`, manoeuvres on the nonlinear
model with backlash).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from cognitive import design as ds
from cognitive import linear as lin
from controller import rt
from controller.params import ParameterSet
from ocm import loop as lp
from reflective.gate import Candidate, LoopAnalysis, ManoeuvreResult
from reflective.monitor import MonitorConfig, innovation_rms, monitor_init, monitor_step, reset_baseline
from reflective.supervisor import Mode, Observe, Propose, RequestReidentification, Supervisor, Swap
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig

__all__ = ["ModelAnalysis", "Injection", "SupervisedRun", "run_supervised", "FAULTS", "FAULT_KINDS"]


class ModelAnalysis:
    """The gate's numbers for a set on the identified model: ``nominal`` (two-mass, its
    backlash) and its uncertainty corners for the linear checks; the standard manoeuvres
    (tip-in, tip-out, a zero crossing) on ``plant`` (the nonlinear model with backlash, the
    identified one) with ``sensors`` and ``timing``, with and without the set."""

    def __init__(self, nominal: ds.NominalPlant, plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig,
                 spread: float = 0.3):  # fmt: skip
        self.nominal, self.plant, self.sensors, self.timing = nominal, plant, sensors, timing
        self.plants = {"nominal": nominal} | {f"corner{i}": q for i, q in enumerate(ds.uncertainty_corners(nominal, spread))}
        self._uncontrolled: dict[str, float] = {}

    def loop(self, ps: ParameterSet) -> LoopAnalysis:
        out = {}
        for name, p in self.plants.items():
            ol = lin.open_loop(p.linear(ps.sample_time_s), ps)
            z = np.linalg.eigvals(lin.closed_loop_matrix(ol, ps.controller))
            mm = float(np.min(np.abs(1.0 - lin.open_loop_transfer(ol, ps))))
            out[name] = (lin.stability_radius(z), mm)
        return LoopAnalysis(lin.observer_spectral_radius(ps), out)

    @staticmethod
    def drives() -> dict[str, DriveConfig]:
        return {
            "tip_in": DriveConfig(duration_s=1.5, driver=StepsProfile(points=[(0.0, 0.0), (0.2, 80.0)], ramp_s=0.04)),
            "tip_out": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 80.0), (1.2, 0.0)], ramp_s=0.04)),
            "zero_crossing": DriveConfig(duration_s=2.5, driver=StepsProfile(points=[(0.0, 40.0), (1.2, -30.0)], ramp_s=0.04)),
        }

    def manoeuvres(self, ps: ParameterSet) -> dict[str, ManoeuvreResult]:
        out = {}
        for name, drive in self.drives().items():
            peaks = []
            for c in (None, ps):
                if c is None and name in self._uncontrolled:
                    peaks.append(self._uncontrolled[name])
                    continue
                loop = lp.make_closed_loop(self.plant, self.sensors, self.timing, drive, c, seed=0,
                                           observer_delay_samples=ps.observer.delay_samples)  # fmt: skip
                res = lp.simulate(loop, record=("T_gear_Nm", "T_ctrl_Nm"))
                Tg = res.signals["T_gear_Nm"][:, 0]
                peaks.append(float(np.max(np.abs(Tg))) if np.all(np.isfinite(Tg)) else math.inf)
                if c is None:
                    self._uncontrolled[name] = peaks[-1]
                else:
                    Tc = res.signals["T_ctrl_Nm"][:, 0]
                    finite = bool(np.all(np.isfinite(Tg)) and np.all(np.isfinite(Tc)))
                    tmax = float(np.max(np.abs(Tc))) if finite else math.inf
            out[name] = ManoeuvreResult(finite, peaks[1] / max(peaks[0], 1e-9), tmax)
        return out


#: faults that can be injected: name -> (sensor, kind of sim.sensors.FAULT_CODES, value rule)
FAULTS = {
    "w2_lost": ("w2", "lost"),
    "w2_stuck": ("w2", "stuck"),
    "w2_nan": ("w2", "nan"),
    "w1_stuck": ("w1", "stuck"),
    "w1_nan": ("w1", "nan"),
    "w1_glitch": ("w1", "offset"),
    "T_mot_nan": ("T_mot", "nan"),
    "T_mot_stuck": ("T_mot", "stuck"),
}
FAULT_KINDS = tuple(FAULTS)


@dataclass(frozen=True)
class Injection:
    """At ``time_s``: a candidate proposed to the supervisor, or a fault of :data:`FAULT_KINDS`
    for ``duration_s`` (``value``: the offset of ``w1_glitch``; a stuck sensor holds its last
    measured value)."""

    time_s: float
    candidate: Candidate | None = None
    fault: str | None = None
    duration_s: float = 0.5
    value: float = 500.0

    def __post_init__(self):
        if (self.candidate is None) == (self.fault is None):
            raise ValueError("an injection is a candidate or a fault, exactly one of them")
        if self.fault is not None and self.fault not in FAULTS:
            raise ValueError(f"fault must be one of {list(FAULTS)}, got {self.fault!r}")
        if not (self.time_s >= 0.0 and self.duration_s > 0.0):
            raise ValueError(f"need time_s >= 0 and duration_s > 0, got {self.time_s}, {self.duration_s}")


@dataclass(frozen=True)
class SupervisedRun:
    transitions: tuple
    signals: dict[str, np.ndarray]
    t_s: np.ndarray
    final_mode: Mode
    active_ids: tuple[str, ...]  # per period
    period_ticks: int
    counters: dict[str, float]
    rejected: frozenset[str]
    validated: frozenset[str]
    reidentification_requests: tuple[int, ...] = field(default_factory=tuple)
    faults: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)  # (name, first tick, end tick)
    ignored: tuple[tuple[int, str, str], ...] = field(default_factory=tuple)  # proposals not taken: (tick, id, why)


RECORD = ("T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm", "w1_rad_s",
          "w2_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "w1_meas_rad_s")  # fmt: skip
_RT_IN = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_driver_Nm")


def run_supervised(
    plant: PlantConfig,
    sensors: SensorConfig,
    timing: TimingConfig,
    drive: DriveConfig,
    initial: ParameterSet,
    supervisor: Supervisor,
    monitor: MonitorConfig,
    injections: tuple[Injection, ...] = (),
    period_ticks: int = 10,
    seed: int = 0,
    enabled: bool = True,
) -> SupervisedRun:
    """The drive on the compiled loop with the supervisor every ``period_ticks``: its actions
    become swaps at the tick boundary (a running cross-fade is stopped first for a fallback),
    the monitor's observation and, in SHADOW, the innovations of the active and the candidate
    observers (both replayed per tick on the period's live signals) are its input."""
    if period_ticks < 1:
        raise ValueError(f"period_ticks must be >= 1, got {period_ticks}")
    ts = timing.sample_time_s
    loop = lp.make_closed_loop(plant, sensors, timing, drive, initial, seed=seed,
                               observer_delay_samples=initial.observer.delay_samples)  # fmt: skip
    state = lp.initial_state(loop)
    sst = supervisor.initial(initial, enabled)
    if not enabled:
        loop, state = lp.swap_parameters(loop, state, sst.active)
    mst = monitor_init(monitor)
    props = sorted((int(round(j.time_s / ts)), i, j.candidate) for i, j in enumerate(injections) if j.candidate is not None)
    faults = sorted((int(round(j.time_s / ts)), int(round((j.time_s + j.duration_s) / ts)), j.fault, j.value)
                    for j in injections if j.fault is not None)  # fmt: skip
    parts: dict[str, list] = {k: [] for k in RECORD}
    active_ids, reid = [], []
    shadow = None  # (layer_active, state_active, layer_candidate, state_candidate)
    on: dict[str, tuple[int, int]] = {}
    last_sig = None
    n_total = loop.n_ticks
    while state.k < n_total:
        k = state.k
        # faults start and end at the period boundary
        for a, b, name, value in faults:
            sensor, kind = FAULTS[name]
            if a <= k < b and name not in on:
                v = value
                if kind == "stuck" and last_sig is not None:
                    v = float({"w1": last_sig["w1_meas_rad_s"], "w2": last_sig["w2_meas_rad_s"],
                               "T_mot": last_sig["T_mot_est_Nm"]}[sensor][-1])  # fmt: skip
                    v = v if math.isfinite(v) else 0.0
                loop = lp.inject_sensor_fault(loop, sensor, kind, v)
                on[name] = (a, b)
            elif name in on and k >= b and on[name] == (a, b):
                loop = lp.inject_sensor_fault(loop, sensor, None)
                del on[name]
        while props and props[0][0] <= k:
            _, _, cand = props.pop(0)
            sst, _ = supervisor.handle(sst, Propose(k, cand))
        m = min(period_ticks, n_total - k)
        state, rec = lp.advance(loop, state, m, record=RECORD)
        sig = {name: rec[name][:, 0].copy() for name in RECORD}
        for name in RECORD:
            parts[name].append(sig[name])
        last_sig = sig
        cnt = {name: float(v[0]) for name, v in lp.rt_counters(loop, state).items()}
        mst, obs = monitor_step(monitor, mst, sig, cnt)
        if sst.mode == Mode.SHADOW and sst.candidate is not None:
            if shadow is None:
                la, lc = rt.make_realtime(sst.active), rt.make_realtime(sst.candidate)
                shadow = (la, rt.initial_rt_state(la), lc, rt.initial_rt_state(lc))
            la, sa, lc, sc = shadow
            U = np.column_stack([sig[c] for c in _RT_IN])
            obs = dataclasses.replace(obs, innovation_active=innovation_rms(la, sa, U),
                                      innovation_candidate=innovation_rms(lc, sc, U))  # fmt: skip
        else:
            shadow = None
        sst, actions = supervisor.handle(sst, Observe(state.k, obs))
        for act in actions:
            if isinstance(act, Swap):
                if lp.crossfade_running(loop, state)[0]:
                    state = lp.abort_crossfade(loop, state)
                loop, state = lp.swap_parameters(loop, state, act.ps, crossfade_s=act.crossfade_ticks * ts)
                if act.reason.startswith(("switch", "rollback", "recovered")):
                    mst = reset_baseline(mst)
            elif isinstance(act, RequestReidentification):
                reid.append(state.k)
        active_ids.append(sst.active.id)
    signals = {name: np.concatenate(v) for name, v in parts.items()}
    t = np.arange(signals["T_ref_Nm"].size) * ts
    cnt = {name: float(v[0]) for name, v in lp.rt_counters(loop, state).items()}
    return SupervisedRun(sst.log, signals, t, sst.mode, tuple(active_ids), period_ticks, cnt, sst.rejected,
                         sst.validated, tuple(reid), tuple((f[2], f[0], f[1]) for f in faults), sst.ignored)  # fmt: skip
