"""The three layers composed: the real-time layer in the compiled loop, the reflective layer
(monitor, supervisor, validation gate) every supervisor period, the cognitive layer's jobs.

Modules, bottom up: :mod:`~ocm.layers.records` (what the layers exchange and what a drive
returns and leaves), :mod:`~ocm.layers.methods` (design methods by name),
:mod:`~ocm.layers.analysis` (the gate's analysis on the identified model),
:mod:`~ocm.layers.cognitive` (the cognitive layer, a job as a pure step),
:mod:`~ocm.layers.shadow` (the candidate's shadow run), :mod:`~ocm.layers.runner` (one drive
of the three layers on one clock), :mod:`~ocm.layers.module` (the :class:`OCM` of a vehicle).
"""

from ocm.layers.analysis import ModelAnalysis
from ocm.layers.cognitive import CognitiveLayer, Reidentify, ReidentifyState, identified_plant
from ocm.layers.methods import BUILTIN_METHODS, DesignMethod, ParetoDesign, design_method
from ocm.layers.module import OCM
from ocm.layers.records import FAULT_KINDS, FAULTS, Injection, Job, JobResult, LayersState, SupervisedRun
from ocm.layers.runner import run_layers

__all__ = ["OCM", "run_layers", "ModelAnalysis", "CognitiveLayer", "Reidentify", "ReidentifyState", "identified_plant",
           "DesignMethod", "BUILTIN_METHODS", "ParetoDesign", "design_method", "FAULTS", "FAULT_KINDS", "Injection",
           "Job", "JobResult", "LayersState", "SupervisedRun"]  # fmt: skip
