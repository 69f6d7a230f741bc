"""A user plant (``[plant] model = "user"``, see ``examples/three_mass.toml``): a three-mass drive
train, the motor, the wheels and the vehicle body, with the tyre as a torsional spring-damper
between wheels and body. The second mode (wheels against the body through the tyre) sits above
the first one, which the damping controller, designed on the two-mass keys of ``[plant]``, sees.

Everything motor-referred. The protocol is :class:`sim.userplant.PlantModel`; nothing in the
package is edited. The module only needs to be importable: ``ocm`` puts the config file's folder
on the import path.
"""

import math

from numba import njit

from sim.plant import vehicle_inertia_kgm2
from sim.userplant import PlantModel

STATE = ("w1", "w2", "dphi", "Tm", "dTm", "w3", "phi_t")
PARAMS = ("iJ1", "iJ2", "iJ3", "C", "d", "phiB", "Ct", "dt", "wm2", "zw2", "c1", "c2_3", "cc3", "v_reg")


@njit(cache=True)
def _shaft(dphi, dw, C, d, phiB):
    e = dphi - min(max(dphi, -phiB), phiB)
    return C * e + d * dw if e != 0.0 else 0.0


@njit(cache=True)
def derivatives(p, x, T_ref, T_load, T_brake):
    iJ1, iJ2, iJ3, C, d, phiB, Ct, dt, wm2, zw2, c1, c2_3, cc3, v_reg = p
    w1, w2, dphi, Tm, dTm, w3, phi_t = x
    Tg = _shaft(dphi, w1 - w2, C, d, phiB)
    Tt = Ct * phi_t + dt * (w2 - w3)  # tyre torque, wheels on the body
    # body: constant load (grade) and brake as given, aerodynamic drag, rolling resistance
    # (smoothed below v_reg so that it reverses without a jump)
    Tres = T_load + c2_3 * w3 * abs(w3) + (cc3 + T_brake) * math.tanh(w3 / v_reg)
    return (
        (Tm - Tg) * iJ1,
        (Tg - Tt - c1 * w2) * iJ2,
        w1 - w2,
        dTm,
        wm2 * (T_ref - Tm) - zw2 * dTm,
        (Tt - Tres) * iJ3,
        w2 - w3,
    )


@njit(cache=True)
def outputs(p, x, T_load, T_brake):
    iJ1, iJ2, iJ3, C, d, phiB, Ct, dt, wm2, zw2, c1, c2_3, cc3, v_reg = p
    w1, w2, dphi, Tm, dTm, w3, phi_t = x
    return _shaft(dphi, w1 - w2, C, d, phiB), Ct * phi_t + dt * (w2 - w3) + c1 * w2, Tm


def parameters(plant, timing):
    """From the two-mass keys of [plant], its road load and [plant.user] params: the tyre's
    torsional stiffness and damping, motor-referred."""
    given = dict(plant.user.params)
    unknown = sorted(set(given) - {"tyre_stiffness_Nm_per_rad", "tyre_damping_Nms_per_rad"})
    if unknown:
        raise ValueError(f"three_mass: unknown [plant.user] params {unknown}")
    load = plant.load
    if load.kind != "road":
        raise ValueError("three_mass: needs a road load (the vehicle body is the third mass)")
    ri = load.wheel_radius_m / load.gear_ratio
    weight = load.vehicle_mass_kg * 9.80665
    wm = 2.0 * math.pi * plant.motor.bandwidth_hz
    return {
        "iJ1": 1.0 / plant.J1_kgm2,
        "iJ2": 1.0 / plant.J2_kgm2,
        "iJ3": 1.0 / vehicle_inertia_kgm2(load),
        "C": plant.stiffness_Nm_per_rad,
        "d": plant.damping_Nms_per_rad,
        "phiB": plant.backlash_half_width_rad,
        "Ct": given.get("tyre_stiffness_Nm_per_rad", 3000.0),
        "dt": given.get("tyre_damping_Nms_per_rad", 2.0),
        "wm2": wm * wm,
        "zw2": 2.0 * plant.motor.damping_ratio * wm,
        "c1": load.driveline_loss_Nms_per_rad,
        "c2_3": 0.5 * load.air_density_kg_per_m3 * load.drag_area_m2 * ri**3,
        "cc3": weight * load.rolling_resistance_coeff * ri,
        "v_reg": 0.5,
    }


model = PlantModel(STATE, PARAMS, derivatives, outputs, parameters=parameters, name="three_mass")
