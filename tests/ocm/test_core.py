"""The OCM's cognitive choices: which re-design is proposed, and the identified model keeps
the vehicle data it was identified with."""

import math

import pytest

from controller.params import Envelope
from cognitive.design import NominalPlant
from ocm.core import Reidentify, _rise_time, identified_plant
from ocm.paper import paper_setup


def _opt(settle, margin=0.55, cross=0.1, stat=1e-4, rise=0.2):
    return {"modulus_margin": margin, "damping_ratio": 0.6, "tip_in_settling_time_s": settle, "crossing_growth": cross,
            "stationary_torque_change": stat, "rise_time_s": rise}  # fmt: skip


@pytest.fixture(scope="module")
def cog():
    plant, sensors, timing = paper_setup()
    return Reidentify(plant, sensors, timing, design=None, envelope=Envelope())


def test_a_healthy_active_set_stays_unless_an_option_is_clearly_better(cog):
    assert cog.choose({"design": _opt(0.30), "active": _opt(0.31)}) == "active"  # 3 %: not enough
    assert cog.choose({"design": _opt(0.20), "active": _opt(0.31)}) == "design"
    # better settling bought with a slower response or more oscillation at zero crossings: no
    assert cog.choose({"design": _opt(0.20, rise=0.5), "active": _opt(0.31)}) == "active"
    assert cog.choose({"design": _opt(0.20, cross=0.3), "active": _opt(0.31)}) == "active"
    # nor with a slow tail (stationary torque change beyond 0.1 % and 1.5 x the active's)
    assert cog.choose({"design": _opt(0.20, stat=5e-3), "active": _opt(0.31)}) == "active"
    # below the margin: never
    assert cog.choose({"design": _opt(0.10, margin=0.4), "active": _opt(0.31)}) == "active"


def test_an_active_set_out_of_its_margin_is_replaced_even_by_a_slower_one(cog):
    sick = _opt(1.3, margin=0.43, rise=0.25, stat=5e-3)
    assert cog.choose({"design": _opt(0.4, rise=0.8, stat=2e-3), "from_active": _opt(0.34, rise=0.9, stat=4e-3),
                       "active": sick}) == "from_active"  # fmt: skip
    assert cog.choose({"design": _opt(0.4, margin=0.3), "active": sick}) is None  # nothing holds the margin
    assert cog.choose({"design": _opt(math.nan), "active": _opt(0.3)}) == "active"  # unknown is not better


def test_rise_time():
    import numpy as np

    t = np.arange(3000) * 0.001
    T = np.where(t < 0.5, 0.0, 60.0 * (1 - np.exp(-(t - 0.5) / 0.1)))
    assert _rise_time(T, 0.5, 0.001) == pytest.approx(0.1 * math.log(10), abs=2e-3)


def test_identified_plant_keeps_the_vehicle():
    plant, _, _ = paper_setup()
    eff = NominalPlant.from_plant(plant).J2_kgm2
    m = identified_plant(plant, {"J2_kgm2": eff * 1.1, "stiffness_Nm_per_rad": 90.0, "backlash_half_width_rad": 0.03})
    assert m.load == plant.load and NominalPlant.from_plant(m).J2_kgm2 == pytest.approx(eff * 1.1)
    assert m.stiffness_Nm_per_rad == 90.0 and m.backlash_half_width_rad == 0.03
    # an inertia below the vehicle's own contradicts the vehicle data: the load-free model, J2 as estimated
    low = identified_plant(plant, {"J2_kgm2": 0.5 * (eff - plant.J2_kgm2)})
    assert low.load.kind == "coefficients" and low.J2_kgm2 == pytest.approx(0.5 * (eff - plant.J2_kgm2))
