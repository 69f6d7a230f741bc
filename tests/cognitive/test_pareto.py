"""Multi-objective design: objectives, the Pareto front, the target vector and its rules."""

import math

import numpy as np
import pytest

from cognitive import design as ds
from cognitive import pareto as pa

TS, N = 0.001, 10


def plant(f0=7.0, J1=0.1, J2=1.717):
    C = (2 * math.pi * f0) ** 2 * J1 * J2 / (J1 + J2)
    return ds.NominalPlant(J1, J2, C, 0.05, 0.02, 40.0, 0.7)


def test_pareto_front_is_exactly_the_non_dominated_rows():
    rng = np.random.default_rng(1)
    F = rng.uniform(size=(60, 4))
    F[7] = F[3]  # a duplicate is not dominated by its twin
    front = pa.pareto_front(F)
    for i in range(F.shape[0]):
        dominated = any(np.all(F[j] <= F[i]) and np.any(F[j] < F[i]) for j in range(F.shape[0]))
        assert (i in front) == (not dominated)
    F[5, 2] = np.inf  # an unstable design (inf objectives) is never on the front
    assert 5 not in pa.pareto_front(F)


def test_target_vector_picks_the_extreme_of_the_weighted_objective():
    F = np.array([[0.1, 0.9, 0.5, 0.5], [0.9, 0.1, 0.5, 0.5], [0.5, 0.5, 0.1, 0.9], [0.5, 0.5, 0.9, 0.1]])
    front = pa.pareto_front(F)
    assert front.tolist() == [0, 1, 2, 3]
    assert pa.choose(F, front, pa.TargetVector(1, 0, 0, 0)) == 0
    assert pa.choose(F, front, pa.TargetVector(0, 1, 0, 0)) == 1
    assert pa.choose(F, front, pa.TargetVector(0, 0, 1, 0)) == 2
    assert pa.choose(F, front, pa.TargetVector(0, 0, 0, 1)) == 3
    with pytest.raises(ValueError, match="target vector"):
        pa.TargetVector(-1, 1, 1, 1)
    with pytest.raises(ValueError, match="empty"):
        pa.choose(F, np.array([], dtype=int), pa.TargetVector())


def test_rules_move_weight_to_robustness_when_identification_confidence_is_low():
    base = pa.TargetVector()
    t, fired = pa.adapt_target(base, pa.Conditions(identification_confidence=0.2))
    assert t.as_dict()["robustness"] > base.as_dict()["robustness"] and len(fired) == 1
    t, fired = pa.adapt_target(base, pa.Conditions())
    assert t.as_dict() == pytest.approx(base.as_dict()) and fired == ()
    t, fired = pa.adapt_target(base, pa.Conditions(damage_fraction=0.9, w2_quality=0.5))
    assert t.as_dict()["stress"] > base.as_dict()["stress"] and len(fired) == 2


@pytest.mark.slow
def test_objectives_of_no_control_and_of_a_damping_design():
    p = plant()
    plants = ds.with_corners(p)
    off = ds.with_parts(ds.template_set(p, TS, N, L=ds.default_kalman_gains(p, TS, N)))
    ev0 = pa.evaluate(off, plants)
    assert ev0["comfort"] == pytest.approx(1.0) and ev0["stress"] == pytest.approx(1.0)
    assert ev0["effort"] == 0.0 and ev0["modulus_margin"] == pytest.approx(1.0)
    found = ds.design_convex(p, TS, N, zeta_ref=1.4)
    ps, rep = found.parameter_set, found.report
    ev = pa.evaluate(ps, plants)
    assert ev["comfort"] < 0.2 and ev["stress"] < 0.2  # the oscillation and its cycles are damped
    assert ev["robustness"] == pytest.approx(1.0 - min(rep.modulus_margin), abs=0.01)
    assert ev["effort"] > 0.0 and ev["peak_gear_torque"] < 1.3


@pytest.mark.slow
def test_design_pareto_front_and_choice_follow_the_target_vector():
    P = pa.design_pareto(plant(), TS, N, margins=(0.5, 0.7), zeta_refs=(1.0, 1.4))
    assert len(P.sets) == 4 and P.chosen in P.front
    robust = pa.choose(P.F, P.front, pa.TargetVector(0, 1, 0, 0))
    assert P.F[robust, 1] == P.F[P.front, 1].min()
    # low confidence in the identification moves the pick towards robustness
    t, rules = pa.adapt_target(P.target, pa.Conditions(identification_confidence=0.1))
    low = pa.choose(P.F, P.front, t)
    assert P.F[low, 1] <= P.F[P.chosen, 1] and rules
    doc = P.as_dict()
    assert len(doc["designs"]) == 4 and doc["chosen"] == P.chosen
