"""Design of the real-time layer's parameters: observer gains (steady-state Kalman with the CAN
delay line), the damping controller G_c(z) with its structural zero at z = 1 (numerical
fixed-order design on the linearised loop, over the nominal plant and an uncertainty set), and
the design report. Design functions return data (records), never runtime objects.

Modules, bottom up: :mod:`~cognitive.design.records` (the model, the report, the results, the
targets, the set's template and id), :mod:`~cognitive.design.frequency` (grid, responses,
margins), :mod:`~cognitive.design.dead_zone` (the loop for every stiffness the backlash leaves),
:mod:`~cognitive.design.report`, :mod:`~cognitive.design.observer` (Kalman gains),
:mod:`~cognitive.design.search` (the controller search), :mod:`~cognitive.design.root_locus`
(the seed's structure), :mod:`~cognitive.design.methods` (complete sets: ``evolution``,
``convex``, ``best``). This module re-exports their public API.
"""

from cognitive.design.frequency import (DESIGN_GRID, SettlingProbe, band_poles, gear_torque_row, grid_response, grid_rms,
                                        loop_margins, noise_to_ctrl, plant_torque_response, reference_weight,
                                        tip_in_grid)  # fmt: skip
from cognitive.design.dead_zone import DeadZoneCheck, DeadZoneResult, w2_deadband_set
from cognitive.design.methods import (DESIGN_MEMO_SIZE, DampingInfeasibleWarning, LongDelayWarning, clear_design_memo,
                                      design_best, design_convex, design_parameter_set, observer_gains,
                                      screened_observers)  # fmt: skip
from cognitive.design.observer import (default_kalman_gains, design_observer_gains, kalman_observer_candidates,
                                       kalman_observer_gains, observer_model, observer_noise_Nm)  # fmt: skip
from cognitive.design.records import (ControllerDesign, DesignReport, DesignResult, DesignTargets, NominalPlant,
                                      parameter_set_id, template_set, uncertainty_corners, with_corners, with_min_damping,
                                      with_parts)  # fmt: skip
from cognitive.design.report import control_noise_rms, design_report
from cognitive.design.root_locus import controller_matched, design_root_locus
from cognitive.design.search import controller_bounds, controller_from_vector, design_controller

__all__ = [
    "NominalPlant", "DesignReport", "DesignResult", "ControllerDesign", "DesignTargets", "parameter_set_id",
    "template_set", "with_parts", "uncertainty_corners", "with_corners", "with_min_damping",
    "observer_model", "kalman_observer_gains", "observer_noise_Nm", "design_observer_gains",
    "kalman_observer_candidates", "default_kalman_gains",
    "DESIGN_GRID", "grid_rms", "noise_to_ctrl", "band_poles", "loop_margins", "gear_torque_row", "plant_torque_response",
    "grid_response", "tip_in_grid", "SettlingProbe", "reference_weight",
    "control_noise_rms", "design_report",
    "controller_from_vector", "controller_bounds", "design_controller",
    "controller_matched", "design_root_locus",
    "design_parameter_set", "design_convex", "design_best", "observer_gains", "screened_observers", "DampingInfeasibleWarning",
    "LongDelayWarning", "clear_design_memo", "DESIGN_MEMO_SIZE",
    "DeadZoneCheck", "DeadZoneResult", "w2_deadband_set",
]  # fmt: skip
