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
- cognitive layer (Python API): :class:`ocm.core.CognitiveLayer`;
- plant dynamics (``[plant] model = "user"``, ``[plant.user] model``): a
  :class:`sim.userplant.PlantModel` (compiled right-hand side and outputs, parameters by name).
"""

from __future__ import annotations

from sim.plugins import PluginError, load_callable, load_object

__all__ = ["load_callable", "load_object", "PluginError"]
