"""The validation gate: every kind of bad candidate is rejected with a reason that names it; a
good one passes and converts to the same parameter set."""

import dataclasses
import math

import numpy as np
import pytest

from cognitive import design as ds
from controller.params import Envelope
from ocm.evaluate.paper import paper_setup
from ocm.layers.analysis import ModelAnalysis
from reflective import gate
from reflective.gate import Candidate, GateLimits, shadow_check, validate_dynamic, validate_static

# the module on one xdist worker: its module fixtures (designs, runs) are built once, not on each worker
pytestmark = pytest.mark.xdist_group("gate")

TS, N = 0.001, 10


@pytest.fixture(scope="module")
def setup():
    plant, sensors, timing = paper_setup()
    p = ds.NominalPlant.from_plant(plant)
    ps = ds.design_convex(p, TS, N, zeta_ref=1.4, envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set
    return ps, ModelAnalysis(p, plant, sensors, timing), GateLimits(sample_time_s=TS, delay_samples=N)


def test_a_designed_set_passes_every_check_and_converts_back_exactly(setup):
    ps, analysis, limits = setup
    c = Candidate.from_parameter_set(ps)
    res = validate_static(c, limits, analysis)
    assert res.passed, res.reason
    names = [k.name for k in res.checks]
    assert names == ["finite", "gc_at_1", "controller_poles", "envelope", "observer", "closed_loop", "dead_zone"]
    assert res.parameter_set == ps  # the same bits under the same id
    dyn = validate_dynamic(res.parameter_set, limits, analysis)
    assert [k.name for k in dyn] == ["manoeuvre:tip_in", "manoeuvre:tip_out", "manoeuvre:zero_crossing"]
    assert all(k.passed for k in dyn), [k.message for k in dyn]


def test_a_set_comes_back_from_the_gate_with_its_own_bits(setup):
    """Dividing (1 - z^-1) out of b by cumulative sums is not exact in floating point: for some
    numerators (here most of a random sample) n1 = (n1 - n0) + n0 is off in the last place. A
    candidate made from a set carries the set's numerator, and the gate returns exactly it; a
    candidate whose b was edited is divided out of b."""
    ps, _, _ = setup
    rng = np.random.default_rng(1)
    inexact = 0
    for num in rng.normal(size=(200, 3)) * np.array([40.0, 80.0, 40.0]):
        s = ps.model_copy(update={"controller": ps.controller.model_copy(update={"num": tuple(float(x) for x in num)})})
        c = Candidate.from_parameter_set(s)
        n0 = c.b[0]
        n1 = c.b[1] + n0
        n2 = c.b[2] + n1
        inexact += (n0, n1, n2) != s.controller.num
        assert gate._to_parameter_set(c) == s
    assert inexact > 20  # the round trip by cumulative sums would have changed these sets
    edited = dataclasses.replace(Candidate.from_parameter_set(ps), b=tuple(2.0 * x for x in Candidate.from_parameter_set(ps).b))
    assert np.allclose(gate._to_parameter_set(edited).controller.num, [2.0 * x for x in ps.controller.num], rtol=1e-14)


def _bad(c: Candidate, kind: str) -> Candidate:
    if kind == "nan":
        return dataclasses.replace(c, b=(math.nan,) + c.b[1:])
    if kind == "inf_gain":
        return dataclasses.replace(c, observer=c.observer | {"L": ((math.inf, 0.0), (0.0, 0.0), (0.0, 0.0))})
    if kind == "gc1":
        return dataclasses.replace(c, b=c.b[:3] + (c.b[3] + 1e-3 * sum(abs(x) for x in c.b),))
    if kind == "pole":
        return dataclasses.replace(c, a=(1.0, -1.1, 0.0, 0.0))  # a pole at z = 1.1
    if kind == "monic":
        return dataclasses.replace(c, a=(2.0,) + c.a[1:])
    if kind == "envelope":
        return dataclasses.replace(c, envelope=c.envelope | {"T_ctrl_max_Nm": 500.0})
    if kind == "delay":
        return dataclasses.replace(c, observer=c.observer | {"delay_samples": 3})
    if kind == "observer":
        return dataclasses.replace(c, observer=c.observer | {"L": ((-3.0, 0.0), (0.0, 0.0), (0.0, 0.0))})
    if kind == "unstable_loop":
        return dataclasses.replace(c, b=tuple(30.0 * x for x in c.b))
    raise ValueError(kind)


@pytest.mark.parametrize(
    "kind, check",
    [("nan", "finite"), ("inf_gain", "finite"), ("gc1", "gc_at_1"), ("pole", "controller_poles"), ("monic", "monic"),
     ("envelope", "envelope"), ("delay", "delay"), ("observer", "observer"), ("unstable_loop", "closed_loop")],
)  # fmt: skip
def test_bad_candidates_are_rejected_by_the_check_that_names_the_problem(setup, kind, check):
    ps, analysis, limits = setup
    res = validate_static(_bad(Candidate.from_parameter_set(ps), kind), limits, analysis)
    assert not res.passed and res.parameter_set is None
    assert res.checks[-1].name == check and not res.checks[-1].passed
    assert res.reason == res.checks[-1].message


def test_a_set_the_backlash_can_destabilise_is_rejected_by_the_dead_zone_check(setup):
    """The convex design without the dead-zone condition (the default Kalman gains, nothing
    checked) is stable with its margin on the paper plant and its corners, and unstable on the
    shaft softened to a tenth (a slow mode at 0.5 - 1 Hz, benchmarks/dead_zone.py): the gate
    refuses it, naming the check."""
    ps, analysis, limits = setup
    blind = ds.design_convex(analysis.nominal, TS, N, zeta_ref=1.4, dead_zone=False,
                             envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set  # fmt: skip
    res = validate_static(Candidate.from_parameter_set(blind), limits, analysis)
    assert not res.passed and res.parameter_set is None
    assert [k.name for k in res.checks][-2:] == ["closed_loop", "dead_zone"] and res.checks[-2].passed
    assert "softened by the backlash" in res.reason
    # the same set with the check switched off passes
    off = dataclasses.replace(limits, min_dead_zone_damping=None)
    assert validate_static(Candidate.from_parameter_set(blind), off, analysis).passed


def test_shadow_verdict():
    limits = GateLimits(sample_time_s=TS, delay_samples=N, max_innovation_ratio=1.5)
    assert shadow_check(0.14, 0.1, limits).passed
    assert not shadow_check(0.2, 0.1, limits).passed
    assert not shadow_check(math.nan, 0.1, limits).passed
