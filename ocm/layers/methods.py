"""Design methods by name: how the OCM designs a parameter set for a model.

A design method is a callable ``f(nominal, sample_time_s, delay_samples, envelope)`` that
returns a :class:`cognitive.design.DesignResult`. Where the wheel speed arrives in frames every
P > 1 ticks, :func:`design_method` binds P to ``convex`` (its observer then corrects at the
frames' arrivals, with gains matched to the period); the other methods, plug-ins included,
design for a fresh value every tick (their observer corrects every tick with the value held). The built-in ones are :data:`BUILTIN_METHODS`;
:func:`design_method` resolves a name, or ``package.module:function`` for a plug-in (which may
return a ``DesignResult`` or the pair ``(ParameterSet, DesignReport)``).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Callable, Mapping

from cognitive import design as ds
from cognitive.pareto import TargetVector, design_multiobjective
from controller.params import Envelope, ParameterSet
from ocm.plugins import PluginError, load_callable

__all__ = ["DesignMethod", "BUILTIN_METHODS", "ParetoDesign", "PluginDesign", "W2Deadband", "design_method", "as_design_result",
           "finish_design", "with_w2_deadband"]

#: (nominal model, sample time, CAN delay, envelope) -> DesignResult
DesignMethod = Callable[[ds.NominalPlant, float, int, Envelope], ds.DesignResult]


def _convex(nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope, frame_period_samples: int = 1) -> ds.DesignResult:
    return ds.design_convex(nominal, ts, N, envelope=envelope, frame_period_samples=frame_period_samples)


def _evolution(nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope) -> ds.DesignResult:
    return ds.design_parameter_set(nominal, ts, N, envelope=envelope)


def _best(nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope) -> ds.DesignResult:
    return ds.design_best(nominal, ts, N, envelope=envelope)


@dataclass(frozen=True)
class ParetoDesign:
    """The design method ``pareto``: convex designs over a grid of modulus margins and reference
    dampings, their objectives, the Pareto front and the design ``target`` picks
    (:func:`cognitive.pareto.design_multiobjective`; the front is in the result's ``pareto``).
    ``objectives``: user objectives, name -> (function, weight)."""

    target: TargetVector = field(default_factory=TargetVector)
    margins: tuple[float, ...] = (0.45, 0.6)
    zeta_refs: tuple[float, ...] = (0.7, 1.4)
    objectives: dict = field(default_factory=dict)

    def __call__(self, nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope) -> ds.DesignResult:
        return design_multiobjective(nominal, ts, N, target=self.target, margins=self.margins, zeta_refs=self.zeta_refs,
                                     envelope=envelope, objectives=self.objectives)  # fmt: skip


#: the built-in design methods by name (``pareto`` with the default target vector)
BUILTIN_METHODS: Mapping[str, DesignMethod] = MappingProxyType(
    {"convex": _convex, "evolution": _evolution, "best": _best, "pareto": ParetoDesign()}
)


def as_design_result(out, method: str) -> ds.DesignResult:
    """What a design method returned as a :class:`cognitive.design.DesignResult`: itself, or the
    pair ``(ParameterSet, DesignReport)`` of a plug-in; anything else is a :class:`PluginError`
    that names the method."""
    if isinstance(out, ds.DesignResult):
        return out
    if isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], ParameterSet):
        return ds.DesignResult(out[0], out[1], method)
    raise PluginError(f"design method {method!r} returned {type(out).__name__}, not a DesignResult or a "
                      "(ParameterSet, DesignReport) pair")  # fmt: skip


@dataclass(frozen=True)
class PluginDesign:
    """A plug-in design method ``package.module:function`` (see :mod:`ocm.plugins`), its result
    made a :class:`cognitive.design.DesignResult`."""

    name: str
    function: Callable

    def __call__(self, nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope) -> ds.DesignResult:
        return as_design_result(self.function(nominal, ts, N, envelope), self.name)


def with_w2_deadband(result: ds.DesignResult, nominal: ds.NominalPlant, quantum_rad_s: float) -> ds.DesignResult:
    """``result``'s set with the deadband of half the wheel speed's quantum on its w2
    correction, as deep as the dead-zone condition allows on ``nominal`` and its corners
    (:func:`cognitive.design.w2_deadband_set`), named anew and reported with it; ``result``
    itself where no depth holds (the reason in ``diagnostics["w2_deadband"]``)."""
    ps = result.parameter_set
    plants = ds.with_corners(nominal)
    db, _ = ds.w2_deadband_set(ps, quantum_rad_s, plants)
    depth = db.observer.w2_deadband_depth
    diag = dict(result.diagnostics or {})
    if depth == 0.0:
        diag["w2_deadband"] = "none: the dead-zone condition holds at no depth tried (0.5, 0.25), or not without one"
        return dataclasses.replace(result, diagnostics=diag)
    prov = f"{ps.provenance}; w2 deadband {db.observer.w2_deadband_rad_s:g} rad/s at depth {depth:g} (w2_deadband_set)"
    db = db.model_copy(update={"id": ds.parameter_set_id(db), "provenance": prov})
    diag["w2_deadband"] = {"rad_s": db.observer.w2_deadband_rad_s, "depth": depth}
    return dataclasses.replace(result, parameter_set=db, report=ds.design_report(db, plants), diagnostics=diag)


@dataclass(frozen=True)
class W2Deadband:
    """A design method whose sets get the w2 deadband of half ``quantum_rad_s`` (:func:`with_w2_deadband`)."""

    method: Callable
    quantum_rad_s: float

    def __call__(self, nominal: ds.NominalPlant, ts: float, N: int, envelope: Envelope) -> ds.DesignResult:
        return self.finish(self.method(nominal, ts, N, envelope), nominal)

    def finish(self, result: ds.DesignResult, nominal: ds.NominalPlant) -> ds.DesignResult:
        return with_w2_deadband(result, nominal, self.quantum_rad_s)


def finish_design(method: DesignMethod, result: ds.DesignResult, nominal: ds.NominalPlant) -> ds.DesignResult:
    """What ``method`` adds to the sets it designs, added to ``result``, a set designed for
    ``nominal`` outside it (the OCM's local re-design from the active set, the oracle's warm
    re-design): the w2 deadband of a :class:`W2Deadband` method; ``result`` itself otherwise."""
    finish = getattr(method, "finish", None)
    return finish(result, nominal) if finish is not None else result


def design_method(name: str, target: TargetVector | None = None, objectives: dict | None = None,
                  search_path=(), frame_period_samples: int = 1, w2_quantum_rad_s: float | None = None) -> DesignMethod:  # fmt: skip
    """The design method ``name``.

    Parameters
    ----------
    name
        A key of :data:`BUILTIN_METHODS` or ``package.module:function`` (a plug-in with the
        signature of :data:`DesignMethod`).
    target
        The target vector the ``pareto`` method picks with (default :class:`TargetVector`).
    objectives
        Extra objectives of the ``pareto`` method, name -> (function, weight).
    search_path
        The folders a plug-in's module is looked up in first (the config's folder).
    frame_period_samples
        The wheel speed's CAN frame period in ticks (``[sensors] w2_frame_period_samples``):
        ``convex`` designs for it (see the module's docstring).
    w2_quantum_rad_s
        With a quantum (``[ocm] w2_deadband``: ``[sensors] w2_quantisation_rad_s``), every set
        the method designs gets the w2 deadband the dead-zone condition allows (:class:`W2Deadband`).

    Returns
    -------
    DesignMethod
        The method; ``ValueError`` for an unknown built-in name.
    """
    method = _method(name, target, objectives, search_path, frame_period_samples)
    if w2_quantum_rad_s is not None:
        if not w2_quantum_rad_s > 0.0:
            raise ValueError(f"the w2 deadband needs the wheel speed's quantum > 0 rad/s, got {w2_quantum_rad_s}")
        return W2Deadband(method, float(w2_quantum_rad_s))
    return method


def _method(name: str, target, objectives, search_path, frame_period_samples: int) -> DesignMethod:
    if name == "pareto":
        return ParetoDesign(target or TargetVector(), objectives=dict(objectives or {}))
    if name == "convex" and frame_period_samples > 1:
        return functools.partial(_convex, frame_period_samples=frame_period_samples)
    if name in BUILTIN_METHODS:
        return BUILTIN_METHODS[name]
    if ":" not in name:
        raise ValueError(f"design method must be one of {sorted(BUILTIN_METHODS)} or 'module:function', got {name!r}")
    return PluginDesign(name, load_callable(name, "design method", search_path))
