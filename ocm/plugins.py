"""Extension points resolved from the config: ``"package.module:function"`` names a callable
that plugs in without editing this package.

- design method (``[ocm] design``): :data:`ocm.layers.methods.DesignMethod`,
  ``f(nominal: cognitive.design.NominalPlant, sample_time_s, delay_samples, envelope) ->
  DesignResult`` (or the pair ``(ParameterSet, DesignReport)``);
- aging law (``[aging] law``): the signature of :func:`sim.aging.plant_at`,
  ``f(base: PlantConfig, aging: AgingConfig, vehicle: VehicleSpread, age_years,
  transmitted_MJ) -> PlantConfig`` (the drive train of an epoch);
- objective (``[ocm.objectives.<name>]``, ``function`` and ``weight``): an extra objective of
  the Pareto design, ``f(ps: ParameterSet, plants: dict[str, NominalPlant]) -> float``,
  minimised (the plants are the design model and its uncertainty corners); non-finite: the
  design is left out of the front;
- cognitive layer (Python API): :class:`ocm.layers.cognitive.CognitiveLayer`;
- plant dynamics (``[plant] model = "user"``, ``[plant.user] model``): a
  :class:`sim.userplant.PlantModel` (compiled right-hand side and outputs, parameters by name).

Where the modules are found: :func:`import_plugins` imports every module a config names, from
an explicit search path (the config file's folder first; nothing is added to ``sys.path``),
before anything runs; a fleet's workers get the same search path with their run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ocm.config import ExperimentConfig
from sim.plugins import PluginError, import_plugin_module, load_callable, load_object

__all__ = ["load_callable", "load_object", "PluginError", "plugin_specs", "import_plugins", "search_path_of"]


def plugin_specs(cfg: ExperimentConfig) -> list[tuple[str, str]]:
    """(what, ``module:name``) of every plug-in the config names."""
    out = []
    for key, plant in (("plant", cfg.plant), ("nominal", cfg.nominal)):
        if plant is not None and getattr(plant, "user", None) is not None:
            out.append((f"[{key}.user] model", plant.user.model))
    if ":" in cfg.ocm.design:
        out.append(("design method", cfg.ocm.design))
    out += [(f"objective {n!r}", o.function) for n, o in cfg.ocm.objectives.items()]
    if cfg.aging is not None and cfg.aging.law is not None:
        out.append(("aging law", cfg.aging.law))
    return out


def import_plugins(cfg: ExperimentConfig, search_path: Sequence[str | Path] = ()) -> None:
    """Import the module of every plug-in of ``cfg`` (:func:`plugin_specs`) from
    ``search_path`` (then the installed modules): a :class:`PluginError` names the first that
    cannot be imported. Afterwards the plug-ins resolve by name anywhere in the process."""
    for what, spec in plugin_specs(cfg):
        mod = spec.partition(":")[0]
        try:
            import_plugin_module(mod, search_path)
        except ImportError as e:
            raise PluginError(f"{what} {spec!r} cannot be imported: {e}") from None


def search_path_of(source: str | Path | None, *more: str | Path) -> tuple[str, ...]:
    """The plug-in search path of a config read from ``source``: its folder, then ``more``."""
    dirs = [str(Path(source).resolve().parent)] if source is not None else []
    return tuple(dirs + [str(Path(d).resolve()) for d in more])
