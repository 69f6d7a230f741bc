"""The operator-controller module of one vehicle (:class:`OCM`)."""

from __future__ import annotations

from dataclasses import dataclass

from controller.params import ParameterSet
from ocm.layers.cognitive import CognitiveLayer
from ocm.layers.records import LayersState, SupervisedRun
from ocm.layers.runner import run_layers
from reflective.monitor import MonitorConfig
from reflective.supervisor import Supervisor
from sim.config import DriveConfig, PlantConfig, SensorConfig, TimingConfig

__all__ = ["OCM"]


@dataclass(frozen=True)
class OCM:
    """The operator-controller module of one vehicle: the ``initial`` set (designed and
    validated offline), the ``supervisor`` (its configuration and gate analysis), the
    ``monitor``'s configuration, the ``cognitive`` layer (None: no re-identification, the
    ``fixed`` mode), the supervisor's period in ticks. :meth:`run` drives it over a drive on the
    compiled loop (:func:`ocm.layers.runner.run_layers`); a fresh run starts from the same state
    every time."""

    initial: ParameterSet
    supervisor: Supervisor
    monitor: MonitorConfig
    cognitive: CognitiveLayer | None = None
    period_ticks: int = 10

    def run(self, plant: PlantConfig, sensors: SensorConfig, timing: TimingConfig, drive: DriveConfig, *,
            injections=(), plant_changes=(), seed: int = 0, enabled: bool = True, progress=None,
            start: LayersState | None = None, quiet_chunks: bool = True) -> SupervisedRun:  # fmt: skip
        """The drive with the OCM in the loop (the arguments of
        :func:`ocm.layers.runner.run_layers`); ``start``: the ``end`` of the vehicle's previous
        drive."""
        return run_layers(plant, sensors, timing, drive, self.initial, self.supervisor, self.monitor,
                          injections=injections, period_ticks=self.period_ticks, seed=seed, enabled=enabled,
                          plant_changes=plant_changes, cognitive=self.cognitive, progress=progress, start=start,
                          quiet_chunks=quiet_chunks)  # fmt: skip
