"""The records the layers exchange: injections into a drive, a cognitive job and its result,
what a drive of the OCM returns (:class:`SupervisedRun`) and what carries over to the
vehicle's next drive (:class:`LayersState`). All frozen values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from controller.params import ParameterSet
from ocm.store.columns import TIMESERIES_COLUMNS
from reflective.faults import INJECTABLE
from reflective.gate import Analysis, Candidate
from reflective.monitor import MonitorConfig, MonitorState
from reflective.supervisor import Mode, Supervisor, SupervisorState

__all__ = ["FAULTS", "FAULT_KINDS", "Injection", "JobResult", "Job", "Proposal", "Recentre", "LayersState",
           "SupervisedRun"]  # fmt: skip

#: faults that can be injected: name -> (sensor, kind of sim.sensors.FAULT_CODES), from the table
#: of fault kinds (reflective.faults.INJECTABLE)
FAULTS = {f.name: (f.sensor, f.kind) for f in INJECTABLE}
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
class JobResult:
    """What a cognitive job returns: a candidate (None: nothing to propose, ``info`` says why),
    the analysis the gate should validate it with (the identified model), the first mode the
    monitor should watch with the candidate active, and the job's record for the report."""

    candidate: Candidate | None
    analysis: Analysis | None = None
    f0_hz: float = math.nan
    info: dict = field(default_factory=dict)
    parameter_set: ParameterSet | None = None
    report: object = None
    accept_model: bool = False  # nothing to propose, the model is known: the monitor learns its baselines again


@dataclass(frozen=True)
class Job:
    """One cognitive job as it went: requested, window recorded from ``start`` to ``done``,
    proposed at ``proposed`` (-1: nothing proposed)."""

    reason: str
    requested: int
    start: int
    done: int = -1
    proposed: int = -1
    candidate_id: str = ""
    info: dict = field(default_factory=dict)


class Proposal(NamedTuple):
    """A candidate due for the supervisor at ``tick`` (its clock); ``order`` breaks ties (the
    injections first, in their order, then the jobs'); ``result``: the job's (None: injected)."""

    tick: int
    order: int
    candidate: Candidate
    result: JobResult | None = None


class Recentre(NamedTuple):
    """Re-centre the monitor on the first mode ``f0_hz`` of the set ``set_id`` after ``tick``
    (once the set has proved itself through its rollback window)."""

    set_id: str
    f0_hz: float
    tick: int


@dataclass(frozen=True)
class LayersState:
    """What carries over from one drive of a vehicle to its next (the epochs of a life): the
    supervisor (with the analysis of the last job) and its state, the monitor's configuration
    and state (baselines kept; its filters restart with the drive), the first modes of the
    sets, proposals scheduled, a cognitive job waiting for its window (it records again from
    the next drive's start) and the cognitive layer's own state, the monitor's band state, and
    the ticks driven so far (the supervisor's clock runs on over the life)."""

    supervisor: Supervisor
    supervisor_state: SupervisorState
    monitor: MonitorConfig  # the base configuration (the active set's band)
    monitor_now: MonitorConfig  # as it is (a band widened for a candidate)
    monitor_state: MonitorState
    f0_of: dict  # set id -> the first mode the monitor watches with the set active
    pending: tuple[Proposal, ...] = ()
    job: Job | None = None
    widened: bool = False
    recentre: Recentre | None = None
    tick: int = 0
    cognitive: object = None  # the cognitive layer's state (its initial_state() and job() values)


@dataclass(frozen=True)
class SupervisedRun:
    """A drive of the OCM: the supervisor's transitions, the recorded signals
    (:data:`ocm.store.columns.OCM_RECORD`) and their time axis, the final mode, the active set
    per supervisor period, the envelope counters, the sets rejected and validated, the
    re-identification requests (ticks), the faults injected (name, first tick, end tick), the
    proposals not taken (tick, id, why), the cognitive jobs, where the vehicle's next drive
    starts (``end``), and how many of its periods ran in quiet chunks (``quiet_periods``)."""

    transitions: tuple
    signals: dict[str, np.ndarray]
    t_s: np.ndarray
    final_mode: Mode
    active_ids: tuple[str, ...]
    period_ticks: int
    counters: dict[str, float]
    rejected: frozenset[str]
    validated: frozenset[str]
    reidentification_requests: tuple[int, ...] = field(default_factory=tuple)
    faults: tuple[tuple[str, int, int], ...] = field(default_factory=tuple)
    ignored: tuple[tuple[int, str, str], ...] = field(default_factory=tuple)
    jobs: tuple[Job, ...] = field(default_factory=tuple)
    end: LayersState | None = None
    quiet_periods: int = 0

    def columns(self) -> dict[str, np.ndarray]:
        """The drive as the results folder's time series holds it (:data:`TIMESERIES_COLUMNS`)."""
        return {"t_s": self.t_s} | {c: self.signals[c] for c in TIMESERIES_COLUMNS[1:]}
