"""The fault kinds: one table that the monitor (its fault bits), the supervisor (the set it falls
back to), the config's fault injections (:data:`ocm.config.FaultKind`) and the simulator's
sensor faults (:data:`ocm.layers.records.FAULTS`) all derive from, so that a name cannot drift.

Two tables, one for each side of the loop:

- :data:`DETECTED`: what the monitor reports. ``fallback`` is where the supervisor goes:
  ``"off"`` when an input of the observer is wrong (no parameter set can damp on a wrong
  observer input, so damping goes off), ``"last_good"`` when the inputs are fine and the set in
  the loop is what failed (then the last set that proved itself, if
  :attr:`reflective.supervisor.SupervisorConfig.fallback_to_last_good` and it is another set
  than the failing one; else off: falling back to the set that failed changes nothing, and
  with a diverged observer state it kept the envelope saturated for 1.2 s and raised the shaft
  torque 2.5-fold on the fault matrix's w1 glitch). ``blames_set``: the fault says the set
  itself cannot run on this drive train (not a passing glitch), so the supervisor rejects it
  and does not return to it.
- :data:`INJECTABLE`: the sensor faults a scenario can inject, each with the sensor and the kind
  of :data:`sim.sensors.FAULT_CODES` that makes it, and the detected fault it must raise.

When several faults are seen at once, the strictest fallback wins (off before last good).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["DetectedFault", "InjectableFault", "DETECTED", "INJECTABLE", "FAULT_NAMES", "INJECTABLE_NAMES", "SET_FAULTS",
           "detected", "fallback_of", "blames_set", "bit"]  # fmt: skip

Fallback = Literal["off", "last_good"]


@dataclass(frozen=True)
class DetectedFault:
    """A fault the monitor detects: its ``name`` (as in the events and the supervisor's log),
    the input it ``concerns``, the ``fallback`` it asks for, and what the monitor checks."""

    name: str
    concerns: str
    fallback: Fallback
    check: str
    blames_set: bool = False


@dataclass(frozen=True)
class InjectableFault:
    """A sensor fault a scenario can inject (``[[scenario.faults]] kind``): the ``sensor`` and
    the ``kind`` of :data:`sim.sensors.FAULT_CODES` that make it, and the :data:`DETECTED`
    fault it must raise (``detected_as``)."""

    name: str
    sensor: Literal["w1", "w2", "T_mot"]
    kind: Literal["stuck", "nan", "lost", "offset"]
    detected_as: str


#: the faults the monitor detects, in the order of their bits in the monitor kernel's output
DETECTED: tuple[DetectedFault, ...] = (
    DetectedFault("nonfinite_input", "w1, T_mot, or a w2 marked valid", "off",
                  "a non-finite value, or a bad input counted by the real-time layer"),
    DetectedFault("w2_lost", "w2", "off", "the CAN wheel speed invalid for w2_lost_ticks while the motor turns"),
    DetectedFault("w2_stuck", "w2", "off", "w2 held exactly while w1 slips away from it"),
    DetectedFault("w1_stuck", "w1", "off", "w1 held exactly while w2 or the net torque on J1 says it moves"),
    DetectedFault("T_mot_stuck", "T_mot", "off", "the T_mot estimate held while the torque reference is far from it"),
    DetectedFault("observer_divergence", "the parameter set (observer and controller)", "last_good",
                  "the estimated gear torque non-finite or beyond max_gear_torque_Nm, or an observer restart"),
    DetectedFault("set_unstable", "the parameter set (the loop it closes on this drive train)", "last_good",
                  "the envelope saturated in more than unstable_share of the ticks (smoothed over the longer of "
                  "unstable_tau_s and unstable_mode_periods of the first mode) with the driver's excitation gone "
                  "and the oscillation kept at its peak: the loop oscillates by itself, which a set that damps "
                  "does not (at its limit it takes the oscillation down); or the observer diverging after the "
                  "envelope saturated for a while", blames_set=True),
    DetectedFault("oscillation_growth", "the parameter set (the loop it closes on this drive train)", "last_good",
                  "w1's oscillation energy in the mode's band up by growth_db or more in each of growth_windows "
                  "successive windows (a mode period or a supervisor period, the longer) while the driver's "
                  "excitation there did not grow: the loop pumps the mode (a damping ratio below about -0.18; a "
                  "bump's response or a resonant build-up grows less in the second window)", blames_set=True),
)  # fmt: skip

#: the faults that blame the set in the loop (no sensor fault can make them: a scenario makes
#: them with a set that does not suit its drive train)
SET_FAULTS: tuple[str, ...] = tuple(f.name for f in DETECTED if f.blames_set)

#: the sensor faults a scenario can inject
INJECTABLE: tuple[InjectableFault, ...] = (
    InjectableFault("w2_lost", "w2", "lost", "w2_lost"),
    InjectableFault("w2_stuck", "w2", "stuck", "w2_stuck"),
    InjectableFault("w2_nan", "w2", "nan", "nonfinite_input"),
    InjectableFault("w1_stuck", "w1", "stuck", "w1_stuck"),
    InjectableFault("w1_nan", "w1", "nan", "nonfinite_input"),
    InjectableFault("w1_glitch", "w1", "offset", "observer_divergence"),
    InjectableFault("T_mot_nan", "T_mot", "nan", "nonfinite_input"),
    InjectableFault("T_mot_stuck", "T_mot", "stuck", "T_mot_stuck"),
)

FAULT_NAMES: tuple[str, ...] = tuple(f.name for f in DETECTED)
INJECTABLE_NAMES: tuple[str, ...] = tuple(f.name for f in INJECTABLE)
_BY_NAME = {f.name: f for f in DETECTED}

if len(set(FAULT_NAMES)) != len(FAULT_NAMES) or len(set(INJECTABLE_NAMES)) != len(INJECTABLE_NAMES):
    raise RuntimeError("fault names must be unique")  # pragma: no cover - a programming error
if not all(f.detected_as in _BY_NAME and not _BY_NAME[f.detected_as].blames_set for f in INJECTABLE):
    raise RuntimeError("every injectable fault must name a detected one that is no set's fault")  # pragma: no cover


def detected(name: str) -> DetectedFault:
    """The :data:`DETECTED` row of ``name``; a ValueError names the known faults."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown fault {name!r}; the monitor detects {list(FAULT_NAMES)}") from None


def bit(name: str) -> int:
    """The bit of ``name`` in the monitor kernel's fault mask."""
    return 1 << FAULT_NAMES.index(detected(name).name)


def fallback_of(faults) -> Fallback:
    """The fallback that a set of detected faults asks for: ``"off"`` if any of them asks for
    it, else ``"last_good"``."""
    return "off" if any(detected(n).fallback == "off" for n in faults) else "last_good"


def blames_set(faults) -> bool:
    """Whether any of a set of detected faults blames the set in the loop (:data:`SET_FAULTS`)."""
    return any(detected(n).blames_set for n in faults)
