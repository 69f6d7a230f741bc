"""The plant parameter record's fields and the models' state fields: the layout that
:mod:`sim.plant` (the built-in models) and :mod:`sim.userplant` (a user's model) share."""

__all__ = ["MODELS", "PLANT_FIELDS", "STATE_FIELDS"]

#: model name -> kernel code used by the runners
MODELS = {"two_mass": 0, "extended": 1, "user": 2, "fmu": 3}

#: fields of the plant parameter record (one layout for both models)
PLANT_FIELDS = (
    "iJ1",  # 1/J1
    "iJ2",  # 1/J2 (two_mass: effective, with the lumped vehicle)
    "C",  # shaft stiffness
    "d",  # shaft damping, in contact only
    "phiB",  # backlash half width
    "wm2",  # motor loop: omega^2
    "zw2",  # motor loop: 2*zeta*omega
    "c0",  # wheel side: constant load torque
    "c1",  # wheel side: viscous load, per rad/s
    "c2",  # wheel side: quadratic load, w2*|w2|
    "cc2",  # wheel side: sign-dependent load (two_mass: rolling; extended: wheel Coulomb)
    "slope2",  # J2/h: regularisation slope on the wheel side
    # extended model only
    "iJ1x",  # 1/J1 (motor Coulomb friction and ripple act on it too)
    "slope1",  # J1/h
    "Tc1",  # motor Coulomb friction
    "iJ3",  # 1/J3, vehicle inertia referred to the motor, m*(r/i)^2
    "slope3",  # J3/h
    "c0_3",  # vehicle side: grade
    "c2_3",  # vehicle side: aerodynamic drag, w3*|w3|
    "cc3",  # vehicle side: rolling resistance
    "tyre_rate",  # (r/i)/sigma: transient slip rate per rad/s of slip speed
    "slip_torque",  # C_kappa*(r/i): tyre torque per unit slip
    "tyre_max",  # mu*m*g*(r/i): saturation of the tyre torque
    "C3",  # progressive (cubic) shaft stiffness
    "dHC",  # Hunt-Crossley contact damping per rad of penetration
    "ripA",  # torque ripple amplitude
    "ripN",  # ripple order (periods per revolution)
)

STATE_FIELDS = {
    "two_mass": ("w1", "w2", "dphi", "Tm", "dTm"),
    "extended": ("w1", "w2", "dphi", "Tm", "dTm", "w3", "z", "theta"),
}
