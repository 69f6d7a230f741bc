"""The column lists of the records the tool writes, one list per record.

The names are the compiled loop's signals (:data:`ocm.loop.SIGNALS`; a test checks that
every list here is made of them, or of the tables' own keys).
"""

from __future__ import annotations

__all__ = ["DRIVE_RECORD", "OCM_RECORD", "TIMESERIES_COLUMNS", "LIFE_SIGNALS", "WINDOW_SIGNALS", "RT_INPUTS",
           "EVENT_COLUMNS", "EPOCH_COLUMNS"]  # fmt: skip

#: a drive's physical signals (``ocm simulate``, the paper runs): torques, speeds, the CAN value
DRIVE_RECORD = ("T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm",
                "w1_rad_s", "w2_rad_s", "w2_meas_rad_s", "w2_valid")  # fmt: skip

#: what a run of the OCM records: the drive's signals and what the reflective layer reads
#: (the T_mot estimate, the measured w1, the active observer's w1 innovation, the ticks a
#: wheel-speed frame arrived and the age of the CAN value in ticks)
OCM_RECORD = DRIVE_RECORD + ("T_mot_est_Nm", "w1_meas_rad_s", "w1_innovation_rad_s", "w2_new", "w2_age_samples")

#: columns of ``timeseries/<scenario>.parquet``: the time and the OCM's record
TIMESERIES_COLUMNS = ("t_s", *OCM_RECORD)

#: signals a life may keep in ``timeseries.zarr`` (``[aging] timeseries_signals``)
LIFE_SIGNALS = ("T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm", "w1_rad_s",
                "w2_rad_s", "w2_meas_rad_s")  # fmt: skip

#: what a cognitive job gets for its window: what the vehicle has, no true states
WINDOW_SIGNALS = ("T_ref_Nm", "T_mot_est_Nm", "w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new")

#: the real-time layer's inputs, in the order of :func:`reflective.monitor.innovations` (the
#: shadow run replays a candidate's observer on them)
RT_INPUTS = ("w1_meas_rad_s", "w2_meas_rad_s", "w2_valid", "w2_new", "T_mot_est_Nm", "T_driver_Nm", "w2_age_samples")

#: columns of ``events.parquet``
EVENT_COLUMNS = ("scenario", "t_s", "tick", "kind", "src", "dst", "reason", "active_id", "candidate_id")

#: columns of a life's epoch table, one row per mode: the epoch and its drive train, what the
#: mode's OCM believes, the KPIs of the epoch's drive, the clean tip-in probe of the set active
#: at its end, the oracle's re-designs, and the mode's loss against the oracle (NaN without one)
EPOCH_COLUMNS = (
    "epoch", "mode", "age_years", "km", "ambient_C", "transmitted_MJ",
    "true_J2_kgm2", "true_stiffness_Nm_per_rad", "true_backlash_half_width_rad", "true_damping_Nms_per_rad", "true_f0_hz",
    "identified_J2_kgm2", "identified_stiffness_Nm_per_rad", "identified_backlash_half_width_rad",
    "active_set", "peak_reduction_db", "peak_reduction_at_f0_db", "out_of_band_excess_db", "settling_time_s",
    "residual_oscillation_Nm", "effort_rms_Nm", "max_abs_T_ctrl_Nm", "stationary_torque_change",
    "switches", "fallbacks", "rollbacks", "reidentifications", "damage_epoch", "damage_total",
    "probe_settling_s", "probe_damping_ratio", "oracle_designs",
    "loss_peak_reduction_db", "loss_probe_settling_s", "loss_damping_ratio",
)  # fmt: skip
