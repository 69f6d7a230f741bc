"""Extension points resolved from the config: ``"package.module:function"`` names a callable
that plugs in without editing this package.

- design method (``[ocm] design``): :data:`ocm.core.DesignMethod`,
  ``f(nominal: cognitive.design.NominalPlant, sample_time_s, delay_samples, envelope) ->
  (ParameterSet, DesignReport)``;
- aging law (``[aging] law``): the signature of :func:`sim.aging.plant_at`,
  ``f(base: PlantConfig, aging: AgingConfig, vehicle: VehicleSpread, age_years,
  transmitted_MJ) -> PlantConfig`` (the drive train of an epoch);
- objective (``[ocm.objectives.<name>]``, ``function`` and ``weight``): an extra objective of
  the Pareto design, ``f(ps: ParameterSet, plants: dict[str, NominalPlant]) -> float``,
  minimised (the plants are the design model and its uncertainty corners); non-finite: the
  design is left out of the front;
- cognitive layer (Python API): :class:`ocm.core.CognitiveLayer`.
"""

from __future__ import annotations

import importlib
from typing import Callable

__all__ = ["load_callable", "PluginError"]


class PluginError(ValueError):
    """A plug-in named in the config cannot be used."""


def load_callable(spec: str, what: str) -> Callable:
    """The callable ``spec`` (``package.module:function``) names; ``what`` says what it is for
    in the error message."""
    mod, sep, fn = spec.partition(":")
    if not sep or not mod or not fn:
        raise PluginError(f"{what} {spec!r}: expected 'package.module:function'")
    try:
        f = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise PluginError(f"{what} {spec!r} cannot be imported: {e}") from None
    if not callable(f):
        raise PluginError(f"{what} {spec!r} is not callable")
    return f
