"""The banks of the compiled closed loop: recordable signals, the parameter and state layouts
of a vehicle lane, their compile-time section offsets, the feature flags and the structural
integers (shared by the kernel and the Python API of :mod:`ocm.loop`)."""

from __future__ import annotations

from controller.kernels import CTRL_FIELDS, CTRL_STATE_FIELDS
from controller.params import RT_FIELDS
from controller.rt import RT_SLOT_STATE, RT_XFADE_STATE
from sim.fields import PLANT_FIELDS, STATE_FIELDS
from sim.layout import Layout
from sim.sensors import SENSOR_FIELDS, SENSOR_STATE_FIELDS

#: recordable signals (column names of the time series)
SIGNALS = (
    "T_driver_Nm", "T_ref_Nm", "T_mot_Nm", "T_ctrl_Nm", "T_gear_Nm", "T_gear_hat_Nm", "T_load_Nm",
    "w1_rad_s", "w2_rad_s", "w2_meas_rad_s", "w2_valid", "T_mot_est_Nm", "T_load_meas_Nm",
    "T_brake_Nm", "T_dist_Nm", "dphi_rad", "w1_meas_rad_s", "w2_age_samples", "w3_rad_s",
    "w1_innovation_rad_s", "w2_new",
)  # fmt: skip
STATS = ("max_abs_T_gear_Nm", "max_abs_T_ctrl_Nm")
#: real-time step in the loop: "none" (T_ref = T_driver), "seed" (the seed's observer and an
#: expanded G_c(z), the SPEC workload) or "rt" (controller.rt: two parameter slots, envelope)
CONTROLLERS = {"none": 0, "seed": 1, "rt": 2}
#: w1_innovation_rad_s: w1_meas - w1_hat of the active observer before its update (NaN without one);
#: w2_new: 1 at the ticks a wheel-speed frame arrives

PARAM_LAYOUT = Layout.of(
    plant=PLANT_FIELDS, sensors=SENSOR_FIELDS, controller=CTRL_FIELDS, rt0=RT_FIELDS, rt1=RT_FIELDS
)
STATE_LAYOUT = Layout.of(
    plant=STATE_FIELDS["extended"],  # the widest model; two_mass leaves the last fields at 0
    sensors=SENSOR_STATE_FIELDS,
    controller=CTRL_STATE_FIELDS,
    rt0=RT_SLOT_STATE,
    rt1=RT_SLOT_STATE,
    rtx=RT_XFADE_STATE,
    signals=SIGNALS,
    stats=STATS,
)
# compile-time constants of the banks (kernels need constant section offsets to vectorise)
NP = PARAM_LAYOUT.n_fields
NS = STATE_LAYOUT.n_fields
NW = NP + NS  # fields per lane of the workspace bank
OP_PLANT, OP_SENS, OP_CTRL, OP_RT0, OP_RT1 = (
    PARAM_LAYOUT[n].offset for n in ("plant", "sensors", "controller", "rt0", "rt1")
)
OS_PLANT, OS_SENS, OS_CTRL, OS_RT0, OS_RT1, OS_RTX, OS_SIG, OS_STAT = (
    STATE_LAYOUT[n].offset for n in ("plant", "sensors", "controller", "rt0", "rt1", "rtx", "signals", "stats")
)
(G_TDRV, G_TREF, G_TMOT, G_TCTRL, G_TGEAR, G_TGH, G_TLOAD, G_W1, G_W2, G_W2M, G_W2V, G_TME, G_TLM,
 G_TB, G_TDIST, G_DPHI, G_W1M, G_AGE, G_W3, G_INNOV, G_W2NEW) = range(len(SIGNALS))  # fmt: skip
# where the active observer's w1 estimate lives (for the recorded innovation w1_meas - w1_hat)
CTRL_NONE, CTRL_SEED, CTRL_RT = 0, 1, 2
RT_W1H = RT_SLOT_STATE.index("w1h")
SEED_W1H = CTRL_STATE_FIELDS.index("w1h")
RTX_ACTIVE = RT_XFADE_STATE.index("active")
# compile-time feature flags of a run
F_JITTER = 1  # CAN latency jitter: each lane reads its own ring slot
F_FULL_LOAD = 2  # quadratic, sign-dependent or brake load terms are present
F_NOISE = 4  # some lane has sensor noise or CAN frame loss
F_FAULTS = 8  # some lane has an injected sensor fault (ocm.loop.inject_sensor_fault)
# structural integers shared by all lanes
I_N, I_J, I_PF, I_L, I_TIMEOUT, I_NOBS, I_NSUB, I_NRING = range(8)

#: lanes per tile for batches (16 vectorise the whole tick, 8 did not pay off: benchmarks/closed_loop.py)
BATCH_TILE = 16
